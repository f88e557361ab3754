//! The paper's aliasing study (figure "jitter_attn_big", left; section "Keyframe-based methods
//! introduce control aliasing"): Keyframe trained and deployed with oracle keyframe timings
//! (labels at every frame, so its keyframes are the true onsets), then trained on event times
//! jittered by a Gaussian of growing standard deviation (the oracle's `shift_frames` on the
//! training labels) and still deployed with oracle timings; beside them Keyframe on its own
//! rule's timings, deployed with them and with oracle timings, and the natural jitter of that
//! rule: the spread of its training keyframes against the true event onsets.
//!
//! It runs on the manipulation experiment's directory and configuration: the rule's cell is the
//! main experiment's Keyframe cell (reused when finished), the others its variants beside it
//! (`DIR/{task}/keyframe-oracle-shift5`, ...).
//!
//! # Output
//! ```text
//! DIR/{task}/keyframe{,-oracle-deployment,-oracle,-oracle-shiftS}/  the cells (datasets: demos-keyframe-oracle-training...)
//! DIR/jitter.json, DIR/jitter.md, DIR/jitter.png                     the report and its figure
//! ```

use std::path::Path;
use std::time::Instant;

use serde::{Deserialize, Serialize};
use wksp_operators::Result;
use wksp_operators::dataset::Dataset;
use wksp_operators::stages::events::report::{EventReport, TruthPoint};

use super::manipulation::{ManipulationCell, ManipulationExperimentConfig, run_cells};
use super::{Log, write_report_as};
use crate::plot::{BarSeries, grouped_success};

/// The paper's numbers in its text: the Keyframe rule's natural jitter (σ ≈ 10.1 frames) and
/// Keyframe's success with an oracle at test time (about 0.96).
pub const PAPER_NATURAL_JITTER: f64 = 10.1;
/// See [`PAPER_NATURAL_JITTER`].
pub const PAPER_ORACLE_AT_TEST: f64 = 0.96;

/// Ablation parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JitterConfig {
    /// The manipulation experiment whose cells this shares (its `methods` are not used: every
    /// cell here is Keyframe).
    pub manipulation: ManipulationExperimentConfig,
    /// Standard deviations, in frames, of the training event times' jitter under oracle
    /// timings (0: the oracle's exact timings).
    pub shift_frames: Vec<f64>,
}

impl JitterConfig {
    /// The manipulation preset `name` on DrawerRecall (`test`: its one task), jitter 0, 5, 10, 20.
    pub fn preset(name: &str) -> Result<Self> {
        let mut manipulation = ManipulationExperimentConfig::preset(name)?;
        if name != "test" {
            manipulation.tasks = vec!["drawer-recall".into()];
        }
        Ok(Self { manipulation, shift_frames: vec![0.0, 5.0, 10.0, 20.0] })
    }

    /// The rows: (label, short label for the figure, the cell's configuration).
    fn rows(&self) -> Vec<(String, String, ManipulationExperimentConfig)> {
        let base = ManipulationExperimentConfig { methods: vec!["keyframe".into()], ..self.manipulation.clone() };
        let mut rows = vec![
            ("its rule's timings, deployed with them".to_string(), "rule".to_string(), base.clone()),
            (
                "its rule's timings, deployed with oracle timings".to_string(),
                "rule, oracle at test".to_string(),
                ManipulationExperimentConfig { keyframe_oracle_deployment: true, ..base.clone() },
            ),
        ];
        for &sigma in &self.shift_frames {
            // Oracle timings: clean labels, whatever the base's noise.
            let config = ManipulationExperimentConfig {
                keyframe_oracle_training: true,
                keyframe_oracle_deployment: true,
                label_shift_frames: sigma,
                label_noise: 0.0,
                ..base.clone()
            };
            let label = if sigma == 0.0 { "oracle timings".to_string() } else { format!("oracle timings jittered by σ = {sigma}") };
            rows.push((label + ", deployed with oracle timings", format!("oracle, σ = {sigma}"), config));
        }
        rows
    }
}

/// One Keyframe cell of the study.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JitterRow {
    /// What it was trained and deployed on.
    pub label: String,
    /// The same, short (the figure's group).
    pub short: String,
    /// The jitter added to the training event times (frames, standard deviation).
    pub shift_frames: f64,
    /// The training keyframes against the true event onsets: their spread (the jitter) and
    /// their mean distance.
    pub training_events: EventReport,
    /// The cell.
    pub cell: ManipulationCell,
}

/// The study's report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JitterReport {
    /// The configuration.
    pub config: JitterConfig,
    /// Every row, by task.
    pub rows: Vec<JitterRow>,
    /// Seconds the run took (a rerun from finished cells takes seconds).
    pub wall_seconds: f64,
}

/// Runs the study in the manipulation experiment's directory `out`, reusing its cells.
pub fn run_jitter_experiment(config: &JitterConfig, out: &Path, log: Log) -> Result<JitterReport> {
    let started = Instant::now();
    // Every row's configuration, its tasks and label shift, before any cell runs.
    for (_, _, variant) in config.rows() {
        variant.check("jitter")?;
    }
    config.manipulation.check_shared_cells("jitter", out)?;
    let mut rows = Vec::new();
    for task in &config.manipulation.tasks {
        for (label, short, variant) in config.rows() {
            let dir = out.join(task);
            let cells = run_cells(&variant, task, &dir, log)?;
            let keyframes = Dataset::open(&dir.join(variant.keyframe_dataset_name()))?;
            let training_events = EventReport::of_dataset_against(&keyframes, TruthPoint::Onset)?;
            log(&format!("{task} {label}: training keyframes' jitter {:.2} frames", training_events.error_sd()));
            rows.extend(cells.into_iter().map(|cell| JitterRow {
                label: label.clone(),
                short: short.clone(),
                shift_frames: variant.label_shift_frames,
                training_events: training_events.clone(),
                cell,
            }));
        }
    }
    let report = JitterReport { config: config.clone(), rows, wall_seconds: started.elapsed().as_secs_f64() };
    write_report_as(out, "jitter", &report, &report.to_markdown())?;
    report.figure(&out.join("jitter.png"))?;
    Ok(report)
}

impl JitterReport {
    /// The rows with their success and the training keyframes' jitter, as Markdown.
    pub fn to_markdown(&self) -> String {
        let m = &self.config.manipulation;
        let mut s = String::from("# Jitter and aliasing: Keyframe on exact and jittered keyframe timings\n\n");
        s.push_str(&format!(
            "Keyframe cells of the manipulation experiment ({} demos, policies {} steps, {} rollouts per cell). Oracle timings: clean labels at every frame, so the keyframes are the true onsets; jitter: each true event segment of the training labels shifted by round(N(0, σ²)) frames. The training keyframes' jitter is the standard deviation of (keyframe - true onset) over the demos' paired events, their distance the mean of its absolute value. The paper: natural jitter σ ≈ {PAPER_NATURAL_JITTER}, success with an oracle at test time about {:.0}%. Wall time {:.0} s; the cells' own training and evaluation, when each was made: {:.0} s.\n\n",
            m.demos, m.policy.max_steps, m.eval.episodes, 100.0 * PAPER_ORACLE_AT_TEST, self.wall_seconds,
            self.rows.iter().map(|r| r.cell.wall_seconds).sum::<f64>()
        ));
        s.push_str("| task | Keyframe trained on | training keyframes' jitter (frames) | mean distance to the true onset | success | memory errors | control errors |\n|---|---|---|---|---|---|---|\n");
        for r in &self.rows {
            s.push_str(&format!(
                "| {} | {} | {:.2} | {:.2} | {:.0}% [{:.0}, {:.0}] | {} | {} |\n",
                r.cell.task,
                r.label,
                r.training_events.error_sd(),
                r.training_events.mean_abs_error(),
                100.0 * r.cell.eval.success_rate,
                100.0 * r.cell.eval.interval[0],
                100.0 * r.cell.eval.interval[1],
                r.cell.eval.outcome_count("memory-error"),
                r.cell.eval.outcome_count("control-error")
            ));
        }
        s.push_str("\nThe figure: `jitter.png` (the first task).\n");
        s
    }

    /// The first task's success per row, the paper's oracle-at-test number as a diamond.
    pub fn figure(&self, path: &Path) -> Result<()> {
        let Some(task) = self.config.manipulation.tasks.first() else { return Ok(()) };
        let rows: Vec<&JitterRow> = self.rows.iter().filter(|r| &r.cell.task == task).collect();
        let groups: Vec<String> = rows.iter().map(|r| r.short.clone()).collect();
        let series = BarSeries {
            name: "keyframe".into(),
            bars: rows.iter().map(|r| Some((r.cell.eval.success_rate, r.cell.eval.interval))).collect(),
            // The paper's number for Keyframe on its rule's timings with an oracle at test time.
            paper: rows.iter().map(|r| (r.cell.method == "keyframe" && r.short == "rule, oracle at test").then_some(PAPER_ORACLE_AT_TEST)).collect(),
        };
        grouped_success(&format!("{task}: Keyframe success by training timings"), &groups, &[series], path)
    }
}
