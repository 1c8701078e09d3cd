//! `fly --serve` without a browser: the page is served with no external resource, a WebSocket
//! viewer gets `hello` then real-time frames, `set_knob` turns the knob the simulator flies
//! with (clamped to the trained range), bad messages get an `error` answer, and SIGINT closes
//! the viewer's socket and stops the server with exit code 0.

mod common;

use std::net::TcpStream;
use std::time::{Duration, Instant};

use common::{http_get, Server};
use serde_json::{json, Value};
use tungstenite::stream::MaybeTlsStream;
use tungstenite::{Message, WebSocket};

type Ws = WebSocket<MaybeTlsStream<TcpStream>>;

fn next_of(ws: &mut Ws, kind: &str) -> Value {
    loop {
        let m = ws.read().expect("a message");
        let v: Value = serde_json::from_str(m.to_text().expect("text")).expect("JSON");
        if v["type"] == kind {
            return v;
        }
    }
}

fn set_knob(ws: &mut Ws, name: &str, value: f64) {
    let m = json!({"type": "set_knob", "name": name, "value": value});
    ws.send(Message::text(m.to_string())).unwrap();
}

/// Frames read until one flies with `knob`; how many came before it.
fn frames_until_knob(ws: &mut Ws, knob: f64) -> usize {
    for n in 0..250 {
        let f = next_of(ws, "frame");
        if (f["knob"][0].as_f64().unwrap() - knob).abs() < 1e-6 {
            return n;
        }
    }
    panic!("no frame flew with knob {knob} within 5 s of frames");
}

#[test]
fn a_websocket_viewer_flies_and_turns_the_knob() {
    // at once, so that the value asked is flown from the next frame (the default ramps it)
    let server = Server::start_with(&["--knob-at-once"]);

    let page = http_get(&server.host, "/");
    assert!(
        page.contains("<canvas id=\"top\">"),
        "the page has its canvas"
    );
    for external in ["src=\"http", "href=\"http", "@import", "//cdn"] {
        assert!(!page.contains(external), "the page loads `{external}`");
    }

    let (mut ws, _) = tungstenite::connect(format!("ws://{}/ws", server.host)).unwrap();
    let hello = next_of(&mut ws, "hello");
    assert_eq!(hello["track"]["name"], "split_s");
    assert_eq!(hello["track"]["gates"].as_array().unwrap().len(), 7);
    assert_eq!(hello["knobs"][0]["name"], "twr");
    assert_eq!(hello["knobs"][0]["min"], 1.6);
    assert_eq!(hello["knobs"][0]["max"], 4.5);
    assert_eq!(hello["knob"], json!([4.5]));
    assert_eq!(hello["policy_rate_hz"], 50.0);
    assert_eq!(hello["physics_dt"], 0.001);

    // frames come at the control rate, 20 ms of sim time apart
    let a = next_of(&mut ws, "frame");
    let b = next_of(&mut ws, "frame");
    let dt = b["t"].as_f64().unwrap() - a["t"].as_f64().unwrap();
    assert!((dt - 0.02).abs() < 1e-9, "frames {dt} s apart");
    assert_eq!(a["knob"], json!([4.5]));

    // turn the knob; the simulator flies with it within a frame or two
    let sent = Instant::now();
    set_knob(&mut ws, "twr", 3.0);
    let before = frames_until_knob(&mut ws, 3.0);
    println!(
        "knob 3.0 flown {:.0?} after sending, {before} frames with the old value in between",
        sent.elapsed()
    );
    let st = server.state();
    assert_eq!(st["knob_requested"], json!([3.0]));
    assert_eq!(st["viewers"], 1);

    // outside the trained range: clamped
    set_knob(&mut ws, "twr", 9.0);
    frames_until_knob(&mut ws, 4.5);
    assert_eq!(server.state()["knob_requested"], json!([4.5]));

    // bad messages: an error answer, nothing changes
    ws.send(Message::text("twr=2")).unwrap();
    let e = next_of(&mut ws, "error");
    assert!(e["message"].as_str().unwrap().contains("set_knob"), "{e}");
    set_knob(&mut ws, "speed", 2.0);
    let e = next_of(&mut ws, "error");
    assert_eq!(e["message"], "no knob `speed`; this policy's knobs: twr");
    assert_eq!(server.state()["knob_requested"], json!([4.5]));

    // Ctrl-C: the viewer's socket is closed by the server, which exits 0
    server.interrupt();
    let end = Instant::now() + Duration::from_secs(2);
    loop {
        match ws.read() {
            Ok(Message::Close(frame)) => {
                let reason = frame.map(|f| f.reason.to_string()).unwrap_or_default();
                assert_eq!(reason, "server shutting down");
                break;
            }
            Ok(_) => assert!(Instant::now() < end, "no close frame"),
            Err(e) => panic!("the socket ended without a close frame: {e}"),
        }
    }
}

/// Jumps the live knob from 4.5 to 3.0 and checks that the flight gets it as a ramp of at most
/// `rate` TWR/s (`rate / 50` per 20 ms frame) that arrives after `ramp_frames` frames of ramp,
/// while the state reports the value asked for at once.
fn the_live_knob_ramps_at(server: Server, rate: f64, ramp_frames: std::ops::RangeInclusive<usize>) {
    let (mut ws, _) = tungstenite::connect(format!("ws://{}/ws", server.host)).unwrap();
    next_of(&mut ws, "hello");
    let first = next_of(&mut ws, "frame");
    assert_eq!(first["knob"], json!([4.5]));
    set_knob(&mut ws, "twr", 3.0);
    let per_frame = rate / 50.0;
    let mut last = 4.5;
    let mut ramp = 0;
    for _ in 0..250 {
        let k = next_of(&mut ws, "frame")["knob"][0].as_f64().unwrap();
        assert!(
            last - k <= per_frame + 1e-5 && k <= last + 1e-9,
            "{last} -> {k}"
        );
        if k < last {
            ramp += 1;
        }
        last = k;
        if (k - 3.0).abs() < 1e-6 {
            break;
        }
    }
    assert!(
        (last - 3.0).abs() < 1e-6,
        "not at 3.0 after 5 s of frames: {last}"
    );
    assert!(ramp_frames.contains(&ramp), "{ramp} frames of ramp");
    assert_eq!(server.state()["knob_requested"], json!([3.0]));
    server.interrupt();
}

/// `fly --serve --knob-slew 2`: 0.04 per frame, about 0.75 s of frames.
#[test]
fn a_slew_limited_live_knob_ramps_to_the_asked_value() {
    the_live_knob_ramps_at(Server::start_with(&["--knob-slew", "2"]), 2.0, 36..=39);
}

/// `fly --serve` alone limits a TWR knob to 1 TWR/s: 0.02 per frame, about 1.5 s of frames.
#[test]
fn the_live_twr_knob_ramps_at_1_twr_per_second_by_default() {
    the_live_knob_ramps_at(Server::start(), 1.0, 73..=77);
}
