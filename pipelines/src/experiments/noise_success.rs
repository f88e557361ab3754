//! Label noise to success: Wksp and Keyframe policies trained (and Keyframe deployed) on
//! oracle labels whose false-positive = false-negative rate grows, on one manipulation task;
//! the downstream version of the event-time error tables ([`super::label_noise`],
//! [`super::image_label_noise`]).
//!
//! It runs on the manipulation experiment's directory and configuration: the clean cells are
//! the main experiment's own (reused when finished), the noisy ones its variants beside them
//! (`DIR/{task}/demos-wksp-noise0.1`, `encoder-noise0.1`, `wksp-noise0.1`,
//! `keyframe-noise0.1`, ...), sharing the demos. With the manipulation config's Wksp rule
//! options beyond the paper (`wksp_min_segment_positives`, `wksp_vote_radius`), the Wksp cells
//! are their `-kN` / `-voteR` variants, clean labels included, and the report is
//! `noise-success-kN...`; Keyframe's cells are unchanged.
//!
//! # Output
//! ```text
//! DIR/{task}/{method}{,-noiseR}/             the cells (manipulation::run_cells)
//! DIR/noise-success.json, DIR/noise-success.md  the report
//! DIR/noise-success.png                          success per noise rate and method
//! ```

use std::path::Path;
use std::time::Instant;

use serde::{Deserialize, Serialize};
use wksp_operators::learn::policy::{Memory, Method, MethodParams};
use wksp_operators::{Error, Result};

use super::manipulation::{ManipulationCell, ManipulationExperimentConfig, run_cells};
use super::{Log, check_rates, write_report_as};
use crate::plot::{BarSeries, grouped_success};

/// Ablation parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NoiseSuccessConfig {
    /// The manipulation experiment whose cells this shares (its `label_noise` and `methods`
    /// are replaced by the fields below).
    pub manipulation: ManipulationExperimentConfig,
    /// False positive = false negative rates of the oracle's labels.
    pub noise_rates: Vec<f64>,
    /// Methods that read labels (of `wksp`, `keyframe`).
    pub methods: Vec<String>,
}

impl NoiseSuccessConfig {
    /// The manipulation preset `name` on DrawerRecall (`test`: its one task), Wksp and
    /// Keyframe at the issue's rates 0, 0.05, 0.1, 0.2.
    pub fn preset(name: &str) -> Result<Self> {
        let mut manipulation = ManipulationExperimentConfig::preset(name)?;
        if name != "test" {
            manipulation.tasks = vec!["drawer-recall".into()];
        }
        Ok(Self { manipulation, noise_rates: vec![0.0, 0.05, 0.1, 0.2], methods: vec!["wksp".into(), "keyframe".into()] })
    }
}

impl NoiseSuccessConfig {
    /// The report's file stem: `noise-success`, then `-kN` / `-voteR` for the Wksp rule's
    /// options, so that each rule's report stands beside the paper rule's.
    pub fn stem(&self) -> String {
        format!("noise-success{}", self.manipulation.wksp_rule_suffix())
    }
}

/// One (task, noise rate, method) result.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NoiseCell {
    /// The labels' false positive = false negative rate.
    pub noise: f64,
    /// The cell.
    pub cell: ManipulationCell,
}

/// The ablation's report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NoiseSuccessReport {
    /// The configuration.
    pub config: NoiseSuccessConfig,
    /// Every cell, by task, then rate, then method.
    pub cells: Vec<NoiseCell>,
    /// Seconds the run took (a rerun from finished cells takes seconds).
    pub wall_seconds: f64,
}

/// Runs the ablation in the manipulation experiment's directory `out`, reusing its cells.
pub fn run_noise_success(config: &NoiseSuccessConfig, out: &Path, log: Log) -> Result<NoiseSuccessReport> {
    let started = Instant::now();
    check_rates("noise-success", &config.noise_rates)?;
    if config.noise_rates.is_empty() || config.methods.is_empty() {
        return Err(Error::Config("noise-success: needs at least one noise rate and one method".into()));
    }
    for m in &config.methods {
        let method = Method::from_name(m, &MethodParams::default()).map_err(|e| Error::Config(format!("noise-success: {e}")))?;
        if method.memory() == Memory::Observations {
            return Err(Error::Config(format!("noise-success: {m} reads no labels, so noise cannot change it (wksp, keyframe)")));
        }
    }
    config.manipulation.check("noise-success")?;
    config.manipulation.check_shared_cells("noise-success", out)?;
    let mut cells = Vec::new();
    for task in &config.manipulation.tasks {
        for &noise in &config.noise_rates {
            let variant = ManipulationExperimentConfig { methods: config.methods.clone(), label_noise: noise, ..config.manipulation.clone() };
            cells.extend(run_cells(&variant, task, &out.join(task), log)?.into_iter().map(|cell| NoiseCell { noise, cell }));
        }
    }
    let report = NoiseSuccessReport { config: config.clone(), cells, wall_seconds: started.elapsed().as_secs_f64() };
    write_report_as(out, &config.stem(), &report, &report.to_markdown())?;
    report.figure(&out.join(format!("{}.png", config.stem())))?;
    Ok(report)
}

impl NoiseSuccessReport {
    fn cell(&self, task: &str, noise: f64, method: &str) -> Option<&ManipulationCell> {
        self.cells.iter().find(|c| c.cell.task == task && c.noise == noise && c.cell.method == method).map(|c| &c.cell)
    }

    /// Success and failure classes per task, rate and method, as Markdown.
    pub fn to_markdown(&self) -> String {
        let c = &self.config;
        let m = &c.manipulation;
        let mut s = String::from("# Label noise to success\n\n");
        s.push_str(&format!(
            "The manipulation experiment's cells ({} demos, encoder {} steps, policies {} steps, {} rollouts per cell) with oracle labels whose false-positive and false-negative rates both equal the noise rate, independently per frame; Keyframe is labeled in the loop by the same noisy oracle. Wall time {:.0} s; the cells' own training and evaluation, when each was made: {:.0} s.\n\n",
            m.demos, m.encoder.max_steps, m.policy.max_steps, m.eval.episodes, self.wall_seconds,
            self.cells.iter().map(|c| c.cell.wall_seconds).sum::<f64>()
        ));
        if m.wksp_min_segment_positives != 1 || m.wksp_vote_radius != 0 {
            s.push_str(&format!(
                "Wksp's event rule goes beyond the paper's here: segments of fewer than {} positive frames dropped, a vote over {} labeled neighbours on each side (1 and 0: the paper's rule).\n\n",
                m.wksp_min_segment_positives, m.wksp_vote_radius
            ));
        }
        s.push_str("| task | noise |");
        for method in &c.methods {
            s.push_str(&format!(" {method} | memory / control errors |"));
        }
        s.push_str(&format!("\n|---|---|{}\n", "---|---|".repeat(c.methods.len())));
        for task in &m.tasks {
            for &noise in &c.noise_rates {
                s.push_str(&format!("| {task} | {noise} |"));
                for method in &c.methods {
                    match self.cell(task, noise, method) {
                        Some(x) => s.push_str(&format!(
                            " {:.0}% [{:.0}, {:.0}] | {} / {} |",
                            100.0 * x.eval.success_rate,
                            100.0 * x.eval.interval[0],
                            100.0 * x.eval.interval[1],
                            x.eval.outcome_count("memory-error"),
                            x.eval.outcome_count("control-error")
                        )),
                        None => s.push_str(" - | - |"),
                    }
                }
                s.push('\n');
            }
        }
        s.push_str("\nThe figure: `noise-success.png` (the first task).\n");
        s
    }

    /// The first task's success as grouped bars: a group per noise rate, a bar per method.
    pub fn figure(&self, path: &Path) -> Result<()> {
        let Some(task) = self.config.manipulation.tasks.first() else { return Ok(()) };
        let groups: Vec<String> = self.config.noise_rates.iter().map(|r| format!("noise {r}")).collect();
        let series: Vec<BarSeries> = self
            .config
            .methods
            .iter()
            .map(|method| BarSeries {
                name: method.clone(),
                bars: self.config.noise_rates.iter().map(|&r| self.cell(task, r, method).map(|c| (c.eval.success_rate, c.eval.interval))).collect(),
                paper: vec![None; groups.len()],
            })
            .collect();
        grouped_success(&format!("{task}: success as labels grow noisy"), &groups, &series, path)
    }
}
