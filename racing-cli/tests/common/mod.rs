//! Helpers of the binaries' tests: a tiny training run; for the `fly --serve` tests, start the
//! server as a child process on a free loopback port, read its output, GET its JSON, stop it
//! with SIGINT (Ctrl-C).

// each test binary uses a different subset
#![allow(dead_code)]

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::mpsc::{channel, Receiver};
use std::time::{Duration, Instant};

use serde_json::Value;

/// A child process killed when the test ends, however it ends.
pub struct Killed(pub Child);

impl Drop for Killed {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Lines of a child's output, read on a thread.
pub fn lines_of(r: impl Read + Send + 'static) -> Receiver<String> {
    let (tx, rx) = channel();
    std::thread::spawn(move || {
        for line in BufReader::new(r).lines().map_while(Result::ok) {
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    rx
}

/// Waits for a line containing `needle`; returns it.
pub fn wait_line(rx: &Receiver<String>, needle: &str, timeout: Duration, what: &str) -> String {
    let end = Instant::now() + timeout;
    loop {
        let left = end.saturating_duration_since(Instant::now());
        match rx.recv_timeout(left) {
            Ok(line) if line.contains(needle) => return line,
            Ok(_) => {}
            Err(e) => panic!("{what}: no line with `{needle}` within {timeout:?} ({e})"),
        }
    }
}

/// Polls `ok` every 20 ms until it holds; panics after `timeout`.
pub fn wait_until(what: &str, timeout: Duration, mut ok: impl FnMut() -> bool) {
    let end = Instant::now() + timeout;
    while !ok() {
        assert!(
            Instant::now() < end,
            "timed out after {timeout:?} waiting for {what}"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// `GET path` from `host_port`; the body (read up to its `Content-Length`: Chromium's DevTools
/// server keeps the connection open).
pub fn http_get(host_port: &str, path: &str) -> String {
    let mut s = TcpStream::connect(host_port).expect("connect for GET");
    s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    write!(
        s,
        "GET {path} HTTP/1.1\r\nHost: {host_port}\r\nConnection: close\r\n\r\n"
    )
    .unwrap();
    let mut buf = Vec::new();
    let mut chunk = [0u8; 16384];
    let mut body_at_len = None;
    loop {
        if let Some((at, len)) = body_at_len {
            if buf.len() >= at + len {
                break;
            }
        } else if let Some(i) = buf.windows(4).position(|w| w == b"\r\n\r\n") {
            let head = String::from_utf8_lossy(&buf[..i]).to_ascii_lowercase();
            assert!(head.starts_with("http/1.1 200"), "GET {path}: {head}");
            let len = head
                .lines()
                .find_map(|l| l.strip_prefix("content-length:"))
                .map(|v| v.trim().parse::<usize>().expect("a length"))
                .expect("a Content-Length");
            body_at_len = Some((i + 4, len));
            continue;
        }
        let n = s.read(&mut chunk).expect("read GET answer");
        assert!(n > 0, "GET {path}: connection closed early");
        buf.extend_from_slice(&chunk[..n]);
    }
    let (at, len) = body_at_len.unwrap();
    String::from_utf8(buf[at..at + len].to_vec()).expect("a UTF-8 body")
}

/// `fly --serve` running as a child process.
pub struct Server {
    child: Killed,
    out: Receiver<String>,
    /// `127.0.0.1:PORT`.
    pub host: String,
    /// `http://127.0.0.1:PORT/`.
    pub url: String,
}

impl Server {
    /// Starts `fly --serve 127.0.0.1:0` (the shipped default policy) and waits for its address.
    pub fn start() -> Self {
        Self::start_with(&[])
    }

    /// The same with more `fly` flags.
    pub fn start_with(args: &[&str]) -> Self {
        let mut child = Command::new(env!("CARGO_BIN_EXE_fly"))
            .args(["--serve", "127.0.0.1:0"])
            .args(args)
            .env("RAYON_NUM_THREADS", "1")
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("start fly --serve");
        let out = lines_of(child.stdout.take().unwrap());
        let child = Killed(child);
        let line = wait_line(&out, "http://", Duration::from_secs(60), "fly --serve");
        let url = line[line.find("http://").unwrap()..]
            .split_whitespace()
            .next()
            .unwrap()
            .to_string();
        let host = url
            .trim_start_matches("http://")
            .trim_end_matches('/')
            .to_string();
        Self {
            child,
            out,
            host,
            url,
        }
    }

    /// `GET /api/state`.
    pub fn state(&self) -> Value {
        serde_json::from_str(&http_get(&self.host, "/api/state")).expect("state is JSON")
    }

    /// Sends SIGINT (what Ctrl-C sends) and checks that the server exits 0 within 5 s,
    /// saying `stopped`.
    pub fn interrupt(mut self) {
        let pid = self.child.0.id().to_string();
        let sent = Command::new("kill").args(["-INT", &pid]).status().unwrap();
        assert!(sent.success(), "kill -INT {pid}");
        let end = Instant::now() + Duration::from_secs(5);
        let status = loop {
            if let Some(s) = self.child.0.try_wait().unwrap() {
                break s;
            }
            assert!(
                Instant::now() < end,
                "fly --serve still running 5 s after SIGINT"
            );
            std::thread::sleep(Duration::from_millis(20));
        };
        assert!(status.success(), "fly --serve exited with {status}");
        wait_line(&self.out, "stopped", Duration::from_secs(1), "fly --serve");
    }
}

/// Trains a one-update racing run of width 16 / 32 into `out` with the extra `args`.
pub fn tiny_run(dir: &Path, out: &Path, args: &[&str]) {
    let cfg = dir.join("tiny.toml");
    std::fs::write(
        &cfg,
        "hidden = 16\nvalue_hidden = 32\nnum_envs = 4\ntotal_steps = 64\n\
         [ppo]\nn_steps = 16\nn_epochs = 1\nnum_minibatches = 1\n",
    )
    .expect("write config");
    let o = Command::new(env!("CARGO_BIN_EXE_train"))
        .arg("--config")
        .arg(&cfg)
        .arg("--out")
        .arg(out)
        .args(args)
        .arg("--no-progress")
        .env("RAYON_NUM_THREADS", "1")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .output()
        .expect("run train");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}
