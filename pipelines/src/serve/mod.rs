//! `wksp serve`: a trained policy behind HTTP, one session per robot (or simulator) episode.
//!
//! The server holds each session's deployment state ([`Session`]: the observation history,
//! the Wksp encoder's KV cache or the Keyframe FIFO, the queued actions) and answers one step
//! request per control step with the action to take ([`protocol`]). The replans of concurrent
//! sessions are batched through the diffusion policy: a step that needs a chunk hands its
//! condition row to one batching thread, which waits (at most `batch_window`) while other
//! step requests are in flight that may join, then samples them in one call. Each session's
//! noise is its own, so a session's actions do not depend on who shares its batch.
//!
//! A Keyframe policy trained on VLM labels asks that VLM in the loop: given `vlm_endpoint`, the
//! server asks it about each sampled step's frame (its camera is then among the session's
//! `cameras`, and no step needs the client's `event` answer); without it, such a policy is
//! refused at start.
//!
//! Sessions idle for `idle_timeout` are closed. A malformed request gets a 4xx and a one-line
//! reason, and a handler that panics costs its request only. When `stop` is set, every handler
//! finishes its request in flight, and the server returns.
//!
//! Limits: there is no authentication or TLS, and tiny_http sets no read timeout, so a client
//! that sends headers and then stalls holds a handler thread (`threads` of them hold the
//! server). Keep it on loopback or a trusted network, or behind a proxy that bounds request
//! time and size. A body declared over [`protocol::MAX_BODY_BYTES`] is not answered at all.
//!
//! [`client`] speaks the protocol (`wksp eval --server`); [`load`] measures it under N clients.

pub mod client;
pub mod load;
pub mod protocol;

use std::collections::HashMap;
use std::io::Read;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crossbeam_channel::{Receiver, RecvTimeoutError, Sender};
use wksp_operators::learn::policy::memory::{InLoopVlm, KeyframeLoop};
use wksp_operators::learn::policy::session::{Controller, Session};
use wksp_operators::{Error, Result};

use crate::eval::LoadedPolicy;
use protocol::{Health, MAX_BODY_BYTES, SessionInfo, StepReply};

/// Server settings.
#[derive(Debug, Clone)]
pub struct ServeConfig {
    /// `host:port` to listen on (port 0: any free port).
    pub listen: String,
    /// Handler threads (requests served at once).
    pub threads: usize,
    /// Sessions idle this long are closed.
    pub idle_timeout: Duration,
    /// Sessions open at most; an open request beyond gets 503.
    pub max_sessions: usize,
    /// How long a replan waits for others to share its batch.
    pub batch_window: Duration,
    /// Replans per batch at most.
    pub max_batch: usize,
    /// A Keyframe policy on `openai` labels: the server (base URL) of the VLM this server asks
    /// about each session's frames, as `wksp eval --vlm-endpoint` does.
    pub vlm_endpoint: Option<String>,
    /// The environment variable holding that VLM server's API key (None: no key sent).
    pub vlm_api_key_env: Option<String>,
}

impl Default for ServeConfig {
    fn default() -> Self {
        Self {
            listen: "127.0.0.1:7070".into(),
            threads: 16,
            idle_timeout: Duration::from_secs(300),
            max_sessions: 1024,
            batch_window: Duration::from_millis(5),
            max_batch: 64,
            vlm_endpoint: None,
            vlm_api_key_env: None,
        }
    }
}

/// What a server did, for the load bench and logs.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ServeStats {
    /// Requests answered.
    pub requests: u64,
    /// Chunks sampled.
    pub replans: u64,
    /// Policy calls (each sampled one batch of chunks).
    pub batches: u64,
    /// Requests refused with a 4xx.
    pub refused: u64,
    /// Sessions closed for idling.
    pub expired: u64,
}

/// One session, when it was last used, and its last step's reply (sent again to a client
/// that repeats that step, say after losing the reply).
struct Slot<'a> {
    session: Session<'a>,
    last_used: Instant,
    last_reply: Option<(usize, String)>,
}

/// A replan waiting for its batch: the session's condition row and noise seed, and where the
/// chunk goes.
struct Job {
    cond: Vec<f32>,
    seed: u64,
    reply: Sender<std::result::Result<Vec<Vec<f32>>, String>>,
}

/// A request's outcome: status and JSON body.
type Reply = (u16, String);

struct Shared<'a> {
    controller: Controller<'a>,
    config: ServeConfig,
    sessions: Mutex<HashMap<u64, Arc<Mutex<Slot<'a>>>>>,
    /// Step requests being handled: a batch waits for more replans only while others are.
    steps_in_flight: AtomicUsize,
    jobs: Sender<Job>,
    last_sweep_ms: AtomicU64,
    started: Instant,
    requests: AtomicU64,
    replans: AtomicU64,
    batches: AtomicU64,
    refused: AtomicU64,
    expired: AtomicU64,
}

/// Serves `loaded` until `stop` is set; `ready` gets the bound address once requests are
/// accepted.
pub fn serve(loaded: &LoadedPolicy, config: &ServeConfig, stop: &AtomicBool, ready: impl FnOnce(SocketAddr)) -> Result<ServeStats> {
    if config.threads == 0 || config.max_batch == 0 || config.max_sessions == 0 {
        return Err(Error::Config("serve: threads, max_batch and max_sessions must be at least 1".into()));
    }
    // A policy on VLM labels: this server asks the VLM about the frames sessions send.
    let vlm = loaded.own_in_loop_vlm(config.vlm_endpoint.as_deref(), config.vlm_api_key_env.as_deref())?;
    let vlm = vlm.as_ref().map(InLoopVlm::new).transpose()?;
    let server =
        tiny_http::Server::http(&config.listen).map_err(|e| Error::Remote { endpoint: config.listen.clone(), message: format!("cannot listen: {e}") })?;
    let address = server.server_addr().to_ip().ok_or_else(|| Error::Internal("the server has no IP address".into()))?;
    let keyframe = KeyframeLoop { labeler: &loaded.labeler, rule: &loaded.keyframe, vlm: vlm.as_ref() };
    let controller = Controller::new(&loaded.policy, &loaded.deployment, keyframe, "the client")?.with_labeler_seed_per_session();
    let (jobs, queue) = crossbeam_channel::unbounded();
    let shared = Shared {
        controller,
        config: config.clone(),
        sessions: Mutex::new(HashMap::new()),
        steps_in_flight: AtomicUsize::new(0),
        jobs,
        last_sweep_ms: AtomicU64::new(0),
        started: Instant::now(),
        requests: AtomicU64::new(0),
        replans: AtomicU64::new(0),
        batches: AtomicU64::new(0),
        refused: AtomicU64::new(0),
        expired: AtomicU64::new(0),
    };
    let handlers_done = AtomicUsize::new(0);
    ready(address);
    std::thread::scope(|scope| {
        scope.spawn(|| batch_replans(&shared, &queue, &handlers_done));
        for _ in 0..config.threads {
            scope.spawn(|| {
                // Counted however the handler ends, so that the batching thread always stops.
                let _done = Done(&handlers_done);
                while !stop.load(Ordering::Relaxed) {
                    match server.recv_timeout(Duration::from_millis(50)) {
                        // A bug in one request's handling costs that request, not the server.
                        Ok(Some(request)) => {
                            if std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| answer(&shared, request))).is_err() {
                                eprintln!("wksp serve: a request's handler panicked (a bug in wksp); serving on");
                            }
                        }
                        Ok(None) => {}
                        Err(e) => eprintln!("wksp serve: accepting a request: {e}"),
                    }
                }
            });
        }
    });
    Ok(ServeStats {
        requests: shared.requests.load(Ordering::Relaxed),
        replans: shared.replans.load(Ordering::Relaxed),
        batches: shared.batches.load(Ordering::Relaxed),
        refused: shared.refused.load(Ordering::Relaxed),
        expired: shared.expired.load(Ordering::Relaxed),
    })
}

/// Counts a handler thread as done when dropped.
struct Done<'a>(&'a AtomicUsize);

impl Drop for Done<'_> {
    fn drop(&mut self) {
        self.0.fetch_add(1, Ordering::SeqCst);
    }
}

/// The batching thread: takes a replan, gathers the others in flight (within the window),
/// samples them in one policy call, and hands each its chunk.
fn batch_replans(shared: &Shared, queue: &Receiver<Job>, handlers_done: &AtomicUsize) {
    loop {
        let first = match queue.recv_timeout(Duration::from_millis(50)) {
            Ok(job) => job,
            Err(RecvTimeoutError::Timeout) if handlers_done.load(Ordering::SeqCst) == shared.config.threads => return,
            Err(RecvTimeoutError::Timeout) => continue,
            Err(RecvTimeoutError::Disconnected) => return,
        };
        let mut batch = vec![first];
        let deadline = Instant::now() + shared.config.batch_window;
        while batch.len() < shared.config.max_batch && batch.len() < shared.steps_in_flight.load(Ordering::SeqCst) {
            match queue.recv_deadline(deadline) {
                Ok(job) => batch.push(job),
                Err(_) => break,
            }
        }
        let cond: Vec<f32> = batch.iter().flat_map(|j| j.cond.iter().copied()).collect();
        let seeds: Vec<u64> = batch.iter().map(|j| j.seed).collect();
        shared.batches.fetch_add(1, Ordering::Relaxed);
        shared.replans.fetch_add(batch.len() as u64, Ordering::Relaxed);
        let sampled = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| shared.controller.policy.act_rows(&cond, &seeds)))
            .unwrap_or_else(|_| Err(Error::Internal("the policy panicked while sampling".into())));
        match sampled {
            Ok(chunks) => {
                for (job, chunk) in batch.into_iter().zip(chunks) {
                    let _ = job.reply.send(Ok(chunk));
                }
            }
            Err(e) => {
                for job in batch {
                    let _ = job.reply.send(Err(e.to_string()));
                }
            }
        }
    }
}

/// Answers one request; never panics on what the client sent.
fn answer(shared: &Shared, mut request: tiny_http::Request) {
    shared.requests.fetch_add(1, Ordering::Relaxed);
    if request.body_length().is_some_and(|n| n > MAX_BODY_BYTES) {
        // tiny_http drains an unread body on drop into one buffer of the declared length, which
        // a huge Content-Length turns into an abort. Such a request is leaked unanswered: its
        // client waits, one connection is lost, the server lives.
        shared.refused.fetch_add(1, Ordering::Relaxed);
        std::mem::forget(request);
        return;
    }
    let (status, body) = match read_body(&mut request) {
        Ok(body) => route(shared, request.method(), request.url(), &body),
        Err(reply) => reply,
    };
    if (400..500).contains(&status) {
        shared.refused.fetch_add(1, Ordering::Relaxed);
    }
    let mut response = tiny_http::Response::from_string(body).with_status_code(status);
    if let Ok(header) = tiny_http::Header::from_bytes(&b"Content-Type"[..], &b"application/json"[..]) {
        response = response.with_header(header);
    }
    // A client that hung up gets nothing; the server goes on.
    let _ = request.respond(response);
}

/// The longest a step waits for its chunk.
const REPLAN_TIMEOUT: Duration = Duration::from_secs(60);

fn read_body(request: &mut tiny_http::Request) -> std::result::Result<Vec<u8>, Reply> {
    let mut body = Vec::new();
    request.as_reader().take(MAX_BODY_BYTES as u64 + 1).read_to_end(&mut body).map_err(|e| error(400, format!("reading the body: {e}")))?;
    if body.len() > MAX_BODY_BYTES {
        return Err(error(413, format!("the body is larger than {MAX_BODY_BYTES} bytes")));
    }
    Ok(body)
}

fn error(status: u16, message: impl std::fmt::Display) -> Reply {
    // One line, whatever the cause printed.
    let line = message.to_string().replace(['\n', '\r'], " ");
    (status, serde_json::json!({ "error": line }).to_string())
}

fn json(status: u16, value: &impl serde::Serialize) -> Reply {
    match serde_json::to_string(value) {
        Ok(text) => (status, text),
        Err(e) => error(500, format!("encoding the reply: {e}")),
    }
}

fn route(shared: &Shared, method: &tiny_http::Method, url: &str, body: &[u8]) -> Reply {
    use tiny_http::Method::{Delete, Get, Post};
    let path = url.split('?').next().unwrap_or("");
    let parts: Vec<&str> = path.trim_matches('/').split('/').collect();
    match (method, parts.as_slice()) {
        (Get, ["v1", "health"]) => {
            let sessions = shared.sessions.lock().map(|s| s.len()).unwrap_or(0);
            json(200, &Health { method: shared.controller.policy.run.conditioning.method.name().to_string(), sessions })
        }
        (Post, ["v1", "sessions"]) => open(shared, body),
        (Post, ["v1", "sessions", id, "step"]) => match parse_id(id) {
            Some(id) => step(shared, id, body),
            None => error(404, format!("no session {id}")),
        },
        (Delete, ["v1", "sessions", id]) => match parse_id(id).and_then(|id| shared.sessions.lock().ok()?.remove(&id)) {
            Some(_) => (204, String::new()),
            None => error(404, format!("no session {id}")),
        },
        (_, ["v1", "health"] | ["v1", "sessions"] | ["v1", "sessions", _, "step"] | ["v1", "sessions", _]) => {
            error(405, format!("{method} is not allowed on {path}"))
        }
        _ => error(404, format!("no such resource: {path}")),
    }
}

fn parse_id(id: &str) -> Option<u64> {
    u64::from_str_radix(id, 16).ok()
}

fn open(shared: &Shared, body: &[u8]) -> Reply {
    let request = match protocol::decode_open(body) {
        Ok(r) => r,
        Err(reason) => return error(400, reason),
    };
    sweep(shared, true);
    let session = match shared.controller.session(request.seed, request.episode) {
        Ok(s) => s,
        Err(e) => return error(500, e),
    };
    let Ok(mut sessions) = shared.sessions.lock() else { return error(500, "the session table is poisoned") };
    if sessions.len() >= shared.config.max_sessions {
        return error(503, format!("{} sessions are open, the most this server holds", sessions.len()));
    }
    // Random ids: a client cannot reach another client's session by counting.
    let id = loop {
        let id: u64 = rand::random();
        if !sessions.contains_key(&id) {
            break id;
        }
    };
    sessions.insert(id, Arc::new(Mutex::new(Slot { session, last_used: Instant::now(), last_reply: None })));
    drop(sessions);
    let c = &shared.controller;
    let pc = &c.policy.run.training.policy;
    let info = SessionInfo {
        session: format!("{id:016x}"),
        method: c.policy.run.conditioning.method.name().to_string(),
        state_dim: c.state_dim,
        action_dim: pc.unet.action_dim,
        action_horizon: pc.action_horizon,
        cameras: c.cameras(),
        needs_event: c.needs_event(),
        event_every: if c.needs_event() { c.event_every() } else { 0 },
    };
    json(201, &info)
}

fn step(shared: &Shared, id: u64, body: &[u8]) -> Reply {
    shared.steps_in_flight.fetch_add(1, Ordering::SeqCst);
    let reply = step_in_flight(shared, id, body);
    shared.steps_in_flight.fetch_sub(1, Ordering::SeqCst);
    sweep(shared, false);
    reply
}

fn step_in_flight(shared: &Shared, id: u64, body: &[u8]) -> Reply {
    let observation = match protocol::decode_step(body) {
        Ok(o) => o,
        Err(reason) => return error(400, reason),
    };
    let Some(slot) = shared.sessions.lock().ok().and_then(|s| s.get(&id).cloned()) else { return error(404, format!("no session {id:016x}")) };
    let Ok(mut slot) = slot.lock() else { return error(500, "the session is poisoned") };
    slot.last_used = Instant::now();
    if let Some((t, reply)) = &slot.last_reply
        && *t == observation.t
    {
        return (200, reply.clone());
    }
    let c = &shared.controller;
    if let Err(e) = c.observe(&mut slot.session, &observation, observation.t, &observation.state) {
        return match e {
            Error::Config(reason) => error(if observation.t != slot.session.steps() { 409 } else { 400 }, reason),
            other => error(500, other),
        };
    }
    let replanned = slot.session.needs_replan();
    if replanned {
        let mut cond = Vec::new();
        if let Err(e) = c.condition(&slot.session, &mut cond) {
            return error(500, e);
        }
        let (tx, rx) = crossbeam_channel::bounded(1);
        if shared.jobs.send(Job { cond, seed: slot.session.noise_seed(), reply: tx }).is_err() {
            return error(503, "the server is shutting down");
        }
        match rx.recv_timeout(REPLAN_TIMEOUT) {
            Ok(Ok(chunk)) => slot.session.accept(chunk, c),
            Ok(Err(e)) => return error(500, e),
            Err(_) => return error(503, "no chunk was sampled in time: the server is overloaded or shutting down"),
        }
    }
    match slot.session.next_action() {
        Ok(action) => {
            let reply = json(200, &StepReply { action, replanned });
            slot.last_reply = Some((observation.t, reply.1.clone()));
            reply
        }
        Err(e) => error(500, e),
    }
}

/// Closes sessions idle past the timeout (at most once a second unless `now`); a session in
/// use is never closed.
fn sweep(shared: &Shared, now: bool) {
    let ms = shared.started.elapsed().as_millis() as u64;
    let last = shared.last_sweep_ms.load(Ordering::Relaxed);
    if !now && ms < last + 1000 {
        return;
    }
    shared.last_sweep_ms.store(ms, Ordering::Relaxed);
    let Ok(mut sessions) = shared.sessions.lock() else { return };
    let timeout = shared.config.idle_timeout;
    let before = sessions.len();
    sessions.retain(|_, slot| slot.try_lock().map(|s| s.last_used.elapsed() < timeout).unwrap_or(true));
    shared.expired.fetch_add((before - sessions.len()) as u64, Ordering::Relaxed);
}
