//! A loopback OpenAI-compatible chat-completions server for tests, benchmarks and dry runs of a
//! labeling pipeline: it answers yes/no questions and point prompts deterministically from the
//! request's image (a hash, not vision), after a configurable delay, and can be told to fail,
//! throttle or answer garbage on a schedule. It counts what it was asked, so a test can check
//! that a resumed run asks nothing twice.

use std::collections::HashMap;
use std::io::{BufRead, BufReader, Read, Write};
use std::net::{TcpListener, TcpStream};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

use base64::Engine;
use serde::{Deserialize, Serialize};

use crate::core::error::{Error, Result};

/// How the mock server behaves.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MockVlmConfig {
    /// Delay before each answer, milliseconds.
    pub delay_ms: u64,
    /// Every n-th request gets HTTP 500 (0: never).
    pub fail_every: u64,
    /// Every n-th request gets HTTP 429 with `Retry-After: 0` (0: never).
    pub throttle_every: u64,
    /// Every n-th request gets a 200 whose body is not JSON (0: never).
    pub malformed_every: u64,
    /// The first n attempts at each (prompt, image) fail in turn with a 500, a 429 and a
    /// non-JSON 200 (deterministic flakiness, whatever the concurrency).
    pub flaky_first: u64,
}

/// What the server has been asked.
#[derive(Debug, Default)]
pub struct MockStats {
    /// Requests received, including failed ones.
    pub requests: AtomicU64,
    /// Answered requests per (prompt, image) key.
    pub answered: Mutex<HashMap<String, u64>>,
    /// Attempts per (prompt, image) key.
    pub attempts: Mutex<HashMap<String, u64>>,
    /// Requests being served right now.
    pub active: AtomicU64,
    /// The most requests ever served at once.
    pub peak_active: AtomicU64,
    /// Requests per bearer token of their `Authorization` header ("" for none).
    pub bearers: Mutex<HashMap<String, u64>>,
}

/// A running mock server; stops when dropped.
pub struct MockVlm {
    url: String,
    stats: Arc<MockStats>,
    stop: Arc<std::sync::atomic::AtomicBool>,
    accept: Option<JoinHandle<()>>,
}

/// The mock's answer to a prompt about a frame: "yes"/"no" for event prompts (those asking for
/// a single word), else one Molmo point; both a pure function of the image bytes.
pub fn mock_answer(prompt: &str, png: &[u8]) -> String {
    let h = crate::stages::label::openai::client::cache_key("mock", "", png);
    let byte = |i: usize| u8::from_str_radix(&h[2 * i..2 * i + 2], 16).unwrap_or(0);
    if prompt.contains("yes or no") {
        return if byte(0) % 3 == 0 { "Yes." } else { "No" }.to_string();
    }
    let (x, y) = (f64::from(byte(1)) / 2.55, f64::from(byte(2)) / 2.55);
    format!("<point x=\"{x:.1}\" y=\"{y:.1}\" alt=\"object\">object</point>")
}

impl MockVlm {
    /// Starts a server on a free loopback port: one thread per connection, HTTP/1.1 with
    /// keep-alive (a small hand-written server: tiny_http stalled reading bodies when many
    /// connections opened at once).
    pub fn start(config: MockVlmConfig) -> Result<Self> {
        let listener = TcpListener::bind("127.0.0.1:0").map_err(|e| Error::Dataflow(format!("mock VLM server: {e}")))?;
        let port = listener.local_addr().map_err(|e| Error::Dataflow(format!("mock VLM server: {e}")))?.port();
        let stats = Arc::new(MockStats::default());
        let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
        let (s, st) = (stats.clone(), stop.clone());
        let accept = std::thread::spawn(move || {
            for stream in listener.incoming() {
                if st.load(Ordering::SeqCst) {
                    break;
                }
                let Ok(stream) = stream else { continue };
                let (stats, config) = (s.clone(), config.clone());
                std::thread::spawn(move || connection(stream, &stats, &config));
            }
        });
        Ok(Self { url: format!("http://127.0.0.1:{port}/v1"), stats, stop, accept: Some(accept) })
    }

    /// The base URL (`http://127.0.0.1:PORT/v1`).
    pub fn url(&self) -> &str {
        &self.url
    }

    /// What it has been asked.
    pub fn stats(&self) -> &MockStats {
        &self.stats
    }

    /// The largest number of times one (prompt, image) was answered.
    pub fn most_repeats(&self) -> u64 {
        self.stats.answered.lock().map(|m| m.values().copied().max().unwrap_or(0)).unwrap_or(0)
    }
}

impl Drop for MockVlm {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        // Wake the accept loop so that it sees the flag.
        let _ = TcpStream::connect(self.url.trim_start_matches("http://").trim_end_matches("/v1"));
        if let Some(t) = self.accept.take() {
            let _ = t.join();
        }
    }
}

/// Serves the requests of one connection until the client closes it.
fn connection(stream: TcpStream, stats: &MockStats, config: &MockVlmConfig) {
    let _ = stream.set_nodelay(true);
    let Ok(write) = stream.try_clone() else { return };
    let (mut reader, mut writer) = (BufReader::new(stream), write);
    loop {
        let mut line = String::new();
        if reader.read_line(&mut line).map_or(true, |n| n == 0) {
            return;
        }
        let mut parts = line.split_whitespace();
        let (method, path) = (parts.next().unwrap_or("").to_string(), parts.next().unwrap_or("").to_string());
        let (mut length, mut bearer) = (0usize, String::new());
        loop {
            let mut header = String::new();
            if reader.read_line(&mut header).map_or(true, |n| n == 0) {
                return;
            }
            let header = header.trim_end();
            if header.is_empty() {
                break;
            }
            match header.split_once(':').map(|(k, v)| (k.trim().to_ascii_lowercase(), v.trim())) {
                Some((k, v)) if k == "content-length" => length = v.parse().unwrap_or(0),
                Some((k, v)) if k == "authorization" => bearer = v.strip_prefix("Bearer ").unwrap_or(v).to_string(),
                _ => {}
            }
        }
        if let Ok(mut bearers) = stats.bearers.lock() {
            *bearers.entry(bearer).or_default() += 1;
        }
        let mut body = vec![0; length];
        if reader.read_exact(&mut body).is_err() {
            return;
        }
        let now = stats.active.fetch_add(1, Ordering::SeqCst) + 1;
        stats.peak_active.fetch_max(now, Ordering::SeqCst);
        let (status, text, extra) = answer(&method, &path, &String::from_utf8_lossy(&body), stats, config);
        stats.active.fetch_sub(1, Ordering::SeqCst);
        let reason = match status {
            200 => "OK",
            404 => "Not Found",
            429 => "Too Many Requests",
            500 => "Internal Server Error",
            _ => "Bad Request",
        };
        let extra = extra.map_or(String::new(), |(k, v)| format!("{k}: {v}\r\n"));
        let head = format!("HTTP/1.1 {status} {reason}\r\nContent-Type: application/json\r\nContent-Length: {}\r\n{extra}\r\n", text.len());
        if writer.write_all(head.as_bytes()).and_then(|_| writer.write_all(text.as_bytes())).and_then(|_| writer.flush()).is_err() {
            return;
        }
    }
}

/// The reply to one request: status, body and an extra header.
fn answer(method: &str, path: &str, body: &str, stats: &MockStats, config: &MockVlmConfig) -> (u16, String, Option<(&'static str, &'static str)>) {
    let n = stats.requests.fetch_add(1, Ordering::SeqCst) + 1;
    let every = |k: u64| k > 0 && n.is_multiple_of(k);
    if path != "/v1/chat/completions" || method != "POST" {
        return (404, format!("{{\"error\": \"no route {method} {path}\"}}"), None);
    }
    std::thread::sleep(Duration::from_millis(config.delay_ms));
    let Some((prompt, png)) = parse_request(body) else {
        return (400, "{\"error\": \"expected one text part and one PNG data URL\"}".into(), None);
    };
    let key = crate::stages::label::openai::client::cache_key("", &prompt, &png);
    let attempt = stats.attempts.lock().map(|mut m| {
        let a = m.entry(key.clone()).or_default();
        *a += 1;
        *a
    });
    let flaky = attempt.ok().filter(|&a| a <= config.flaky_first).map(|a| a % 3);
    if every(config.fail_every) || flaky == Some(1) {
        return (500, "{\"error\": \"mock failure\"}".into(), None);
    }
    if every(config.throttle_every) || flaky == Some(2) {
        return (429, "{\"error\": \"slow down\"}".into(), Some(("Retry-After", "0")));
    }
    if every(config.malformed_every) || flaky == Some(0) {
        return (200, "<html>502 Bad Gateway</html>".into(), None);
    }
    let reply = mock_answer(&prompt, &png);
    if let Ok(mut m) = stats.answered.lock() {
        *m.entry(key).or_default() += 1;
    }
    (200, serde_json::json!({"object": "chat.completion", "choices": [{"index": 0, "message": {"role": "assistant", "content": reply}, "finish_reason": "stop"}]}).to_string(), None)
}

fn parse_request(body: &str) -> Option<(String, Vec<u8>)> {
    let value: serde_json::Value = serde_json::from_str(body).ok()?;
    let parts = value["messages"][0]["content"].as_array()?;
    let prompt = parts.iter().find_map(|p| p["text"].as_str())?.to_string();
    let url = parts.iter().find_map(|p| p["image_url"]["url"].as_str())?;
    let data = url.strip_prefix("data:image/png;base64,")?;
    Some((prompt, base64::engine::general_purpose::STANDARD.decode(data).ok()?))
}
