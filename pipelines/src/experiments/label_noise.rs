//! The median rule versus rising edges under label noise (paper appendix C.2): PointGoal expert
//! demos are labeled by the oracle at each noise rate, post-processed by both event rules, and
//! each rule's events are scored against the true event times.
//!
//! ```text
//! collect -> label (oracle, FP = FN = rate, errors in bursts of B frames) -> events (wksp)     -> event-time error
//!                                                                        \-> events (keyframe) -> event-time error
//! ```
//! B = 1 is independent errors per frame; longer bursts model a VLM's correlated errors
//! (`OracleLabelerConfig::burst_frames`).
//!
//! # Output
//! ```text
//! DIR/demos/, DIR/labels-{rate}/, DIR/events-{rate}-{rule}/   datasets (LeRobot v3); with B > 1,
//! DIR/labels-{rate}-burst{B}/, DIR/events-{rate}-burst{B}-{rule}/
//! DIR/report.json, DIR/report.md
//! ```
//! Every dataset is up to date on a rerun with the same configuration, so a rerun only scores.

use std::path::Path;

use serde::{Deserialize, Serialize};
use wksp_operators::Result;
use wksp_operators::dataset::Dataset;
use wksp_operators::stages::events::report::EventReport;
use wksp_operators::stages::label::OracleLabelerConfig;
use wksp_operators::tasks::point_goal::PointGoalConfig;

use super::{Log, check_rates, pipeline, write_report};
use crate::config::{CollectConfig, LabelConfig, SourceConfig, StageConfig, TaskConfig, point_goal_rules};

/// The experiment's parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LabelNoiseConfig {
    /// PointGoal episode length L.
    pub horizon: usize,
    /// Expert demos.
    pub episodes: usize,
    /// Seed of the demos.
    pub seed: u64,
    /// Label noise rates (false positive = false negative), one row pair each.
    pub noise_rates: Vec<f64>,
    /// Seed of the label noise.
    pub noise_seed: u64,
    /// Lengths of the oracle's error bursts, in frames (1: independent errors), each with every
    /// noise rate.
    #[serde(default = "independent_errors")]
    pub burst_frames: Vec<usize>,
    /// Worker threads of each pipeline.
    pub workers: usize,
}

fn independent_errors() -> Vec<usize> {
    vec![1]
}

impl Default for LabelNoiseConfig {
    /// The README's table: 200 demos at L = 32, clean and 10% noisy labels.
    fn default() -> Self {
        Self { horizon: 32, episodes: 200, seed: 1, noise_rates: vec![0.0, 0.1], noise_seed: 7, burst_frames: independent_errors(), workers: 1 }
    }
}

/// One (noise rate, rule) result.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LabelNoiseRow {
    /// False positive = false negative rate of the labels.
    pub noise_rate: f64,
    /// Frames an error burst lasts (1: independent errors).
    #[serde(default = "one_frame")]
    pub burst_frames: usize,
    /// The event rule (`wksp` or `keyframe`).
    pub rule: String,
    /// The rule's events against the truth.
    pub events: EventReport,
}

/// The experiment's report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LabelNoiseReport {
    /// The configuration.
    pub config: LabelNoiseConfig,
    /// One row per burst length, noise rate and rule, in that order.
    pub rows: Vec<LabelNoiseRow>,
}

/// Runs the experiment into `out` and writes its report there.
pub fn run_label_noise(config: &LabelNoiseConfig, out: &Path, log: Log) -> Result<LabelNoiseReport> {
    check_rates("label-noise", &config.noise_rates)?;
    if config.burst_frames.is_empty() || config.burst_frames.contains(&0) {
        return Err(wksp_operators::Error::Config(format!("label-noise: burst_frames must be lengths of at least 1 frame, got {:?}", config.burst_frames)));
    }
    let task = TaskConfig::PointGoal(PointGoalConfig { horizon: config.horizon, ..Default::default() });
    let collect = SourceConfig::Collect(CollectConfig { task, episodes: config.episodes, seed: config.seed });
    let demos = pipeline(config.workers, collect, vec![], out.join("demos"))?;
    log(&format!("collected {} demos at L = {}", config.episodes, config.horizon));
    let mut rows = Vec::new();
    for (&burst_frames, &rate) in config.burst_frames.iter().flat_map(|b| config.noise_rates.iter().map(move |r| (b, r))) {
        let label = OracleLabelerConfig {
            false_positive_rate: rate,
            false_negative_rate: rate,
            sample_rate: 1,
            seed: config.noise_seed,
            burst_frames,
            ..Default::default()
        };
        // Independent errors keep the directory names they had before bursts existed.
        let name = if burst_frames == 1 { format!("{rate}") } else { format!("{rate}-burst{burst_frames}") };
        let labels = pipeline(
            config.workers,
            SourceConfig::Dataset { path: demos.clone() },
            vec![StageConfig::Label(LabelConfig::Oracle(label))],
            out.join(format!("labels-{name}")),
        )?;
        for (rule, events) in point_goal_rules() {
            let dir = pipeline(
                config.workers,
                SourceConfig::Dataset { path: labels.clone() },
                vec![StageConfig::Events(events)],
                out.join(format!("events-{name}-{rule}")),
            )?;
            let events = EventReport::of_dataset(&Dataset::open(&dir)?)?;
            log(&format!("noise {rate} in bursts of {burst_frames}, {rule}: {:.3} frames mean event-time error", events.mean_abs_error()));
            rows.push(LabelNoiseRow { noise_rate: rate, burst_frames, rule: rule.to_string(), events });
        }
    }
    let report = LabelNoiseReport { config: config.clone(), rows };
    write_report(out, &report, &report.to_markdown())?;
    Ok(report)
}

fn one_frame() -> usize {
    1
}

impl LabelNoiseReport {
    /// The README's table.
    pub fn to_markdown(&self) -> String {
        let c = &self.config;
        let mut s = format!(
            "# Event rules under label noise (PointGoal)\n\n{} expert demos at L = {}, dataset seed {}, noise seed {}, one event per episode.\n\n",
            c.episodes, c.horizon, c.seed, c.noise_seed
        );
        s.push_str("| labels | FP = FN rate | burst frames | rule | mean event-time error (frames) | exact | missed | spurious | error, misses = L |\n|---|---|---|---|---|---|---|---|---|\n");
        for r in &self.rows {
            let e = &r.events;
            let labels = if r.noise_rate == 0.0 { "clean" } else { "noisy" };
            s.push_str(&format!(
                "| {labels} | {} | {} | {} | {:.3} | {}/{} | {} | {} | {:.3} |\n",
                r.noise_rate,
                r.burst_frames,
                r.rule,
                e.mean_abs_error(),
                e.exact,
                e.truth_events,
                e.missed(),
                e.spurious(),
                e.mean_penalized_error()
            ));
        }
        s
    }
}
