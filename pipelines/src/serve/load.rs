//! The server under load (`wksp bench --serve`): a server on loopback and N simulated clients,
//! each rolling out its own episodes; per N, the replanning steps' round-trip latency (p50,
//! p99) and the replans per second, beside the in-process time of the same steps.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use serde::Serialize;
use wksp_operators::learn::policy::memory::KeyframeLoop;
use wksp_operators::learn::policy::session::{Controller, EnvSensors};
use wksp_operators::tasks::{Task, episode_seed};
use wksp_operators::{Error, Result};

use super::client::{Client, rollout};
use super::{ServeConfig, serve};
use crate::eval::LoadedPolicy;

/// One client count's figures.
#[derive(Debug, Clone, Serialize)]
pub struct LoadRow {
    /// Concurrent clients (sessions).
    pub clients: usize,
    /// Chunks sampled.
    pub replans: usize,
    /// Wall time, s.
    pub seconds: f64,
    /// Replans per second, all clients together.
    pub replans_per_s: f64,
    /// Median round trip of a replanning step, ms.
    pub p50_ms: f64,
    /// 99th percentile of the same, ms.
    pub p99_ms: f64,
    /// Mean replans per policy call on the server.
    pub mean_batch: f64,
}

/// The load figures and the in-process reference.
#[derive(Debug, Clone, Serialize)]
pub struct LoadReport {
    /// Per client count.
    pub rows: Vec<LoadRow>,
    /// Median in-process time of a replanning step (observe and replan, one session), ms.
    pub in_process_p50_ms: f64,
}

/// The `q`-quantile (0..=1) of `values` (nearest rank).
pub fn quantile(values: &[f64], q: f64) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    v[((q * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1]
}

/// Runs the load for each count of `clients`, each client rolling out `episodes` episodes of
/// `task` seeded from `seed`.
pub fn measure(loaded: &LoadedPolicy, task: &dyn Task, clients: &[usize], episodes: usize, seed: u64) -> Result<LoadReport> {
    let in_process_p50_ms = quantile(&in_process_replans(loaded, task, episodes.max(1), seed)?, 0.5);
    let mut rows = Vec::new();
    for &n in clients {
        if n == 0 {
            return Err(Error::Config("bench --serve: client counts must be at least 1".into()));
        }
        let config = ServeConfig { listen: "127.0.0.1:0".into(), threads: n.max(4), ..ServeConfig::default() };
        let stop = AtomicBool::new(false);
        let (tx, rx) = crossbeam_channel::bounded(1);
        let (stats, outcome) = std::thread::scope(|scope| {
            // `tx` moves into the callback, so a server that fails before listening closes it.
            let server = scope.spawn(|| {
                serve(loaded, &config, &stop, move |addr| {
                    let _ = tx.send(addr);
                })
            });
            let outcome = match rx.recv() {
                Ok(addr) => clients_against(&addr.to_string(), task, n, episodes, seed),
                Err(_) => Err(Error::Internal("the server stopped before it listened".into())),
            };
            stop.store(true, Ordering::Relaxed);
            let stats = server.join().unwrap_or_else(|_| Err(Error::Internal("the server thread panicked".into())));
            (stats, outcome)
        });
        let stats = stats?;
        let (latencies, seconds) = outcome?;
        rows.push(LoadRow {
            clients: n,
            replans: latencies.len(),
            seconds,
            replans_per_s: latencies.len() as f64 / seconds,
            p50_ms: quantile(&latencies, 0.5),
            p99_ms: quantile(&latencies, 0.99),
            mean_batch: stats.replans as f64 / stats.batches.max(1) as f64,
        });
    }
    Ok(LoadReport { rows, in_process_p50_ms })
}

/// `n` clients at once, each rolling out `episodes` episodes; every replanning step's round
/// trip, ms, and the wall time, s.
fn clients_against(server: &str, task: &dyn Task, n: usize, episodes: usize, seed: u64) -> Result<(Vec<f64>, f64)> {
    let client = Client::new(server);
    let started = Instant::now();
    let per_client: Vec<Result<Vec<f64>>> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..n)
            .map(|c| {
                let client = client.clone();
                scope.spawn(move || {
                    let mut latencies = Vec::new();
                    for k in 0..episodes {
                        latencies.extend(rollout(&client, task, seed, (c * episodes + k) as i64)?.1);
                    }
                    Ok(latencies)
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap_or_else(|_| Err(Error::Internal("a client thread panicked".into())))).collect()
    });
    let seconds = started.elapsed().as_secs_f64();
    let mut all = Vec::new();
    for latencies in per_client {
        all.extend(latencies?);
    }
    Ok((all, seconds))
}

/// The in-process time of each replanning step (observe, then replan one session), ms.
fn in_process_replans(loaded: &LoadedPolicy, task: &dyn Task, episodes: usize, seed: u64) -> Result<Vec<f64>> {
    loaded.refuse_in_loop_vlm("bench --serve")?;
    let keyframe = KeyframeLoop { labeler: &loaded.labeler, rule: &loaded.keyframe, vlm: None };
    let controller = Controller::new(&loaded.policy, &loaded.deployment, keyframe, format!("task {}", task.name()))?;
    let mut times = Vec::new();
    for episode in 0..episodes as i64 {
        let mut env = task.env(episode_seed(seed, episode));
        let mut session = controller.session(seed, episode)?;
        while !env.done() {
            let started = Instant::now();
            controller.observe(&mut session, &EnvSensors(env.as_ref()), env.t(), &env.observation())?;
            if session.needs_replan() {
                controller.replan(&mut [&mut session])?;
                times.push(started.elapsed().as_secs_f64() * 1e3);
            }
            env.step(&session.next_action()?);
        }
    }
    Ok(times)
}
