//! The HTTP side of `fly --serve` (axum): the page, one WebSocket per viewer, a JSON state
//! endpoint. Messages are those of the protocol module.
//!
//! | route | answer |
//! |---|---|
//! | `GET /` | the page (`page.html`, built into the binary) |
//! | `GET /ws` | WebSocket: `hello`, then every `frame` / `ended`; takes `set_knob` |
//! | `GET /api/state` | [`Status`] as JSON |
//!
//! Every viewer gets every message (a broadcast channel of 256); one that falls that far
//! behind skips to the newest. When the server shuts down each session sends a WebSocket close.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

use axum::extract::ws::{CloseFrame, Message, WebSocket, WebSocketUpgrade};
use axum::extract::State;
use axum::response::{Html, IntoResponse, Response};
use axum::routing::get;
use axum::{Json, Router};
use tokio::sync::{broadcast, watch};

use super::knobs::Knobs;
use super::live::Counters;
use super::protocol::{ClientMsg, Frame, Hello, ServerMsg, Status, MAX_CLIENT_MSG_BYTES};

/// The page: plain HTML, JS and canvas, no external resource.
pub const PAGE: &str = include_str!("page.html");

/// Everything the handlers share.
#[derive(Debug)]
pub struct AppState {
    /// The `hello` message without the current knob values.
    pub hello: Hello,
    /// The policy's knobs.
    pub knobs: Knobs,
    /// Knob values asked for; the flight loop reads them.
    pub knob: watch::Sender<Vec<f32>>,
    /// Encoded messages from the flight loop.
    pub messages: broadcast::Sender<Arc<str>>,
    /// The latest frame.
    pub latest: watch::Receiver<Option<Frame>>,
    /// The flight loop's counters.
    pub counters: Arc<Counters>,
    /// Becomes `true` when the server shuts down.
    pub shutdown: watch::Receiver<bool>,
    /// Viewers connected now.
    pub viewers: AtomicUsize,
}

/// The routes, see the module docs.
pub fn router(state: Arc<AppState>) -> Router {
    Router::new()
        .route("/", get(page))
        .route("/ws", get(ws))
        .route("/api/state", get(status))
        .with_state(state)
}

async fn page() -> Html<&'static str> {
    Html(PAGE)
}

async fn status(State(st): State<Arc<AppState>>) -> Json<Status> {
    Json(Status {
        frame: st.latest.borrow().clone(),
        knob_requested: st.knob.borrow().clone(),
        viewers: st.viewers.load(Ordering::Relaxed),
        steps: st.counters.steps.load(Ordering::Relaxed),
        slips: st.counters.slips.load(Ordering::Relaxed),
    })
}

async fn ws(upgrade: WebSocketUpgrade, State(st): State<Arc<AppState>>) -> Response {
    upgrade
        .max_message_size(MAX_CLIENT_MSG_BYTES)
        .on_upgrade(move |socket| session(socket, st))
        .into_response()
}

/// Counts a viewer while it is connected.
struct Viewer(Arc<AppState>);

impl Viewer {
    fn new(st: Arc<AppState>) -> Self {
        st.viewers.fetch_add(1, Ordering::Relaxed);
        Self(st)
    }
}

impl Drop for Viewer {
    fn drop(&mut self) {
        self.0.viewers.fetch_sub(1, Ordering::Relaxed);
    }
}

async fn session(mut socket: WebSocket, st: Arc<AppState>) {
    let _viewer = Viewer::new(st.clone());
    // Subscribe before the hello so that no frame falls between the two.
    let mut messages = st.messages.subscribe();
    let mut shutdown = st.shutdown.clone();
    let mut hello = st.hello.clone();
    hello.knob = st.knob.borrow().clone();
    if send(&mut socket, &ServerMsg::Hello(hello).encode())
        .await
        .is_err()
    {
        return;
    }
    loop {
        tokio::select! {
            m = messages.recv() => match m {
                Ok(text) => {
                    if send(&mut socket, &text).await.is_err() {
                        return;
                    }
                }
                Err(broadcast::error::RecvError::Lagged(_)) => continue,
                Err(broadcast::error::RecvError::Closed) => break,
            },
            incoming = socket.recv() => match incoming {
                Some(Ok(Message::Text(text))) => {
                    if let Some(reply) = handle(&st, text.as_str()) {
                        if send(&mut socket, &reply.encode()).await.is_err() {
                            return;
                        }
                    }
                }
                Some(Ok(Message::Binary(_))) => {
                    let reply = ServerMsg::Error { message: "send text (JSON) messages".into() };
                    if send(&mut socket, &reply.encode()).await.is_err() {
                        return;
                    }
                }
                // pings are answered by axum; pongs need nothing
                Some(Ok(Message::Ping(_) | Message::Pong(_))) => {}
                Some(Ok(Message::Close(_)) | Err(_)) | None => return,
            },
            // (the guard `wait_for` returns must not live across an await: drop it inside)
            _ = async { drop(shutdown.wait_for(|down| *down).await) } => break,
        }
    }
    let bye = CloseFrame {
        code: axum::extract::ws::close_code::AWAY,
        reason: "server shutting down".into(),
    };
    let _ = socket.send(Message::Close(Some(bye))).await;
}

async fn send(socket: &mut WebSocket, text: &str) -> Result<(), axum::Error> {
    socket.send(Message::Text(text.into())).await
}

/// Applies a viewer's message; the answer to send back, if any.
fn handle(st: &AppState, text: &str) -> Option<ServerMsg> {
    let error = |message: String| Some(ServerMsg::Error { message });
    match ClientMsg::parse(text) {
        Ok(ClientMsg::SetKnob { name, value }) => {
            let mut result = Ok(0.0);
            st.knob
                .send_modify(|v| result = st.knobs.set(v, &name, value));
            result.err().and_then(|e| error(e.to_string()))
        }
        Err(e) => error(e.to_string()),
    }
}
