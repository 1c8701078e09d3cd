//! `fly --serve` driven in headless Chromium through the DevTools protocol: the page loads and
//! receives frames, the drone moves, dragging the TWR slider with the mouse changes the knob the
//! simulator flies with (read back from `GET /api/state`), a second viewer gets the same
//! flight, a screenshot is taken, and Ctrl-C (SIGINT) stops the server cleanly.
//!
//! Skips (passes, with a message) when no Chromium is found: set `CHROMIUM=/path/to/chromium`
//! or install Debian's `chromium` (`.ci/run` does). The screenshot is written to
//! `$FLY_SERVE_SCREENSHOT`, default `<target>/tmp/fly-serve.png`, taken
//! `$FLY_SERVE_SCREENSHOT_DELAY_S` (default 2) seconds after the knob is turned.

mod common;

use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use base64::Engine;
use common::{http_get, lines_of, wait_line, wait_until, Killed, Server};
use serde_json::{json, Value};
use tungstenite::stream::MaybeTlsStream;
use tungstenite::{Message, WebSocket};

fn find_chromium() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("CHROMIUM") {
        let p = PathBuf::from(p);
        return p.is_file().then_some(p);
    }
    let names = [
        "chromium",
        "chromium-browser",
        "google-chrome",
        "google-chrome-stable",
        "chrome",
        "headless_shell",
    ];
    let path = std::env::var_os("PATH")?;
    std::env::split_paths(&path)
        .flat_map(|dir| names.iter().map(move |n| dir.join(n)))
        .find(|p| p.is_file())
}

/// A DevTools protocol session on one page target.
struct Cdp {
    ws: WebSocket<MaybeTlsStream<TcpStream>>,
    next_id: u64,
}

impl Cdp {
    fn connect(url: &str) -> Self {
        let (ws, _) = tungstenite::connect(url).expect("DevTools WebSocket");
        if let MaybeTlsStream::Plain(s) = ws.get_ref() {
            s.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
        }
        Self { ws, next_id: 1 }
    }

    fn call(&mut self, method: &str, params: Value) -> Value {
        let id = self.next_id;
        self.next_id += 1;
        let msg = json!({"id": id, "method": method, "params": params});
        self.ws.send(Message::text(msg.to_string())).unwrap();
        loop {
            let m = self.ws.read().expect("DevTools answer");
            let Ok(text) = m.to_text() else { continue };
            let v: Value = serde_json::from_str(text).expect("DevTools JSON");
            if v["id"] == id {
                assert!(v.get("error").is_none(), "{method}: {}", v["error"]);
                return v["result"].clone();
            }
        }
    }

    /// Evaluates a JS expression in the page; its value.
    fn eval(&mut self, expr: &str) -> Value {
        let r = self.call(
            "Runtime.evaluate",
            json!({"expression": expr, "returnByValue": true}),
        );
        assert!(r.get("exceptionDetails").is_none(), "{expr}: {r}");
        r["result"]["value"].clone()
    }

    fn mouse(&mut self, kind: &str, x: f64, y: f64, buttons: u32) {
        self.call(
            "Input.dispatchMouseEvent",
            json!({"type": kind, "x": x, "y": y, "button": "left",
                   "buttons": buttons, "clickCount": 1}),
        );
    }
}

fn pos(frame: &Value) -> [f64; 3] {
    let p = &frame["pos"];
    [0, 1, 2].map(|i| p[i].as_f64().expect("pos is numbers"))
}

#[test]
fn the_page_flies_the_policy_and_its_slider_turns_the_knob() {
    let Some(chromium) = find_chromium() else {
        println!(
            "SKIPPED serve_page: no chromium found (set CHROMIUM=/path or `apt-get install chromium`)"
        );
        return;
    };
    let t0 = Instant::now();

    // the server, on a free loopback port
    let server = Server::start();
    let (host, url) = (server.host.clone(), server.url.clone());
    println!("server at {url} after {:.2?}", t0.elapsed());

    // the browser
    let profile = tempfile::tempdir().unwrap();
    let mut browser = Command::new(&chromium)
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-dev-shm-usage",
            "--no-first-run",
            "--no-default-browser-check",
            "--disable-background-networking",
            "--hide-scrollbars",
            "--mute-audio",
            "--window-size=1280,800",
            "--remote-debugging-port=0",
        ])
        .arg(format!("--user-data-dir={}", profile.path().display()))
        .arg("about:blank")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start chromium");
    let browser_err = lines_of(browser.stderr.take().unwrap());
    let _browser = Killed(browser);
    let line = wait_line(
        &browser_err,
        "DevTools listening on ws://",
        Duration::from_secs(30),
        "chromium",
    );
    let devtools = line
        .split("ws://")
        .nth(1)
        .and_then(|s| s.split('/').next())
        .unwrap()
        .to_string();
    let mut page_ws = None;
    wait_until("a page target", Duration::from_secs(10), || {
        let targets: Value = serde_json::from_str(&http_get(&devtools, "/json/list")).unwrap();
        page_ws = targets
            .as_array()
            .and_then(|ts| ts.iter().find(|t| t["type"] == "page"))
            .and_then(|t| t["webSocketDebuggerUrl"].as_str().map(String::from));
        page_ws.is_some()
    });
    let mut cdp = Cdp::connect(&page_ws.unwrap());
    cdp.call(
        "Emulation.setDeviceMetricsOverride",
        json!({"width": 1280, "height": 800, "deviceScaleFactor": 1, "mobile": false}),
    );
    cdp.call("Page.navigate", json!({ "url": url }));
    println!("browser up after {:.2?}", t0.elapsed());

    // the page loads, says hello and receives frames
    wait_until("the page's first frames", Duration::from_secs(20), || {
        cdp.eval("!!(window.fly && window.fly.hello && window.fly.frames > 25)") == json!(true)
    });
    let title = cdp.eval("document.getElementById('what').textContent");
    assert!(title.as_str().unwrap().contains("film*-c"), "{title}");

    // the drone moves, in the simulator and on the page
    let s1 = server.state();
    let page1 = cdp.eval("window.fly.last.pos");
    std::thread::sleep(Duration::from_millis(500));
    let s2 = server.state();
    let page2 = cdp.eval("window.fly.last.pos");
    let (p1, p2) = (pos(&s1["frame"]), pos(&s2["frame"]));
    let moved = (0..3).map(|i| (p2[i] - p1[i]).powi(2)).sum::<f64>().sqrt();
    assert!(moved > 1.0, "the drone moved {moved} m in 0.5 s");
    assert_ne!(page1, page2, "the page's drone did not move");
    let dt_sim = s2["frame"]["t"].as_f64().unwrap() - s1["frame"]["t"].as_f64().unwrap();
    println!("in 0.5 s wall: {dt_sim:.3} s sim, {moved:.2} m flown");
    assert_eq!(
        s1["frame"]["knob"],
        json!([4.5]),
        "the flight starts at TWR 4.5"
    );

    // after a lap at TWR 4.5, as the drone passes gate 1 (where `fly` turns its knob too; a
    // big drop just before a fast turn can crash it), drag the TWR slider with the mouse from
    // its thumb (4.5, right end) to 15 % of its width
    wait_until("a lap and a gate-1 pass", Duration::from_secs(20), || {
        let f = &server.state()["frame"];
        f["next_gate"] == 1 && f["lap_times"].as_array().is_some_and(|l| !l.is_empty())
    });
    let rect = cdp.eval(
        "(() => { const r = document.getElementById('knob-twr').getBoundingClientRect(); \
         return [r.left, r.top, r.width, r.height]; })()",
    );
    let r: Vec<f64> = rect
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    let (y, x_from, x_to) = (r[1] + r[3] / 2.0, r[0] + r[2] - 6.0, r[0] + 0.15 * r[2]);
    cdp.mouse("mousePressed", x_from, y, 1);
    for k in 1..=5 {
        let x = x_from + (x_to - x_from) * k as f64 / 5.0;
        cdp.mouse("mouseMoved", x, y, 1);
    }
    cdp.mouse("mouseReleased", x_to, y, 0);
    let turned = Instant::now();
    let on_page = cdp
        .eval("parseFloat(document.getElementById('knob-twr').value)")
        .as_f64()
        .unwrap();
    assert!(
        (1.6..3.0).contains(&on_page),
        "the slider reads {on_page} after the drag"
    );
    let mut seen = 0.0;
    wait_until(
        "the simulator to fly with the slider's TWR",
        Duration::from_secs(5),
        || {
            let s = server.state();
            seen = s["frame"]["knob"][0].as_f64().unwrap_or(f64::NAN);
            (seen - on_page).abs() < 1e-4
        },
    );
    println!(
        "slider set TWR {on_page:.2}; the simulator flew with it {:.0?} after the mouse release \
         (via /api/state polling)",
        turned.elapsed()
    );
    assert_eq!(cdp.eval("window.fly.errors.length"), json!(0));

    // a second viewer sees the same flight and the knob as turned
    let (mut second, _) = tungstenite::connect(format!("ws://{host}/ws")).expect("second viewer");
    let hello: Value = serde_json::from_str(second.read().unwrap().to_text().unwrap()).unwrap();
    assert_eq!(hello["type"], "hello");
    assert!(
        (hello["knob"][0].as_f64().unwrap() - on_page).abs() < 1e-4,
        "{hello}"
    );
    assert_eq!(server.state()["viewers"], 2);
    let (listen, mut frames, mut span) = (Instant::now(), 0, [f64::NAN; 2]);
    while listen.elapsed() < Duration::from_secs(1) {
        let m: Value = serde_json::from_str(second.read().unwrap().to_text().unwrap()).unwrap();
        if m["type"] == "frame" {
            frames += 1;
            let t = m["t"].as_f64().unwrap();
            span = [span[0].min(t), span[1].max(t)];
        }
    }
    assert!(frames > 0, "the second viewer got no frame");
    println!(
        "second viewer: {frames} frames in 1 s of wall time, {:.2} s of sim time",
        span[1] - span[0]
    );
    second.close(None).unwrap();

    // let the slower line show in the trail, then take the screenshot
    let settle = std::env::var("FLY_SERVE_SCREENSHOT_DELAY_S")
        .ok()
        .and_then(|s| s.parse::<f64>().ok())
        .unwrap_or(2.0);
    std::thread::sleep(Duration::from_secs_f64(settle));
    let stats = cdp.eval(
        "[window.fly.msgRate, window.fly.fps, window.fly.last.rtf, window.fly.last.load, \
          window.fly.last.t]",
    );
    let behind = server.state()["frame"]["t"].as_f64().unwrap() - stats[4].as_f64().unwrap();
    println!(
        "page: {} frames/s received, {} fps drawn; sim real-time factor {:.4}, load {:.2} %; \
         page {behind:.3} s behind the simulator",
        stats[0],
        stats[1],
        stats[2].as_f64().unwrap(),
        100.0 * stats[3].as_f64().unwrap()
    );
    let shot = cdp.call("Page.captureScreenshot", json!({"format": "png"}));
    let png = base64::engine::general_purpose::STANDARD
        .decode(shot["data"].as_str().unwrap())
        .unwrap();
    assert!(png.starts_with(b"\x89PNG\r\n\x1a\n") && png.len() > 10_000);
    let out = std::env::var_os("FLY_SERVE_SCREENSHOT")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_TARGET_TMPDIR")).join("fly-serve.png"));
    std::fs::write(&out, &png).unwrap();
    println!("screenshot: {} ({} bytes)", out.display(), png.len());
    let _ = cdp.call("Browser.close", json!({}));

    // Ctrl-C stops the server cleanly
    server.interrupt();
    println!("test took {:.2?}", t0.elapsed());
}
