//! The paper's supervision ablation (table "supervision"): the workspace encoder trained to
//! reconstruct each salient member as its patch token (the paper's method), its point, or the
//! whole frame's mean token, then a Wksp policy on each encoder's tokens, per task.
//!
//! It runs on the manipulation experiment's directory and configuration: the patch cells are
//! the main experiment's own Wksp cells (reused when finished, never trained again), and the
//! other targets are its variants beside them (`DIR/{task}/encoder-point`,
//! `DIR/{task}/wksp-point`, ...), sharing the demos and salient sets.
//!
//! # Output
//! ```text
//! DIR/{task}/wksp{,-point,-image}/        the cells (manipulation::run_cells)
//! DIR/supervision.json, DIR/supervision.md  the report
//! DIR/supervision.png                        success per task and target, the paper's as diamonds
//! ```

use std::path::Path;
use std::time::Instant;

use serde::{Deserialize, Serialize};
use wksp_operators::vision::patch::SupervisionTarget;
use wksp_operators::{Error, Result};

use super::manipulation::{ManipulationCell, ManipulationExperimentConfig, run_cells};
use super::{Log, write_report_as};
use crate::plot::{BarSeries, grouped_success};

/// The paper's table "supervision": success per target on CubeDrop, DrawerRecall, BalanceBar.
pub const PAPER_SUPERVISION: [(SupervisionTarget, [(&str, f64); 3]); 3] = [
    (SupervisionTarget::Patch, [("cube-drop", 0.92), ("drawer-recall", 1.00), ("balance-bar", 0.89)]),
    (SupervisionTarget::Point, [("cube-drop", 0.63), ("drawer-recall", 1.00), ("balance-bar", 0.88)]),
    (SupervisionTarget::Image, [("cube-drop", 0.00), ("drawer-recall", 1.00), ("balance-bar", 0.91)]),
];

/// The paper's success for `target` on `task`, where its table gives one.
pub fn paper_success(target: SupervisionTarget, task: &str) -> Option<f64> {
    PAPER_SUPERVISION.iter().find(|(t, _)| *t == target).and_then(|(_, row)| row.iter().find(|(name, _)| *name == task)).map(|&(_, rate)| rate)
}

/// Ablation parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SupervisionExperimentConfig {
    /// The manipulation experiment whose cells this shares (its `methods` are not used: every
    /// cell here is Wksp).
    pub manipulation: ManipulationExperimentConfig,
    /// The targets to compare.
    pub targets: Vec<SupervisionTarget>,
}

impl SupervisionExperimentConfig {
    /// The manipulation preset `name` on the paper's three tasks of the table (`test`: its one
    /// task), with every target.
    pub fn preset(name: &str) -> Result<Self> {
        let mut manipulation = ManipulationExperimentConfig::preset(name)?;
        if name != "test" {
            manipulation.tasks = PAPER_SUPERVISION[0].1.iter().map(|(t, _)| t.to_string()).collect();
        }
        Ok(Self { manipulation, targets: SupervisionTarget::ALL.to_vec() })
    }
}

/// One (task, target) result: a Wksp cell.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SupervisionCell {
    /// What the encoder reconstructed.
    pub target: SupervisionTarget,
    /// The Wksp cell on its encoder.
    pub cell: ManipulationCell,
}

/// The ablation's report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SupervisionReport {
    /// The configuration.
    pub config: SupervisionExperimentConfig,
    /// Every cell, by task, then target.
    pub cells: Vec<SupervisionCell>,
    /// Seconds the run took (a rerun from finished cells takes seconds).
    pub wall_seconds: f64,
}

/// Runs the ablation in the manipulation experiment's directory `out`, reusing its cells.
pub fn run_supervision_experiment(config: &SupervisionExperimentConfig, out: &Path, log: Log) -> Result<SupervisionReport> {
    let started = Instant::now();
    if config.targets.is_empty() {
        return Err(Error::Config("supervision: no targets to compare".into()));
    }
    config.manipulation.check("supervision")?;
    config.manipulation.check_shared_cells("supervision", out)?;
    let mut cells = Vec::new();
    for task in &config.manipulation.tasks {
        for &target in &config.targets {
            let variant = ManipulationExperimentConfig { methods: vec!["wksp".into()], supervision: target, ..config.manipulation.clone() };
            for cell in run_cells(&variant, task, &out.join(task), log)? {
                cells.push(SupervisionCell { target, cell });
            }
        }
    }
    let report = SupervisionReport { config: config.clone(), cells, wall_seconds: started.elapsed().as_secs_f64() };
    write_report_as(out, "supervision", &report, &report.to_markdown())?;
    report.figure(&out.join("supervision.png"))?;
    Ok(report)
}

impl SupervisionReport {
    fn cell(&self, task: &str, target: SupervisionTarget) -> Option<&ManipulationCell> {
        self.cells.iter().find(|c| c.cell.task == task && c.target == target).map(|c| &c.cell)
    }

    /// A target's success averaged over the tasks it ran on, and the paper's average over the
    /// same tasks where its table covers them all.
    pub fn average(&self, target: SupervisionTarget) -> (f64, Option<f64>) {
        let tasks = &self.config.manipulation.tasks;
        let rates: Vec<f64> = tasks.iter().filter_map(|t| self.cell(t, target)).map(|c| c.eval.success_rate).collect();
        let paper: Option<Vec<f64>> = tasks.iter().map(|t| paper_success(target, t)).collect();
        (rates.iter().sum::<f64>() / rates.len().max(1) as f64, paper.map(|p| p.iter().sum::<f64>() / p.len().max(1) as f64))
    }

    /// Success per task and target (the paper's beside), then failure classes, as Markdown.
    pub fn to_markdown(&self) -> String {
        let (c, targets) = (&self.config.manipulation, &self.config.targets);
        let mut s = String::from("# Supervision: what the encoder reconstructs (the paper's table \"supervision\")\n\n");
        s.push_str(&format!(
            "The manipulation experiment's Wksp cells ({} demos per task, encoder {} steps, policies {} steps, {} rollouts per cell), with the encoder's salient members reconstructed as each target. Success (95% Wilson interval), the paper's in parentheses. Wall time {:.0} s; the cells' own training and evaluation, when each was made: {:.0} s.\n\n",
            c.demos, c.encoder.max_steps, c.policy.max_steps, c.eval.episodes, self.wall_seconds,
            self.cells.iter().map(|c| c.cell.wall_seconds).sum::<f64>()
        ));
        s.push_str("| task |");
        for t in targets {
            s.push_str(&format!(" {} |", t.name()));
        }
        s.push_str(&format!("\n|---|{}\n", "---|".repeat(targets.len())));
        let paper = |p: Option<f64>| p.map_or_else(String::new, |p| format!(" ({:.0})", 100.0 * p));
        for task in &c.tasks {
            s.push_str(&format!("| {task} |"));
            for &t in targets {
                match self.cell(task, t) {
                    Some(x) => s.push_str(&format!(
                        " {:.0}% [{:.0}, {:.0}]{} |",
                        100.0 * x.eval.success_rate,
                        100.0 * x.eval.interval[0],
                        100.0 * x.eval.interval[1],
                        paper(paper_success(t, task))
                    )),
                    None => s.push_str(" - |"),
                }
            }
            s.push('\n');
        }
        s.push_str("| average |");
        for &t in targets {
            let (ours, theirs) = self.average(t);
            s.push_str(&format!(" {:.0}%{} |", 100.0 * ours, paper(theirs)));
        }
        s.push_str("\n\nThe figure: `supervision.png`.\n\n| task | target | memory errors | control errors | encoder + policy steps | final loss | wall s |\n|---|---|---|---|---|---|---|\n");
        for x in &self.cells {
            s.push_str(&format!(
                "| {} | {} | {} | {} | {} | {:.4} | {:.0} |\n",
                x.cell.task,
                x.target.name(),
                x.cell.eval.outcome_count("memory-error"),
                x.cell.eval.outcome_count("control-error"),
                x.cell.training_steps,
                x.cell.final_loss,
                x.cell.wall_seconds
            ));
        }
        s
    }

    /// The table as grouped bars: a group per task and the average, a bar per target.
    pub fn figure(&self, path: &Path) -> Result<()> {
        let tasks = &self.config.manipulation.tasks;
        let groups: Vec<String> = tasks.iter().cloned().chain(["average".to_string()]).collect();
        let series: Vec<BarSeries> = self
            .config
            .targets
            .iter()
            .map(|&target| {
                let mut bars: Vec<Option<(f64, [f64; 2])>> =
                    tasks.iter().map(|t| self.cell(t, target).map(|c| (c.eval.success_rate, c.eval.interval))).collect();
                let (mean, paper_mean) = self.average(target);
                bars.push(Some((mean, [mean, mean])));
                let mut paper: Vec<Option<f64>> = tasks.iter().map(|t| paper_success(target, t)).collect();
                paper.push(paper_mean);
                BarSeries { name: target.name().to_string(), bars, paper }
            })
            .collect();
        grouped_success("Success per supervision target", &groups, &series, path)
    }
}
