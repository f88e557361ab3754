//! A client for OpenAI-compatible chat-completions servers (vLLM, SGLang, Ollama, mistral.rs):
//! one text prompt and one PNG frame per request, a bounded number of requests in flight,
//! timeouts, retries with exponential backoff on 429, 5xx and transport errors, and an
//! on-disk response cache keyed by (model, max_tokens, prompt, image) so that a rerun or a resumed run
//! sends nothing twice.
//!
//! The API key is read from the environment variable the config names and is never logged
//! (the client's `Debug` hides it).

use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::time::Duration;

use base64::Engine;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::core::error::{Error, Result};
use crate::stages::label::openai::parse::preview;

/// Connection, concurrency, retry and cache settings of one model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ClientConfig {
    /// Base URLs ending before `/chat/completions` (e.g. `http://localhost:8000/v1`); requests
    /// go round-robin over them.
    pub endpoints: Vec<String>,
    /// Per timely worker endpoint lists: worker `w` uses `worker_endpoints[w % len]` (empty:
    /// every worker uses `endpoints`).
    pub worker_endpoints: Vec<Vec<String>>,
    /// The served model name.
    pub model: String,
    /// Name of the environment variable holding the API key (empty: no key).
    pub api_key_env: String,
    /// Requests in flight at once, per worker.
    pub max_in_flight: usize,
    /// Timeout of one request, seconds.
    pub timeout_s: f64,
    /// Retries after a 429, a 5xx, a timeout or a broken reply.
    pub max_retries: u32,
    /// First backoff, milliseconds; doubled on each retry (a `Retry-After` header wins).
    pub backoff_ms: u64,
    /// `max_tokens` of each completion.
    pub max_tokens: u32,
    /// Directory of the response cache (empty: no cache).
    pub cache_dir: PathBuf,
}

impl Default for ClientConfig {
    fn default() -> Self {
        Self {
            endpoints: vec!["http://localhost:8000/v1".into()],
            worker_endpoints: Vec::new(),
            model: String::new(),
            api_key_env: String::new(),
            max_in_flight: 16,
            timeout_s: 60.0,
            max_retries: 5,
            backoff_ms: 500,
            max_tokens: 64,
            cache_dir: PathBuf::from("vlm-cache"),
        }
    }
}

impl ClientConfig {
    /// What decides the replies (model and completion length), for provenance fingerprints:
    /// where the servers are, how many requests fly at once, retries and the cache location
    /// do not change a label, so a run resumes across changes to them.
    pub fn provenance(&self) -> serde_json::Value {
        serde_json::json!({ "model": self.model, "max_tokens": self.max_tokens })
    }
}

/// One request: a prompt and a PNG frame.
#[derive(Debug, Clone, Copy)]
pub struct ChatRequest<'a> {
    /// The text prompt.
    pub prompt: &'a str,
    /// The frame, PNG bytes.
    pub png: &'a [u8],
}

/// Counters of a client, for tests and benchmarks.
#[derive(Debug, Default)]
pub struct ClientStats {
    /// Requests sent (each retry counts).
    pub sent: AtomicU64,
    /// Replies served from the cache.
    pub cached: AtomicU64,
    /// Retries after a retryable failure.
    pub retries: AtomicU64,
}

/// The client; see the module docs.
pub struct VlmClient {
    config: ClientConfig,
    endpoints: Vec<String>,
    api_key: Option<String>,
    agent: ureq::Agent,
    next_endpoint: AtomicUsize,
    /// Counters.
    pub stats: ClientStats,
}

impl std::fmt::Debug for VlmClient {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("VlmClient")
            .field("model", &self.config.model)
            .field("endpoints", &self.endpoints)
            .field("api_key", &self.api_key.as_ref().map(|_| "<hidden>"))
            .finish()
    }
}

/// Why one attempt failed.
enum Attempt {
    /// Worth another try (429, 5xx, timeout, connection error, unreadable body).
    Retry(String, Option<Duration>),
    /// Will not get better (other 4xx, a reply without content).
    Fatal(String),
}

impl VlmClient {
    /// A client for timely worker `worker`; `what` names the labeler in errors.
    pub fn new(config: &ClientConfig, worker: usize, what: &str) -> Result<Self> {
        let endpoints =
            if config.worker_endpoints.is_empty() { config.endpoints.clone() } else { config.worker_endpoints[worker % config.worker_endpoints.len()].clone() };
        if endpoints.is_empty() || endpoints.iter().any(|e| !(e.starts_with("http://") || e.starts_with("https://"))) {
            return Err(Error::Config(format!("{what}: endpoints must be http(s) base URLs, got {endpoints:?}")));
        }
        if config.model.is_empty() {
            return Err(Error::Config(format!("{what}: model must name the served model")));
        }
        // Written so that NaN fails too; infinity would overflow a Duration.
        if config.max_in_flight == 0 || !(config.timeout_s.is_finite() && config.timeout_s > 0.0) {
            return Err(Error::Config(format!(
                "{what}: max_in_flight >= 1 and a finite timeout_s > 0 are required, got {} and {}",
                config.max_in_flight, config.timeout_s
            )));
        }
        let api_key = if config.api_key_env.is_empty() {
            None
        } else {
            Some(std::env::var(&config.api_key_env).map_err(|_| Error::Config(format!("{what}: the API key variable {} is not set", config.api_key_env)))?)
        };
        let agent = ureq::Agent::config_builder()
            .timeout_global(Some(Duration::from_secs_f64(config.timeout_s)))
            .http_status_as_error(false)
            .max_idle_connections_per_host(config.max_in_flight.max(2))
            .build()
            .new_agent();
        Ok(Self { config: config.clone(), endpoints, api_key, agent, next_endpoint: AtomicUsize::new(worker), stats: ClientStats::default() })
    }

    /// Answers every request, at most `max_in_flight` at once; replies in request order.
    pub fn complete_all(&self, requests: &[ChatRequest<'_>]) -> Vec<Result<String>> {
        let results: Mutex<Vec<Option<Result<String>>>> = Mutex::new((0..requests.len()).map(|_| None).collect());
        let next = AtomicUsize::new(0);
        std::thread::scope(|scope| {
            for _ in 0..self.config.max_in_flight.min(requests.len()) {
                scope.spawn(|| {
                    loop {
                        let i = next.fetch_add(1, Ordering::Relaxed);
                        let Some(request) = requests.get(i) else { break };
                        let reply = self.complete(request);
                        if let Ok(mut r) = results.lock() {
                            r[i] = Some(reply);
                        }
                    }
                });
            }
        });
        results.into_inner().unwrap_or_default().into_iter().map(|r| r.unwrap_or_else(|| Err(Error::Internal("a request was never answered".into())))).collect()
    }

    /// Answers one request: from the cache, else from a server (with retries), then cached.
    pub fn complete(&self, request: &ChatRequest<'_>) -> Result<String> {
        let key = request_key(&self.config.model, self.config.max_tokens, request.prompt, request.png);
        if let Some(reply) = self.cached(&key) {
            self.stats.cached.fetch_add(1, Ordering::Relaxed);
            return Ok(reply);
        }
        let body = serde_json::json!({
            "model": self.config.model,
            "messages": [{"role": "user", "content": [
                {"type": "text", "text": request.prompt},
                {"type": "image_url", "image_url": {"url": format!("data:image/png;base64,{}", base64::engine::general_purpose::STANDARD.encode(request.png))}},
            ]}],
            "temperature": 0,
            "max_tokens": self.config.max_tokens,
        })
        .to_string();
        let mut backoff = Duration::from_millis(self.config.backoff_ms);
        for attempt in 0..=self.config.max_retries {
            let endpoint = &self.endpoints[self.next_endpoint.fetch_add(1, Ordering::Relaxed) % self.endpoints.len()];
            self.stats.sent.fetch_add(1, Ordering::Relaxed);
            match self.attempt(endpoint, &body) {
                Ok(reply) => {
                    self.store(&key, &reply)?;
                    return Ok(reply);
                }
                Err(Attempt::Fatal(why)) => {
                    return Err(Error::Remote { endpoint: without_credentials(endpoint), message: format!("model {}: {why}", self.config.model) });
                }
                Err(Attempt::Retry(why, wait)) => {
                    if attempt == self.config.max_retries {
                        return Err(Error::Remote {
                            endpoint: without_credentials(endpoint),
                            message: format!("model {}: {why}; gave up after {} retries", self.config.model, self.config.max_retries),
                        });
                    }
                    self.stats.retries.fetch_add(1, Ordering::Relaxed);
                    std::thread::sleep(wait.unwrap_or(backoff).min(Duration::from_secs(60)));
                    backoff = (backoff * 2).min(Duration::from_secs(30));
                }
            }
        }
        Err(Error::Internal("retry loop ended".into()))
    }

    fn attempt(&self, endpoint: &str, body: &str) -> std::result::Result<String, Attempt> {
        let url = format!("{}/chat/completions", endpoint.trim_end_matches('/'));
        let mut request = self.agent.post(&url).header("Content-Type", "application/json");
        if let Some(key) = &self.api_key {
            request = request.header("Authorization", format!("Bearer {key}"));
        }
        let mut response = request.send(body).map_err(|e| Attempt::Retry(format!("request failed: {e}"), None))?;
        let status = response.status().as_u16();
        let retry_after = response.headers().get("retry-after").and_then(|v| v.to_str().ok()).and_then(retry_after_seconds);
        let text = response.body_mut().read_to_string().map_err(|e| Attempt::Retry(format!("reading the reply: {e}"), None))?;
        match status {
            200..=299 => {}
            429 | 500..=599 => return Err(Attempt::Retry(format!("HTTP {status}: {}", preview(&text)), retry_after)),
            _ => return Err(Attempt::Fatal(format!("HTTP {status}: {}", preview(&text)))),
        }
        let value: serde_json::Value = serde_json::from_str(&text).map_err(|e| Attempt::Retry(format!("reply is not JSON ({e}): {}", preview(&text)), None))?;
        let content = &value["choices"][0]["message"]["content"];
        match content {
            serde_json::Value::String(s) => Ok(s.clone()),
            // Content as a list of parts: join the text parts.
            serde_json::Value::Array(parts) => Ok(parts.iter().filter_map(|p| p["text"].as_str()).collect::<Vec<_>>().join("")),
            _ => Err(Attempt::Retry(format!("reply without choices[0].message.content: {}", preview(&text)), None)),
        }
    }

    fn cache_path(&self, key: &str) -> Option<PathBuf> {
        (!self.config.cache_dir.as_os_str().is_empty()).then(|| self.config.cache_dir.join(&key[..2]).join(format!("{key}.json")))
    }

    fn cached(&self, key: &str) -> Option<String> {
        let path = self.cache_path(key)?;
        let text = std::fs::read_to_string(&path).ok()?;
        let value: serde_json::Value = serde_json::from_str(&text).ok()?;
        // Used now: `wksp cache-prune` removes the least recently used entries first.
        super::cache::touch(&path);
        value["reply"].as_str().map(String::from)
    }

    fn store(&self, key: &str, reply: &str) -> Result<()> {
        let Some(path) = self.cache_path(key) else { return Ok(()) };
        let text = serde_json::json!({ "model": self.config.model, "reply": reply }).to_string();
        write_atomic(&path, text.as_bytes())
    }
}

/// SHA-256 over model, prompt and image (the mock server's seed of its answers).
pub fn cache_key(model: &str, prompt: &str, png: &[u8]) -> String {
    sha256_hex(&[model.as_bytes(), prompt.as_bytes(), png])
}

/// The cache key of a request: SHA-256 over everything that shapes the reply (model,
/// `max_tokens`, prompt, image), so that raising `max_tokens` never reuses a truncated reply.
pub fn request_key(model: &str, max_tokens: u32, prompt: &str, png: &[u8]) -> String {
    sha256_hex(&[model.as_bytes(), &max_tokens.to_le_bytes(), prompt.as_bytes(), png])
}

fn sha256_hex(parts: &[&[u8]]) -> String {
    let mut hash = Sha256::new();
    for part in parts {
        hash.update((part.len() as u64).to_le_bytes());
        hash.update(part);
    }
    crate::dataset::hex(&hash.finalize())
}

/// Writes `bytes` to `path` through a uniquely named temporary file and a rename, so that a
/// killed run leaves either the whole entry or none.
fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let dir = path.parent().ok_or_else(|| Error::Internal("cache path without a parent".into()))?;
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let tmp = dir.join(format!(
        ".{}.{}.{}.tmp",
        path.file_name().and_then(|n| n.to_str()).unwrap_or("entry"),
        std::process::id(),
        COUNTER.fetch_add(1, Ordering::Relaxed)
    ));
    std::fs::write(&tmp, bytes).map_err(|e| Error::io(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))
}

/// An endpoint URL as errors show it: any `user:password@` part dropped.
fn without_credentials(endpoint: &str) -> String {
    match endpoint.split_once("://") {
        Some((scheme, rest)) => match rest.split_once('/').map_or(rest, |(host, _)| host).rsplit_once('@') {
            Some((_, host)) => format!("{scheme}://{host}{}", rest.find('/').map_or("", |i| &rest[i..])),
            None => endpoint.to_string(),
        },
        None => endpoint.to_string(),
    }
}

/// A `Retry-After` header in seconds, as a wait: absent for values that are not a finite,
/// non-negative number (an HTTP date included), and at most a minute, so that a server cannot
/// stall or crash the labeler with `-1`, `NaN` or `1e30`.
fn retry_after_seconds(value: &str) -> Option<Duration> {
    let seconds = value.trim().parse::<f64>().ok().filter(|s| s.is_finite() && *s >= 0.0)?;
    Some(Duration::from_secs_f64(seconds.min(60.0)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn retry_after_is_a_bounded_wait_or_nothing() {
        assert_eq!(retry_after_seconds(" 2.5 "), Some(Duration::from_millis(2500)));
        assert_eq!(retry_after_seconds("1e30"), Some(Duration::from_secs(60)));
        for bad in ["-1", "NaN", "inf", "Wed, 21 Oct 2015 07:28:00 GMT", ""] {
            assert_eq!(retry_after_seconds(bad), None, "{bad}");
        }
    }

    #[test]
    fn errors_name_the_endpoint_without_its_credentials() {
        assert_eq!(without_credentials("https://user:secret@vlm.example:8000/v1"), "https://vlm.example:8000/v1");
        assert_eq!(without_credentials("http://localhost:8000/v1"), "http://localhost:8000/v1");
    }

    #[test]
    fn a_longer_reply_budget_is_another_request() {
        let (a, b) = (request_key("m", 64, "p", b"png"), request_key("m", 256, "p", b"png"));
        assert_ne!(a, b);
        assert_eq!(a, request_key("m", 64, "p", b"png"));
    }
}
