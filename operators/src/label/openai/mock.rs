//! A loopback OpenAI-compatible chat-completions server for tests, benchmarks and dry runs of a
//! labeling pipeline: it answers yes/no questions and point prompts deterministically from the
//! request's image (a hash, not vision), after a configurable delay, and can be told to fail,
//! throttle or answer garbage on a schedule. It counts what it was asked, so a test can check
//! that a resumed run asks nothing twice.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

use base64::Engine;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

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
    /// Handler threads (requests served at once).
    pub threads: usize,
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
}

/// A running mock server; stops when dropped.
pub struct MockVlm {
    url: String,
    stats: Arc<MockStats>,
    server: Arc<tiny_http::Server>,
    threads: Vec<JoinHandle<()>>,
}

/// The mock's answer to a prompt about a frame: "yes"/"no" for event prompts (those asking for
/// a single word), else one Molmo point; both a pure function of the image bytes.
pub fn mock_answer(prompt: &str, png: &[u8]) -> String {
    let h = crate::label::openai::client::cache_key("mock", "", png);
    let byte = |i: usize| u8::from_str_radix(&h[2 * i..2 * i + 2], 16).unwrap_or(0);
    if prompt.contains("yes or no") {
        return if byte(0) % 3 == 0 { "Yes." } else { "No" }.to_string();
    }
    let (x, y) = (f64::from(byte(1)) / 2.55, f64::from(byte(2)) / 2.55);
    format!("<point x=\"{x:.1}\" y=\"{y:.1}\" alt=\"object\">object</point>")
}

impl MockVlm {
    /// Starts a server on a free loopback port.
    pub fn start(config: MockVlmConfig) -> Result<Self> {
        let server = Arc::new(tiny_http::Server::http("127.0.0.1:0").map_err(|e| Error::Dataflow(format!("mock VLM server: {e}")))?);
        let port = server.server_addr().to_ip().map(|a| a.port()).ok_or_else(|| Error::Internal("mock server without an IP address".into()))?;
        let stats = Arc::new(MockStats::default());
        let threads = (0..config.threads.max(1))
            .map(|_| {
                let (server, stats, config) = (server.clone(), stats.clone(), config.clone());
                std::thread::spawn(move || {
                    while let Ok(request) = server.recv() {
                        serve(request, &stats, &config);
                    }
                })
            })
            .collect();
        Ok(Self { url: format!("http://127.0.0.1:{port}/v1"), stats, server, threads })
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
        for _ in &self.threads {
            self.server.unblock();
        }
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

fn serve(request: tiny_http::Request, stats: &MockStats, config: &MockVlmConfig) {
    let now = stats.active.fetch_add(1, Ordering::SeqCst) + 1;
    stats.peak_active.fetch_max(now, Ordering::SeqCst);
    answer(request, stats, config);
    stats.active.fetch_sub(1, Ordering::SeqCst);
}

fn answer(mut request: tiny_http::Request, stats: &MockStats, config: &MockVlmConfig) {
    let n = stats.requests.fetch_add(1, Ordering::SeqCst) + 1;
    let every = |k: u64| k > 0 && n % k == 0;
    let mut body = String::new();
    let reply = |request: tiny_http::Request, status: u16, text: String, extra: Option<(&str, &str)>| {
        let mut response = tiny_http::Response::from_string(text).with_status_code(status);
        if let Some((k, v)) = extra {
            if let Ok(h) = tiny_http::Header::from_bytes(k.as_bytes(), v.as_bytes()) {
                response = response.with_header(h);
            }
        }
        let _ = request.respond(response);
    };
    if request.url() != "/v1/chat/completions" || request.method() != &tiny_http::Method::Post {
        let text = format!("{{\"error\": \"no route {} {}\"}}", request.method(), request.url());
        return reply(request, 404, text, None);
    }
    if request.as_reader().read_to_string(&mut body).is_err() {
        return reply(request, 400, "unreadable body".into(), None);
    }
    std::thread::sleep(Duration::from_millis(config.delay_ms));
    let Some((prompt, png)) = parse_request(&body) else {
        return reply(request, 400, "{\"error\": \"expected one text part and one PNG data URL\"}".into(), None);
    };
    let key = crate::label::openai::client::cache_key("", &prompt, &png);
    let attempt = stats.attempts.lock().map(|mut m| {
        let a = m.entry(key.clone()).or_default();
        *a += 1;
        *a
    });
    let flaky = attempt.ok().filter(|&a| a <= config.flaky_first).map(|a| a % 3);
    if every(config.fail_every) || flaky == Some(1) {
        return reply(request, 500, "{\"error\": \"mock failure\"}".into(), None);
    }
    if every(config.throttle_every) || flaky == Some(2) {
        return reply(request, 429, "{\"error\": \"slow down\"}".into(), Some(("Retry-After", "0")));
    }
    if every(config.malformed_every) || flaky == Some(0) {
        return reply(request, 200, "<html>502 Bad Gateway</html>".into(), None);
    }
    let answer = mock_answer(&prompt, &png);
    if let Ok(mut m) = stats.answered.lock() {
        *m.entry(key).or_default() += 1;
    }
    let text = serde_json::json!({"object": "chat.completion", "choices": [{"index": 0, "message": {"role": "assistant", "content": answer}, "finish_reason": "stop"}]}).to_string();
    reply(request, 200, text, Some(("Content-Type", "application/json")));
}

fn parse_request(body: &str) -> Option<(String, Vec<u8>)> {
    let value: serde_json::Value = serde_json::from_str(body).ok()?;
    let parts = value["messages"][0]["content"].as_array()?;
    let prompt = parts.iter().find_map(|p| p["text"].as_str())?.to_string();
    let url = parts.iter().find_map(|p| p["image_url"]["url"].as_str())?;
    let data = url.strip_prefix("data:image/png;base64,")?;
    Some((prompt, base64::engine::general_purpose::STANDARD.decode(data).ok()?))
}
