//! The PointGoal experiment (paper section 2 and its figure "synthetic"): for each horizon L and
//! demo count N, collect demos, label them, post-process events with both rules, train the
//! workspace encoder, then train and roll out the four methods on the same demos.
//!
//! ```text
//! collect -> label -> events (wksp) -> salient -> train-encoder -> encode -> train-policy wksp
//!                                                                 \-----> train-policy vanilla-dp, history-dp
//!                  \-> events (keyframe) -----------------------------> train-policy keyframe
//! every policy -> eval (closed loop, 95% interval)
//! ```
//!
//! # Output
//! ```text
//! DIR/L{L}-N{N}/{demos-wksp, demos-keyframe, demos-encoded}   datasets (LeRobot v3)
//! DIR/L{L}-N{N}/encoder/                                      the encoder run
//! DIR/L{L}-N{N}/{method}/policy/, {method}/eval/              policy run, rollouts (episodes.parquet, summary.json)
//! DIR/L{L}-N{N}/{method}/cell.json                            the finished cell (reused by a rerun)
//! DIR/report.json, DIR/report.md, DIR/success_vs_horizon.png
//! ```
//! Every step resumes: datasets by their fingerprints, training runs from `last/`, and a cell
//! whose `cell.json` matches the configuration is not run again.

use std::path::Path;
use std::time::Instant;

use serde::{Deserialize, Serialize};
use wksp_operators::dataset::Dataset;
use wksp_operators::dataset::writer::write_json;
use wksp_operators::learn::encoder::EncoderTrainingConfig;
use wksp_operators::learn::encoder::train as encoder_training;
use wksp_operators::learn::policy::methods::VanillaDp;
use wksp_operators::learn::policy::rollout::{EvalConfig, EvalSummary};
use wksp_operators::learn::policy::train::PolicyTrainingConfig;
use wksp_operators::learn::policy::{Memory, Method, MethodParams};
use wksp_operators::models::workspace::WorkspaceModelConfig;
use wksp_operators::stages::encode::EncodeConfig;
use wksp_operators::stages::events::{KeyframeConfig, WkspEventsConfig};
use wksp_operators::stages::label::OracleLabelerConfig;
use wksp_operators::stages::salient::SalientSetsConfig;
use wksp_operators::tasks::point_goal::{PointGoal, PointGoalConfig};
use wksp_operators::{Error, Result};

use super::{CellDirs, Log, finished_cell, pipeline, train_and_evaluate, write_report};
use crate::config::{CollectConfig, EventsConfig, LabelConfig, SourceConfig, StageConfig, TaskConfig};

/// Experiment parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PointGoalExperimentConfig {
    /// Horizons L.
    pub horizons: Vec<usize>,
    /// Demo counts N.
    pub demos: Vec<usize>,
    /// Methods to run (of [`Method::ALL`]).
    pub methods: Vec<String>,
    /// Seed of the demonstrations.
    pub seed: u64,
    /// The labeler of the training demos (the oracle; noise rates as wanted).
    pub labeler: OracleLabelerConfig,
    /// The Wksp event rule.
    pub wksp_events: WkspEventsConfig,
    /// The Keyframe rule, in training and in the loop.
    pub keyframe: KeyframeConfig,
    /// Salient sets.
    pub salient: SalientSetsConfig,
    /// Encoder training.
    pub encoder: EncoderTrainingConfig,
    /// Policy training (the method is set per run).
    pub policy: PolicyTrainingConfig,
    /// Rollouts (the Keyframe labeler in the loop is `labeler` with this config's seed).
    pub eval: EvalConfig,
    /// Run the cells of different horizons on this many threads.
    pub jobs: usize,
}

impl PointGoalExperimentConfig {
    /// `test` (seconds, for the test suite), `quick` (the README's first command: L in
    /// {8, 16, 32, 64}, 200 demos) or `paper` (adds L = 128 and demo counts 50 to 400, with the
    /// quick models, for a long CPU run).
    pub fn preset(name: &str) -> Result<Self> {
        let encoder = EncoderTrainingConfig::preset(if name == "test" { "test" } else { "quick" })?;
        let policy = PolicyTrainingConfig::preset(if name == "test" { "test" } else { "quick" }, Method::VanillaDp(VanillaDp))?;
        let base = Self {
            horizons: vec![8, 16, 32, 64],
            demos: vec![200],
            methods: Method::names().into_iter().map(String::from).collect(),
            seed: 1,
            labeler: OracleLabelerConfig::default(),
            wksp_events: wksp_operators::tasks::point_goal::WKSP_EVENTS,
            keyframe: wksp_operators::tasks::point_goal::KEYFRAME,
            salient: SalientSetsConfig { max_size: 2, tracking_interval: 1, ..Default::default() },
            // PointGoal needs a small encoder: width 32, 300 steps of 16 episodes at lr 3e-3 (at
            // L = 64 this reaches validation loss 0.017 in 73 s; at lr 1e-3, 0.185).
            encoder: EncoderTrainingConfig {
                model: WorkspaceModelConfig { hidden: 32, trunk_hidden: 32, slots: 2, ..encoder.model.clone() },
                max_steps: 300,
                batch_size: 16,
                eval_every: 50,
                lr: 3e-3,
                ..encoder
            },
            policy,
            eval: EvalConfig { episodes: 100, ..Default::default() },
            jobs: 2,
        };
        Ok(match name {
            "test" => Self { horizons: vec![8], demos: vec![64], eval: EvalConfig { episodes: 40, ..base.eval.clone() }, jobs: 1, ..base },
            "quick" => base,
            "paper" => {
                Self { horizons: vec![8, 16, 32, 64, 128], demos: vec![50, 100, 200, 400], eval: EvalConfig { episodes: 200, ..base.eval.clone() }, ..base }
            }
            other => return Err(Error::Config(format!("unknown experiment preset '{other}' (test, quick, paper)"))),
        })
    }

    fn method(&self, name: &str, horizon: usize) -> Result<Method> {
        // HistoryDP: the full history, every step since the start in context.
        let params = MethodParams { frames: horizon, stride: 1, keyframes: self.keyframe.max_events };
        Method::from_name(name, &params).map_err(|e| Error::Config(format!("point-goal: {e}")))
    }
}

/// One (method, L, N) result.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Cell {
    /// The method.
    pub method: String,
    /// L.
    pub horizon: usize,
    /// N: demonstrations trained on.
    pub demos: usize,
    /// Rollout results.
    pub eval: EvalSummary,
    /// Policy training steps (plus the encoder's, for Wksp).
    pub training_steps: u64,
    /// Seconds of training and evaluation (for Wksp including the encoder's training, shared
    /// by nothing else).
    pub wall_seconds: f64,
    /// Fingerprint of the configuration that produced it.
    pub fingerprint: String,
}

/// The experiment's report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Report {
    /// The configuration.
    pub config: PointGoalExperimentConfig,
    /// Every cell, by horizon, then demos, then method.
    pub cells: Vec<Cell>,
    /// Seconds the whole run took (a rerun that reuses cells takes less).
    pub wall_seconds: f64,
}

/// Runs the experiment into `out`, resuming whatever an earlier run finished.
pub fn run_point_goal_experiment(config: &PointGoalExperimentConfig, out: &Path, log: Log) -> Result<Report> {
    let started = Instant::now();
    for m in &config.methods {
        config.method(m, 1)?;
    }
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    write_json(&out.join("config.json"), config)?;
    let work: Vec<(usize, usize)> = config.horizons.iter().flat_map(|&l| config.demos.iter().map(move |&n| (l, n))).collect();
    // The costliest cells (long horizons, many demos) start first, so that threads finish together.
    let mut order: Vec<usize> = (0..work.len()).collect();
    order.sort_by_key(|&i| std::cmp::Reverse(work[i].0 * (work[i].1 + 200)));
    let jobs = config.jobs.clamp(1, work.len().max(1));
    let next = std::sync::atomic::AtomicUsize::new(0);
    let results: std::sync::Mutex<Vec<(usize, Result<Vec<Cell>>)>> = std::sync::Mutex::new(Vec::new());
    std::thread::scope(|scope| {
        for _ in 0..jobs {
            scope.spawn(|| {
                loop {
                    let k = next.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
                    let Some(&i) = order.get(k) else { break };
                    let (l, n) = work[i];
                    let r = run_horizon(config, l, n, &out.join(format!("L{l}-N{n}")), log);
                    let failed = r.is_err();
                    results.lock().expect("results lock").push((i, r));
                    if failed {
                        break;
                    }
                }
            });
        }
    });
    let mut results = results.into_inner().map_err(|_| Error::Internal("results lock poisoned".into()))?;
    results.sort_by_key(|r| r.0);
    let mut cells = Vec::new();
    for (_, r) in results {
        cells.extend(r?);
    }
    if cells.len() != work.len() * config.methods.len() {
        return Err(Error::Internal("a horizon's worker stopped without a result".into()));
    }
    let report = Report { config: config.clone(), cells, wall_seconds: started.elapsed().as_secs_f64() };
    write_report(out, &report, &render_markdown(&report))?;
    crate::plot::success_vs_horizon(&report, &out.join("success_vs_horizon.png"))?;
    Ok(report)
}

/// All methods at one (L, N).
fn run_horizon(config: &PointGoalExperimentConfig, horizon: usize, demos: usize, dir: &Path, log: Log) -> Result<Vec<Cell>> {
    let task_config = PointGoalConfig { horizon, ..Default::default() };
    let task = PointGoal::new(task_config.clone())?;
    let collect = SourceConfig::Collect(CollectConfig { task: TaskConfig::PointGoal(task_config), episodes: demos, seed: config.seed });
    let label = StageConfig::Label(LabelConfig::Oracle(config.labeler.clone()));
    let tag = format!("L={horizon} N={demos}");
    let mut cells = Vec::new();
    // `jobs` and the eval's `wave` change how cells are scheduled, not what they compute.
    let identity = serde_json::to_string(&PointGoalExperimentConfig { jobs: 0, eval: EvalConfig { wave: 0, ..config.eval.clone() }, ..config.clone() })
        .unwrap_or_default();
    let fingerprint_of = |method: &str| wksp_operators::dataset::fingerprint(&[&identity, method, &horizon.to_string(), &demos.to_string()]);
    let reuse = |method: &str| finished_cell(&dir.join(method), |c: &Cell| c.fingerprint == fingerprint_of(method));
    // Datasets are made only when a method that needs them runs (a finished one is up to date).
    let wksp_events = StageConfig::Events(EventsConfig::Wksp(config.wksp_events));
    let salient =
        || pipeline(1, collect.clone(), vec![label.clone(), wksp_events.clone(), StageConfig::Salient(config.salient.clone())], dir.join("demos-wksp"));
    for name in &config.methods {
        if let Some(cell) = reuse(name) {
            log(&format!("{tag} {name}: reused ({:.0}% success)", 100.0 * cell.eval.success_rate));
            cells.push(cell);
            continue;
        }
        let started = Instant::now();
        let method = config.method(name, horizon)?;
        let (data, encoder, extra_seconds, extra_steps) = match method.memory() {
            Memory::Keyframes => {
                let events = StageConfig::Events(EventsConfig::Keyframe(config.keyframe));
                (pipeline(1, collect.clone(), vec![label.clone(), events], dir.join("demos-keyframe"))?, None, 0.0, 0)
            }
            Memory::Observations => (salient()?, None, 0.0, 0),
            Memory::WorkspaceTokens => {
                let t0 = Instant::now();
                let salient = salient()?;
                let mut encoder = config.encoder.clone();
                let episodes = encoder_training::load_episodes(&Dataset::open(&salient)?, &mut encoder.input)?;
                let encoder_dir = dir.join("encoder");
                let state = encoder_training::train_encoder(&episodes, &encoder, &encoder_dir, |_, _, _| true)?;
                let encoded = pipeline(
                    1,
                    SourceConfig::Dataset { path: salient },
                    vec![StageConfig::Encode(EncodeConfig { run: encoder_dir.clone(), seed: 0 })],
                    dir.join("demos-encoded"),
                )?;
                log(&format!(
                    "{tag} encoder: {} steps, best val loss {:.4} ({:.0} s)",
                    state.step,
                    state.best_val.map_or(f64::NAN, |b| b.0),
                    t0.elapsed().as_secs_f64()
                ));
                (encoded, Some(encoder_dir), t0.elapsed().as_secs_f64(), state.step)
            }
        };
        let method_dir = dir.join(name);
        let training = PolicyTrainingConfig { method, ..config.policy.clone() };
        let eval =
            EvalConfig { labeler: OracleLabelerConfig { seed: config.eval.seed, ..config.labeler.clone() }, keyframe: config.keyframe, ..config.eval.clone() };
        let (state, summary, _) =
            train_and_evaluate(&task, &data, training, encoder.as_deref(), &eval, CellDirs { policy: &method_dir.join("policy"), cell: &method_dir }, None)?;
        let cell = Cell {
            method: name.clone(),
            horizon,
            demos,
            eval: summary,
            training_steps: state.step + extra_steps,
            wall_seconds: started.elapsed().as_secs_f64() + extra_seconds,
            fingerprint: fingerprint_of(name),
        };
        write_json(&method_dir.join("cell.json"), &cell)?;
        log(&format!(
            "{tag} {name}: {:.0}% success [{:.0}%, {:.0}%] ({:.0} s)",
            100.0 * cell.eval.success_rate,
            100.0 * cell.eval.interval[0],
            100.0 * cell.eval.interval[1],
            cell.wall_seconds
        ));
        cells.push(cell);
    }
    Ok(cells)
}

/// The report as a Markdown table: one row per (L, N), one column per method.
pub fn render_markdown(report: &Report) -> String {
    let c = &report.config;
    let mut s = String::from("# PointGoal: success versus horizon\n\n");
    s.push_str(&format!(
        "Success rate over {} closed-loop rollouts per cell, with its 95% Wilson interval. Demos seed {}, labels: oracle (false positive {}, false negative {}). Wall time {:.0} s.\n\n",
        c.eval.episodes, c.seed, c.labeler.false_positive_rate, c.labeler.false_negative_rate, report.wall_seconds
    ));
    s.push_str("| L | demos |");
    for m in &c.methods {
        s.push_str(&format!(" {m} |"));
    }
    s.push_str("\n|---|---|");
    s.push_str(&"---|".repeat(c.methods.len()));
    s.push('\n');
    for &l in &c.horizons {
        for &n in &c.demos {
            s.push_str(&format!("| {l} | {n} |"));
            for m in &c.methods {
                match report.cells.iter().find(|x| x.horizon == l && x.demos == n && &x.method == m) {
                    Some(x) => {
                        s.push_str(&format!(" {:.0}% [{:.0}, {:.0}] |", 100.0 * x.eval.success_rate, 100.0 * x.eval.interval[0], 100.0 * x.eval.interval[1]))
                    }
                    None => s.push_str(" - |"),
                }
            }
            s.push('\n');
        }
    }
    s.push_str("\n| L | demos | method | memory errors | control errors | training steps | wall s | replan ms |\n|---|---|---|---|---|---|---|---|\n");
    for x in &report.cells {
        s.push_str(&format!(
            "| {} | {} | {} | {} | {} | {} | {:.0} | {:.2} |\n",
            x.horizon,
            x.demos,
            x.method,
            x.eval.outcome_count("memory-error"),
            x.eval.outcome_count("control-error"),
            x.training_steps,
            x.wall_seconds,
            x.eval.mean_replan_ms
        ));
    }
    s
}
