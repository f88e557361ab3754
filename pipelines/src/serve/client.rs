//! A client of the policy server ([`super::protocol`]): [`RemoteSession`] opens a session and
//! steps it; [`evaluate_remote`] drives simulated episodes through a server as `wksp eval`
//! drives them in process, seeded the same way, so the outcomes are the same.

use std::time::{Duration, Instant};

use serde::Serialize;
use serde::de::DeserializeOwned;
use wksp_operators::learn::policy::rollout::{EpisodeResult, EvalSummary, summarize};
use wksp_operators::tasks::{Task, episode_seed};
use wksp_operators::{Error, Result};

use super::protocol::{OpenRequest, SessionInfo, StepReply, StepRequest, encode_frame};

/// An HTTP client of one server.
#[derive(Clone)]
pub struct Client {
    agent: ureq::Agent,
    base: String,
}

impl Client {
    /// A client of the server at `server` (`host:port` or `http://host:port`).
    pub fn new(server: &str) -> Self {
        let base = if server.contains("://") { server.trim_end_matches('/').to_string() } else { format!("http://{server}") };
        let agent = ureq::Agent::config_builder().http_status_as_error(false).timeout_global(Some(Duration::from_secs(120))).build().new_agent();
        Self { agent, base }
    }

    fn call<T: DeserializeOwned>(&self, method: &str, path: &str, body: Option<&impl Serialize>) -> Result<T> {
        let url = format!("{}{path}", self.base);
        let remote = |message: String| Error::Remote { endpoint: url.clone(), message };
        let mut response = match (method, body) {
            ("POST", Some(body)) => {
                let text = serde_json::to_string(body).map_err(|e| remote(format!("encoding the request: {e}")))?;
                self.agent.post(&url).header("Content-Type", "application/json").send(text)
            }
            ("DELETE", _) => self.agent.delete(&url).call(),
            _ => self.agent.get(&url).call(),
        }
        .map_err(|e| remote(format!("request failed: {e}")))?;
        let status = response.status().as_u16();
        let text = response.body_mut().read_to_string().map_err(|e| remote(format!("reading the reply: {e}")))?;
        if !(200..300).contains(&status) {
            let reason = serde_json::from_str::<serde_json::Value>(&text).ok().and_then(|v| v["error"].as_str().map(String::from)).unwrap_or(text);
            return Err(remote(format!("HTTP {status}: {reason}")));
        }
        let text = if text.is_empty() { "null".to_string() } else { text };
        serde_json::from_str(&text).map_err(|e| remote(format!("not a reply of this protocol: {e}")))
    }

    /// Opens a session.
    pub fn open(&self, request: &OpenRequest) -> Result<RemoteSession> {
        let info: SessionInfo = self.call("POST", "/v1/sessions", Some(request))?;
        Ok(RemoteSession { client: self.clone(), info })
    }
}

/// A session on a server.
pub struct RemoteSession {
    client: Client,
    /// What the server said of the session.
    pub info: SessionInfo,
}

impl RemoteSession {
    /// Sends step `request`; the action to take.
    pub fn step(&self, request: &StepRequest) -> Result<StepReply> {
        self.client.call("POST", &format!("/v1/sessions/{}/step", self.info.session), Some(request))
    }
    /// Closes the session.
    pub fn close(self) -> Result<()> {
        self.client.call::<serde_json::Value>("DELETE", &format!("/v1/sessions/{}", self.info.session), None::<&()>).map(|_| ())
    }
}

/// Rolls out episode `episode` of an evaluation seeded with `seed` through `client`: the
/// environment in this process, the policy on the server. Also returns the round-trip times
/// of the replanning steps, ms.
pub fn rollout(client: &Client, task: &dyn Task, seed: u64, episode: i64) -> Result<(EpisodeResult, Vec<f64>)> {
    let env_seed = episode_seed(seed, episode);
    let mut env = task.env(env_seed);
    let session = client.open(&OpenRequest { seed, episode })?;
    let info = session.info.clone();
    let mut replan_ms = Vec::new();
    let mut drive = || -> Result<()> {
        while !env.done() {
            let t = env.t();
            let mut frames = std::collections::BTreeMap::new();
            for camera in &info.cameras {
                let frame = env
                    .frame(camera)
                    .ok_or_else(|| Error::Config(format!("the served policy observes {camera} but {} renders no such camera", task.name())))?;
                frames.insert(camera.clone(), encode_frame(&frame));
            }
            let event = (info.needs_event && t.is_multiple_of(info.event_every.max(1))).then(|| env.event());
            let started = Instant::now();
            let reply = session.step(&StepRequest { t, state: env.observation(), event, frames })?;
            if reply.replanned {
                replan_ms.push(started.elapsed().as_secs_f64() * 1e3);
            }
            env.step(&reply.action);
        }
        Ok(())
    };
    // A failed rollout still closes its session, so the server does not hold it until it expires.
    let driven = drive();
    let closed = session.close();
    driven?;
    closed?;
    let replans = replan_ms.len();
    let result =
        EpisodeResult { episode, env_seed, outcome: env.outcome(), steps: env.t(), replans, replan_ms: replan_ms.iter().sum::<f64>() / replans.max(1) as f64 };
    Ok((result, replan_ms))
}

/// `episodes` rollouts through the server at `server`, `wave` at once (each in its own
/// thread and session, so the server can batch their replans); `progress(done, total)`.
pub fn evaluate_remote(
    server: &str,
    task: &dyn Task,
    episodes: usize,
    seed: u64,
    wave: usize,
    mut progress: impl FnMut(usize, usize),
) -> Result<(Vec<EpisodeResult>, EvalSummary)> {
    if wave == 0 {
        return Err(Error::Config("eval: wave must be at least 1 (rollouts alive at once)".into()));
    }
    let client = Client::new(server);
    let method = client.call::<super::protocol::Health>("GET", "/v1/health", None::<&()>)?.method;
    let mut results = Vec::with_capacity(episodes);
    for first in (0..episodes).step_by(wave) {
        let wave: Vec<i64> = (first..(first + wave).min(episodes)).map(|e| e as i64).collect();
        let outcomes: Vec<Result<(EpisodeResult, Vec<f64>)>> = std::thread::scope(|scope| {
            let client = &client;
            let handles: Vec<_> = wave.iter().map(|&e| scope.spawn(move || rollout(client, task, seed, e))).collect();
            handles.into_iter().map(|h| h.join().unwrap_or_else(|_| Err(Error::Internal("a rollout thread panicked".into())))).collect()
        });
        for outcome in outcomes {
            results.push(outcome?.0);
        }
        progress(results.len(), episodes);
    }
    let summary = summarize(&method, &results);
    Ok((results, summary))
}
