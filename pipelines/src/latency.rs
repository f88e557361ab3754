//! `wksp latency`: the paper's latency table (section "Workspace models successfully amortize
//! VLM reasoning", table "latency") for trained policies: per method and variant, the mean time
//! to run the policy across the previous action chunk and replan the next, one environment at a
//! time, relative to VanillaDP (see [`wksp_operators::learn::policy::latency`] for what is
//! timed and what each variant changes).
//!
//! Keyframe's VLM questions go through the `openai` client, with its response cache off, to a
//! given server, or to a loopback mock server that answers after a stated reply time; the
//! report says which.
//!
//! # Output
//! [`LatencyReport`]: one row per (method, variant) with its mean chunk time and its parts.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};
use wksp_operators::core::schema::IMAGE_GLOBAL;
use wksp_operators::learn::policy::deployment::KeyframeFlags;
use wksp_operators::learn::policy::latency::{LatencyMeasurement, LatencyVariant, measure_latency};
use wksp_operators::learn::policy::memory::{InLoopVlm, KeyframeLoop};
use wksp_operators::learn::policy::session::Controller;
use wksp_operators::stages::label::openai::mock::{MockVlm, MockVlmConfig};
use wksp_operators::stages::label::openai::{ClientConfig, OpenAiLabelerConfig, PromptsConfig};
use wksp_operators::tasks::TaskConfig;
use wksp_operators::{Error, Result};

use crate::eval::{LoadedPolicy, load_policy};

/// Where Keyframe's VLM questions go.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LatencyConfig {
    /// Rollouts timed per row.
    pub episodes: usize,
    /// Seed of the environments and of sampling.
    pub seed: u64,
    /// The loopback mock server's reply time, ms (used when `vlm` is None).
    pub vlm_reply_ms: u64,
    /// A real OpenAI-compatible server instead (endpoints and model; its cache is turned off).
    pub vlm: Option<ClientConfig>,
}

impl Default for LatencyConfig {
    fn default() -> Self {
        Self { episodes: 1, seed: 1_000_003, vlm_reply_ms: 100, vlm: None }
    }
}

/// The paper's table "latency": (row, ms, relative to VanillaDP).
pub const PAPER_LATENCY: [(&str, f64, f64); 7] = [
    ("vanilla-dp", 41.3, 1.00),
    ("history-dp", 41.3, 1.00),
    ("keyframe", 302.0, 7.31),
    ("keyframe+batch", 199.5, 4.83),
    ("wksp", 94.9, 2.3),
    ("wksp+batch", 52.9, 1.28),
    ("wksp+batch+kv", 49.2, 1.19),
];

/// The measured table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LatencyReport {
    /// The task the policies ran on.
    pub task: String,
    /// Rollouts per row.
    pub episodes: usize,
    /// Which VLM server Keyframe's questions went to, and its reply time where it is a mock.
    pub vlm: String,
    /// One row per (method, variant), in the order measured.
    pub rows: Vec<LatencyMeasurement>,
}

/// Times every variant of each policy run in `policies` on `task`.
pub fn measure(policies: &[PathBuf], task: &TaskConfig, config: &LatencyConfig) -> Result<LatencyReport> {
    if config.episodes == 0 {
        return Err(Error::Config("latency: at least one episode per row is needed".into()));
    }
    let env_task = task.build()?;
    // The mock lives as long as the measurement; a real server is the user's.
    let (_mock, client_config, vlm) = match &config.vlm {
        // `InLoopVlm` turns the reply cache off: a cached reply would hide the VLM's time.
        Some(c) => (None, c.clone(), format!("{} at {}", c.model, c.endpoints.join(", "))),
        None => {
            let mock = MockVlm::start(MockVlmConfig { delay_ms: config.vlm_reply_ms, ..Default::default() })?;
            let client = ClientConfig { endpoints: vec![mock.url().to_string()], model: "mock".into(), ..Default::default() };
            (Some(mock), client, format!("a loopback mock server answering after {} ms", config.vlm_reply_ms))
        }
    };
    // The VLM asked beside a Keyframe policy on oracle labels: the task's event question about
    // its global camera's frame; a task without either has no such time, and the report says so.
    let has_camera = env_task.schema().field_with_name(IMAGE_GLOBAL).is_ok();
    let prompts = PromptsConfig { task: task.name().to_string(), ..Default::default() };
    let beside = match (has_camera, prompts.resolve("latency")) {
        (true, Ok(_)) => Some(InLoopVlm::new(&OpenAiLabelerConfig { client: client_config.clone(), prompts, camera: IMAGE_GLOBAL.into(), sample_rate: 1 })?),
        _ => None,
    };
    let vlm = match beside {
        Some(_) => vlm,
        None => format!("none asked ({} has no {IMAGE_GLOBAL} or no built-in prompts)", task.name()),
    };
    let mut rows = Vec::new();
    for dir in policies {
        let loaded = load_policy(dir, None, None, None, KeyframeFlags::default(), config.seed)?;
        // A Keyframe policy on VLM labels asks its VLM in the loop, here the timed server: its
        // replies are then part of the perception time.
        let in_loop = loaded
            .in_loop_vlm(client_config.endpoints.first().map(String::as_str), Some(client_config.api_key_env.as_str()).filter(|k| !k.is_empty()))?
            .map(|v| InLoopVlm::new(&v))
            .transpose()?;
        let LoadedPolicy { policy, deployment, labeler, keyframe, .. } = loaded;
        let method = policy.run.conditioning.method.name().to_string();
        for variant in LatencyVariant::for_method(&method) {
            let keyframe = KeyframeLoop { labeler: &labeler, rule: &keyframe, vlm: in_loop.as_ref() };
            let controller = Controller::new(&policy, &deployment, keyframe, format!("task {}", task.name()))?;
            let controller = if variant.kv_cache { controller } else { controller.without_encoder_cache() };
            rows.push(measure_latency(env_task.as_ref(), &controller, variant, beside.as_ref(), config.seed, 0..config.episodes as i64)?);
        }
    }
    Ok(LatencyReport { task: task.name().to_string(), episodes: config.episodes, vlm, rows })
}

impl LatencyReport {
    /// The measured row's mean chunk time relative to VanillaDP's (None without that row).
    pub fn relative(&self, row: &LatencyMeasurement) -> Option<f64> {
        let base = self.rows.iter().find(|r| r.variant == "vanilla-dp")?;
        Some(row.mean_ms / base.mean_ms)
    }

    /// The table as Markdown, the paper's figures beside ours.
    pub fn to_markdown(&self) -> String {
        let mut s = format!(
            "Mean time per action chunk on {} ({} rollout(s) per row, one environment at a time; rendering and physics untimed): the perception of the previous chunk's steps plus the replan. Keyframe's VLM: {}.\n\n",
            self.task, self.episodes, self.vlm
        );
        s.push_str("| method | ms per chunk | relative | perception ms | VLM ms | replan ms | chunks | the paper: ms | relative |\n|---|---|---|---|---|---|---|---|---|\n");
        for r in &self.rows {
            let relative = self.relative(r).map_or("-".to_string(), |x| format!("{x:.2}x"));
            let paper = PAPER_LATENCY.iter().find(|p| p.0 == r.variant).map_or("- | -".to_string(), |p| format!("{} | {:.2}x", p.1, p.2));
            s.push_str(&format!(
                "| {} | {:.1} | {relative} | {:.1} | {:.1} | {:.1} | {} | {paper} |\n",
                r.variant, r.mean_ms, r.perception_ms, r.vlm_ms, r.replan_ms, r.chunks
            ));
        }
        s
    }
}
