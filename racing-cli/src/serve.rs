//! `fly --serve ADDR`: fly a policy in real time and let people turn its knobs from a web page.
//!
//! ```sh
//! cargo run --release -p ucnc-racing-cli --bin fly -- --serve 127.0.0.1:8080
//! # then open http://127.0.0.1:8080/ (several browsers at once are fine); Ctrl-C stops
//! ```
//!
//! Three parts on two threads:
//! - the flight loop (`live`, its own thread): the simulator at its own timing (50 Hz control,
//!   1 ms physics), paced to the wall clock (`pacing`), the knobs (`knobs`) read before every
//!   step;
//! - the server (`http`, a single-threaded tokio runtime): the page, one WebSocket per viewer
//!   carrying the messages of `protocol`, and `GET /api/state`;
//! - the page (`page.html`, in the binary): draws at the browser's frame rate from the latest
//!   frames.
//!
//! Only loopback addresses are served unless `allow_remote` is set: the page has no login and
//! anyone who reaches it can turn the knob.

pub mod http;
pub mod knobs;
pub mod live;
pub mod pacing;
pub mod protocol;

use std::net::{IpAddr, Ipv4Addr, SocketAddr, ToSocketAddrs};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use quadsim::QuadsimError;
use tokio::sync::{broadcast, oneshot, watch};

use http::AppState;
use knobs::Knobs;
use live::{Counters, LiveLinks, LiveSettings};
use protocol::Hello;
use racing::eval::{flight_env, FlightSettings};
use racing::run::LoadedPolicy;

/// How to serve.
#[derive(Clone, Debug, PartialEq)]
pub struct ServeOptions {
    /// Address to listen on; port 0 picks a free one (printed at start).
    pub addr: SocketAddr,
    /// Serve on a non-loopback address (anyone on the network can turn the knob).
    pub allow_remote: bool,
    /// Timing of the flights.
    pub live: LiveSettings,
}

/// Why the server could not start or stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    /// A non-loopback address without `allow_remote`.
    #[error(
        "refusing to serve on {addr}: it is reachable from other machines and the page lets \
         anyone turn the knob; use 127.0.0.1 (or [::1]), or pass --allow-remote"
    )]
    NotLoopback {
        /// The address asked for.
        addr: SocketAddr,
    },
    /// The address could not be bound.
    #[error("cannot listen on {addr}: {source}")]
    Bind {
        /// The address asked for.
        addr: SocketAddr,
        /// The operating system's reason.
        source: std::io::Error,
    },
    /// The runtime, a thread or a signal handler could not be set up.
    #[error("{what}: {source}")]
    Io {
        /// What was being set up.
        what: &'static str,
        /// The operating system's reason.
        source: std::io::Error,
    },
    /// The environment could not be built or refused a knob value.
    #[error("simulator: {0}")]
    Sim(#[from] QuadsimError),
    /// The flight failed (the policy's inference, or its actions).
    #[error("flight: {0}")]
    Flight(#[from] racing::RacingError),
    /// The flight loop panicked.
    #[error("the flight loop panicked")]
    FlightPanicked,
}

/// Parses a listen address: `host:port` (`127.0.0.1:8080`, `[::1]:8080`, `localhost:8080`)
/// or a bare port (`8080`, meaning `127.0.0.1:8080`).
pub fn parse_addr(s: &str) -> Result<SocketAddr, String> {
    let s = s.trim();
    if let Ok(port) = s.parse::<u16>() {
        return Ok(SocketAddr::new(IpAddr::V4(Ipv4Addr::LOCALHOST), port));
    }
    if let Ok(a) = s.parse::<SocketAddr>() {
        return Ok(a);
    }
    let mut addrs = s.to_socket_addrs().map_err(|e| {
        format!(
            "`{s}` is not an address to listen on ({e}); expected host:port, e.g. 127.0.0.1:8080"
        )
    })?;
    addrs
        .next()
        .ok_or_else(|| format!("`{s}` resolves to no address"))
}

/// Refuses a non-loopback `addr` unless `allow_remote`; with it, warns on stderr.
pub fn check_bind(addr: SocketAddr, allow_remote: bool) -> Result<(), ServeError> {
    if addr.ip().is_loopback() {
        Ok(())
    } else if allow_remote {
        eprintln!(
            "warning: serving on {addr}: anyone who can reach it can watch and turn the knob"
        );
        Ok(())
    } else {
        Err(ServeError::NotLoopback { addr })
    }
}

/// Flies `lp` in real time and serves the page until Ctrl-C (or SIGTERM), see the module docs.
/// Prints `serving ... on http://ADDR/` once listening.
pub fn serve(lp: LoadedPolicy, opts: &ServeOptions) -> Result<(), ServeError> {
    check_bind(opts.addr, opts.allow_remote)?;
    let settings = FlightSettings {
        laps: usize::MAX,
        max_time_s: opts.live.max_flight_s,
    };
    let mut env = flight_env(&lp.env, &settings)?;
    let knobs = Knobs::from_config(env.conditioning_config());
    let cfg = env.config();
    let hello = Hello {
        policy: lp.label.clone(),
        architecture: lp.policy.architecture().to_string(),
        sees_conditioning: lp.sees_conditioning(),
        track: env.track().clone(),
        knobs: knobs.list().to_vec(),
        knob: knobs.initial(),
        policy_rate_hz: cfg.policy_rate_hz,
        physics_dt: cfg.physics_dt,
        gravity: cfg.params.gravity,
        c_max: env.c_max(),
    };
    // the flight's first conditioning, so that a bad one fails here and not in the loop
    env.set_conditioning(&hello.knob)?;
    let (knob_tx, knob_rx) = watch::channel(knobs.initial());
    let (messages, _) = broadcast::channel(256);
    let (latest_tx, latest_rx) = watch::channel(None);
    let (shutdown_tx, shutdown_rx) = watch::channel(false);
    let counters = Arc::new(Counters::default());
    let stop = Arc::new(AtomicBool::new(false));
    let links = LiveLinks {
        knob: knob_rx,
        messages: messages.clone(),
        latest: latest_tx,
        counters: counters.clone(),
        stop: stop.clone(),
    };
    let state = Arc::new(AppState {
        hello,
        knobs,
        knob: knob_tx,
        messages,
        latest: latest_rx,
        counters,
        shutdown: shutdown_rx,
        viewers: AtomicUsize::new(0),
    });
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|source| ServeError::Io {
            what: "starting the server runtime",
            source,
        })?;
    let addr = opts.addr;
    let live_settings = opts.live.clone();
    rt.block_on(async move {
        let listener = tokio::net::TcpListener::bind(addr)
            .await
            .map_err(|source| ServeError::Bind { addr, source })?;
        let local = listener
            .local_addr()
            .map_err(|source| ServeError::Bind { addr, source })?;
        let (ended_tx, ended_rx) = oneshot::channel::<()>();
        let label = format!("{} ({})", lp.label, lp.policy.architecture());
        let flight = std::thread::Builder::new()
            .name("live-flight".into())
            .spawn(move || {
                let r = live::run(&lp, &mut env, &live_settings, &links);
                let _ = ended_tx.send(());
                r
            })
            .map_err(|source| ServeError::Io {
                what: "starting the flight thread",
                source,
            })?;
        println!("serving {label} on http://{local}/ (Ctrl-C to stop)");
        match opts.live.knob_slew.as_ref().map(|l| l.rates()) {
            Some((up, down)) => println!(
                "the first knob reaches the flight at most {up} per second up and {down} down"
            ),
            None => println!("every knob value is flown at once"),
        }
        let signal = shutdown_signal(ended_rx, shutdown_tx);
        let served = axum::serve(listener, http::router(state.clone()))
            .with_graceful_shutdown(signal)
            .await;
        stop.store(true, Ordering::Relaxed);
        // let the WebSocket sessions send their close frames (at most 1 s)
        let deadline = Instant::now() + Duration::from_secs(1);
        while state.viewers.load(Ordering::Relaxed) > 0 && Instant::now() < deadline {
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
        let flown = flight.join().map_err(|_| ServeError::FlightPanicked)?;
        served.map_err(|source| ServeError::Io {
            what: "serving",
            source,
        })?;
        flown?;
        println!("stopped");
        Ok(())
    })
}

/// Resolves on Ctrl-C, SIGTERM or the end of the flight loop, and tells the sessions.
async fn shutdown_signal(flight_ended: oneshot::Receiver<()>, tx: watch::Sender<bool>) {
    let ctrl_c = async {
        if tokio::signal::ctrl_c().await.is_err() {
            // without a handler, never resolve: the process is then stopped from outside
            std::future::pending::<()>().await;
        }
    };
    #[cfg(unix)]
    let terminate = async {
        use tokio::signal::unix::{signal, SignalKind};
        match signal(SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let terminate = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => eprintln!("stopping (Ctrl-C)"),
        _ = terminate => eprintln!("stopping (SIGTERM)"),
        _ = flight_ended => eprintln!("stopping: the flight loop ended"),
    }
    tx.send_replace(true);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn addresses_parse_with_a_bare_port_meaning_loopback() {
        assert_eq!(
            parse_addr("8080").unwrap(),
            "127.0.0.1:8080".parse().unwrap()
        );
        assert_eq!(
            parse_addr("[::1]:9000").unwrap(),
            "[::1]:9000".parse().unwrap()
        );
        assert!(parse_addr("localhost:8080").unwrap().ip().is_loopback());
        let e = parse_addr("no port").unwrap_err();
        assert!(e.contains("host:port"), "{e}");
    }

    #[test]
    fn only_loopback_is_served_without_the_flag() {
        let local: SocketAddr = "127.0.0.1:8080".parse().unwrap();
        let open: SocketAddr = "0.0.0.0:8080".parse().unwrap();
        assert!(check_bind(local, false).is_ok());
        let e = check_bind(open, false).unwrap_err();
        assert!(e.to_string().contains("--allow-remote"), "{e}");
        assert!(check_bind(open, true).is_ok());
    }
}
