//! The paper's main experiment on the Franka tasks (section 4, figure "real-results"): per task,
//! expert demos are tokenized by a frozen backbone, labeled by the oracle with the task's
//! parameters (appendix C), post-processed by both event rules, pointed at, turned into salient
//! sets, and used to train the workspace encoder; then the four methods are trained on the same
//! demos and rolled out in closed loop.
//!
//! ```text
//! collect -> tokenize -> label -> events (wksp) -> point -> salient -> train-encoder -> encode -> wksp
//!                      \-> label (keyframe rate) -> events (keyframe) ---------------------------> keyframe
//!                      \---------------------------------------------------------------------> vanilla-dp, history-dp
//! every policy -> eval (closed loop, 95% Wilson interval, failure class)
//! ```
//!
//! Every method sees the same frozen patch tokens: Wksp through its encoder; the baselines
//! through an attention pooler trained with each policy (`image_pooler`; the paper's baselines
//! train a CNN with the policy), or, with `image_pooler` unset, as each frame's mean patch
//! token beside the state. HistoryDP sees a strided history covering the whole episode cap.
//!
//! # Output
//! ```text
//! DIR/{task}/{demos, demos-wksp, demos-keyframe, demos-encoded}   datasets (LeRobot v3)
//! DIR/{task}/encoder/                                              the encoder run
//! DIR/{task}/{method}/policy/, {method}/eval/, {method}/cell.json  policy run, rollouts, the finished cell
//! DIR/{task}/{method}/eval/{outcome}.png                           the first rollout of each outcome, a filmstrip
//! DIR/report.json, DIR/report.md, DIR/success_by_task.png            the report and the paper's figure
//! ```
//! The report also holds the latency table ([`crate::latency`]), measured on the first task
//! with its cells' policies by every run (it is cheap, and timings belong to the machine).
//! A rerun reuses every dataset that is up to date, resumes training runs, and skips a cell
//! whose `cell.json` matches the configuration (that of its own task and method: which other
//! tasks and methods the run holds does not enter a cell's fingerprint).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::{Deserialize, Serialize};
use wksp_operators::core::schema::IMAGE_GLOBAL;
use wksp_operators::dataset::Dataset;
use wksp_operators::dataset::writer::write_json;
use wksp_operators::learn::encoder::train as encoder_training;
use wksp_operators::learn::encoder::{EncoderInput, EncoderTrainingConfig};
use wksp_operators::learn::policy::methods::VanillaDp;
use wksp_operators::learn::policy::rollout::{EvalConfig, EvalSummary};
use wksp_operators::learn::policy::train::{ImageFeatures, PolicyTrainingConfig};
use wksp_operators::learn::policy::{ImagePooler, Memory, Method, MethodParams};
use wksp_operators::stages::encode::EncodeConfig;
use wksp_operators::stages::events::{KeyframeConfig, WkspEventsConfig};
use wksp_operators::stages::label::{OracleLabelerConfig, OraclePointerConfig, PointConfig, PointerConfig};
use wksp_operators::stages::salient::SalientSetsConfig;
use wksp_operators::stages::tokenize::TokenizeConfig;
use wksp_operators::tasks::{builtin_hidden_variable, builtin_labeling};
use wksp_operators::vision::BackboneConfig;
use wksp_operators::vision::patch::SupervisionTarget;
use wksp_operators::{Error, Result};

use super::{CellDirs, Log, finished_cell, pipeline, train_and_evaluate, write_report};
use crate::config::{CollectConfig, EventsConfig, LabelConfig, SourceConfig, StageConfig, TaskConfig};
use crate::latency::{self, LatencyConfig, LatencyReport};
use crate::probe::{ProbeConfig, ProbeReport, probe};

/// The Franka tasks, in report order.
pub const TASKS: [&str; 4] = ["cube-drop", "drawer-recall", "balance-bar", "half-and-half"];
/// Experiment parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ManipulationExperimentConfig {
    /// Tasks to run (of [`TASKS`]).
    pub tasks: Vec<String>,
    /// Methods to run (of [`Method::ALL`]).
    pub methods: Vec<String>,
    /// Expert demos per task (the paper: 272; 300 for HalfAndHalf).
    pub demos: usize,
    /// Seed of the demos.
    pub seed: u64,
    /// Camera image side in pixels (the paper: 224).
    pub image_size: usize,
    /// CubeDrop's cube count (the paper: 5).
    pub cube_drop_target: usize,
    /// Episode cap in policy steps for demos and rollouts (None: each task's own).
    pub max_steps: Option<usize>,
    /// False positive = false negative rate of the oracle's labels (0: clean).
    pub label_noise: f64,
    /// Standard deviation, in frames, of each true event segment's shift in the training
    /// labels (the oracle's `shift_frames`; Keyframe and Wksp; 0: none, left out of the config).
    /// Keyframe's in-loop labeler answers frame by frame, without it.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub label_shift_frames: f64,
    /// Keyframe's training labels asked at every frame, so that with clean labels its
    /// keyframes are the true event onsets (the paper's "oracle keyframe timings"; false: the
    /// task's Keyframe sample rate, left out of the config).
    #[serde(default, skip_serializing_if = "is_false")]
    pub keyframe_oracle_training: bool,
    /// The same for Keyframe's in-loop labeler at deployment (clean labels at every frame, so
    /// the true onsets, whatever `label_noise`).
    #[serde(default, skip_serializing_if = "is_false")]
    pub keyframe_oracle_deployment: bool,
    /// What the Wksp encoder reconstructs for a salient member (the paper's method: the patch
    /// token; left out of the config, and so of the cells' fingerprints, when it is).
    #[serde(default, skip_serializing_if = "is_patch")]
    pub supervision: SupervisionTarget,
    /// The Wksp rule's minimum segment, beyond the paper (`WkspEventsConfig`'s
    /// `min_segment_positives`; 1: the paper's rule, left out of the config).
    #[serde(default = "one", skip_serializing_if = "is_one")]
    pub wksp_min_segment_positives: usize,
    /// The Wksp rule's vote over neighbours, beyond the paper (`vote_radius`; 0: none, left out
    /// of the config).
    #[serde(default, skip_serializing_if = "is_zero_usize")]
    pub wksp_vote_radius: usize,
    /// HistoryDP: one frame every this many steps.
    pub history_stride: usize,
    /// Most members of a salient set (the decoder's slots).
    pub salient_max_size: usize,
    /// The baselines' image pooler, trained with each policy (None: the frozen mean token, as
    /// configs written before this field had it, whose fingerprints it keeps).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub image_pooler: Option<ImagePooler>,
    /// The frozen backbone that tokenizes the global camera (the built-in one by default; left
    /// out of the config, and so of the cells' fingerprints, when it is the built-in one
    /// without position embedding, which cells fingerprinted before this field used).
    #[serde(default, skip_serializing_if = "is_legacy_backbone")]
    pub backbone: BackboneConfig,
    /// Encoder training (its input is set here: the global camera's tokens, patch targets).
    pub encoder: EncoderTrainingConfig,
    /// Policy training (the method and image features are set per run).
    pub policy: PolicyTrainingConfig,
    /// Rollouts (the Keyframe labeler and rule are each task's).
    pub eval: EvalConfig,
    /// The latency table, measured on the first task with its cells' policies (not part of
    /// any cell's fingerprint; left out of the config when default).
    #[serde(default, skip_serializing_if = "is_default_latency")]
    pub latency: LatencyConfig,
}

fn is_zero(value: &f64) -> bool {
    *value == 0.0
}

fn one() -> usize {
    1
}

fn is_one(value: &usize) -> bool {
    *value == 1
}

fn is_zero_usize(value: &usize) -> bool {
    *value == 0
}

fn is_false(value: &bool) -> bool {
    !*value
}

fn is_patch(target: &SupervisionTarget) -> bool {
    *target == SupervisionTarget::Patch
}

fn is_default_latency(latency: &LatencyConfig) -> bool {
    *latency == LatencyConfig::default()
}

/// The backbone of cells made before the config named one (and before the built-in backbone's
/// position embedding): leaving it out keeps their fingerprints, and any other backbone,
/// today's default included, is written and so fingerprinted.
fn is_legacy_backbone(backbone: &BackboneConfig) -> bool {
    *backbone == BackboneConfig::Builtin(wksp_operators::vision::BuiltinConfig { position: false, ..Default::default() })
}

impl ManipulationExperimentConfig {
    /// `test` (one task, seconds, for the test suite: plumbing, not success) or `quick` (every
    /// task at the quick model sizes on this CPU; its reductions against the paper are the
    /// fields that differ from the paper's values above).
    pub fn preset(name: &str) -> Result<Self> {
        // The quick U-Net ([16, 32, 64], sized for PointGoal's one-number action) plateaus on
        // the 10-number pose; the paper's widths learn control. VanillaDP on 60 BalanceBar state
        // demos, 1500 steps, 20 rollouts: loss 0.52 and 19 control errors with the quick U-Net,
        // loss 0.12 and 4 control errors (16 memory errors) with [64, 128, 256].
        // And the quick preset's learning rate, 3e-3, leaves a Wksp policy at the loss of
        // predicting no noise (1.0 after 200 steps on 60 BalanceBar demos with a 500-step
        // encoder's tokens; VanillaDP 0.44); at 1e-3 it falls to 0.40, at 3e-4 to 0.72.
        let mut policy = PolicyTrainingConfig { max_steps: 1500, lr: 1e-3, ..PolicyTrainingConfig::preset("quick", Method::VanillaDp(VanillaDp))? };
        policy.policy.unet.down_dims = vec![64, 128, 256];
        policy.policy.unet.step_embed_dim = 64;
        policy.policy.unet.kernel_size = 5;
        let base = Self {
            tasks: TASKS.map(String::from).to_vec(),
            methods: Method::names().into_iter().map(String::from).collect(),
            demos: 40,
            seed: 1,
            image_size: 64,
            cube_drop_target: 5,
            max_steps: None,
            label_noise: 0.0,
            label_shift_frames: 0.0,
            keyframe_oracle_training: false,
            keyframe_oracle_deployment: false,
            supervision: SupervisionTarget::Patch,
            wksp_min_segment_positives: 1,
            wksp_vote_radius: 0,
            history_stride: 20,
            salient_max_size: 8,
            image_pooler: Some(ImagePooler::default()),
            backbone: BackboneConfig::default(),
            encoder: EncoderTrainingConfig::preset("quick")?,
            policy,
            eval: EvalConfig { episodes: 20, ..EvalConfig::default() },
            latency: LatencyConfig::default(),
        };
        Ok(match name {
            "test" => Self {
                tasks: vec!["cube-drop".into()],
                demos: 3,
                image_size: 32,
                cube_drop_target: 1,
                max_steps: Some(40),
                salient_max_size: 4,
                encoder: EncoderTrainingConfig { max_steps: 2, eval_every: 1, ..EncoderTrainingConfig::preset("test")? },
                policy: PolicyTrainingConfig { max_steps: 2, ..PolicyTrainingConfig::preset("test", Method::VanillaDp(VanillaDp))? },
                eval: EvalConfig { episodes: 2, ..EvalConfig::default() },
                ..base
            },
            "quick" => base,
            other => return Err(Error::Config(format!("unknown manipulation preset '{other}' (test, quick)"))),
        })
    }

    fn task_config(&self, task: &str) -> Result<TaskConfig> {
        let mut json = serde_json::json!({ "task": task, "station": { "image_size": self.image_size } });
        if task == "cube-drop" {
            json["target"] = self.cube_drop_target.into();
        }
        if let Some(cap) = self.max_steps {
            json["max_steps"] = cap.into();
        }
        serde_json::from_value(json).map_err(|e| Error::Config(format!("manipulation: task {task}: {e}")))
    }

    /// The name of a method's directory under its task's, and of the datasets and runs it
    /// alone depends on: the method's name, then what of this configuration shapes its
    /// memory when it differs from the paper's clean patch-supervised default
    /// (`-noise0.1` and `-shift5` for the labels of Keyframe and Wksp, `-oracle`,
    /// `-oracle-training` or `-oracle-deployment` for Keyframe's oracle timings, `-point` or
    /// `-image` for Wksp's encoder, `-kN` and `-voteR` for the Wksp rule's options beyond the
    /// paper), so that the ablations' variants live beside the main cells.
    pub fn variant_name(&self, base: &str, memory: Memory) -> String {
        let mut name = base.to_string();
        if memory == Memory::Keyframes {
            match (self.keyframe_oracle_training, self.keyframe_oracle_deployment) {
                (true, true) => name.push_str("-oracle"),
                (true, false) => name.push_str("-oracle-training"),
                (false, true) => name.push_str("-oracle-deployment"),
                (false, false) => {}
            }
        }
        if memory != Memory::Observations && self.label_noise != 0.0 {
            name.push_str(&format!("-noise{}", self.label_noise));
        }
        if memory != Memory::Observations && self.label_shift_frames != 0.0 {
            name.push_str(&format!("-shift{}", self.label_shift_frames));
        }
        if memory == Memory::WorkspaceTokens && self.supervision != SupervisionTarget::Patch {
            name.push_str(&format!("-{}", self.supervision.name()));
        }
        if memory == Memory::WorkspaceTokens {
            name.push_str(&self.wksp_rule_suffix());
        }
        name
    }

    /// The run directory of method `name`'s policy under its task's directory `task_dir`: its
    /// cell's `policy/`, except that a policy depends on its training data alone, so Keyframe
    /// trained on its rule's timings and deployed with oracle timings rolls out (and trains,
    /// once) the policy of the cell deployed with its rule's, `keyframe` or its noise variant.
    /// (`-oracle`, oracle timings in training too, keeps its own: the cell it would share with,
    /// `-oracle-training`, is not one the experiments run.)
    pub fn policy_dir(&self, task_dir: &Path, name: &str, memory: Memory) -> PathBuf {
        let shared = memory == Memory::Keyframes && self.keyframe_oracle_deployment && !self.keyframe_oracle_training;
        let trained_by = match shared {
            true => Self { keyframe_oracle_deployment: false, ..self.clone() },
            false => self.clone(),
        };
        task_dir.join(trained_by.variant_name(name, memory)).join("policy")
    }

    /// `-kN` and `-voteR` for the Wksp rule's options beyond the paper ("" for its own rule).
    pub fn wksp_rule_suffix(&self) -> String {
        let mut suffix = String::new();
        if self.wksp_min_segment_positives != 1 {
            suffix.push_str(&format!("-k{}", self.wksp_min_segment_positives));
        }
        if self.wksp_vote_radius != 0 {
            suffix.push_str(&format!("-vote{}", self.wksp_vote_radius));
        }
        suffix
    }

    /// The name of the dataset of Keyframe's training keyframes: they depend on the training
    /// labels, not on the deployment's.
    pub fn keyframe_dataset_name(&self) -> String {
        Self { keyframe_oracle_deployment: false, ..self.clone() }.variant_name("demos-keyframe", Memory::Keyframes)
    }

    /// Checks what can be checked before anything runs: the tasks, the label shift.
    pub fn check(&self, experiment: &str) -> Result<()> {
        if let Some(t) = self.tasks.iter().find(|t| !TASKS.contains(&t.as_str())) {
            return Err(Error::Config(format!("{experiment}: unknown manipulation task '{t}' (one of {TASKS:?})")));
        }
        if self.wksp_min_segment_positives == 0 {
            return Err(Error::Config(format!("{experiment}: wksp_min_segment_positives must be at least 1 (1: the paper's rule)")));
        }
        if self.wksp_vote_radius > wksp_operators::stages::events::wksp::MAX_VOTE_RADIUS {
            return Err(Error::Config(format!(
                "{experiment}: wksp_vote_radius {} is above {} labeled frames",
                self.wksp_vote_radius,
                wksp_operators::stages::events::wksp::MAX_VOTE_RADIUS
            )));
        }
        if !(self.label_shift_frames.is_finite() && self.label_shift_frames >= 0.0) {
            return Err(Error::Config(format!(
                "{experiment}: label_shift_frames must be a standard deviation of at least 0 frames, got {}",
                self.label_shift_frames
            )));
        }
        Ok(())
    }

    /// For an ablation in `dir`: refuses when `dir` holds a manipulation run (its
    /// `config.json`) made by another configuration than `self`, whose cells the ablation would
    /// otherwise retrain in place. Which tasks and methods either ran does not matter, nor the
    /// fields that only choose a variant ([`Self::shared_identity`]).
    pub fn check_shared_cells(&self, experiment: &str, dir: &Path) -> Result<()> {
        let path = dir.join("config.json");
        let Ok(text) = std::fs::read_to_string(&path) else { return Ok(()) };
        let saved: Self = serde_json::from_str(&text)
            .map_err(|e| Error::data(wksp_operators::Location::file(&path), format!("not a manipulation experiment's config: {e}")))?;
        if saved.shared_identity() != self.shared_identity() {
            return Err(Error::Config(format!(
                "{experiment}: {} was made by another manipulation configuration, whose cells this would retrain in place; pass the --preset and --config of that run",
                path.display()
            )));
        }
        Ok(())
    }

    /// What the cells of every variant share: the configuration without the fields that only
    /// choose a variant's directory (label noise and shift, Keyframe's oracle timings, the
    /// supervision target, the Wksp rule's options), which [`Self::check_shared_cells`] lets
    /// differ, since they never retrain another variant's cells.
    fn shared_identity(&self) -> String {
        let paper = Self {
            label_noise: 0.0,
            label_shift_frames: 0.0,
            keyframe_oracle_training: false,
            keyframe_oracle_deployment: false,
            supervision: SupervisionTarget::Patch,
            wksp_min_segment_positives: 1,
            wksp_vote_radius: 0,
            ..self.clone()
        };
        paper.identity(Memory::WorkspaceTokens)
    }

    /// This configuration as far as it shapes a cell of memory `memory`, for its fingerprint:
    /// the eval's `wave` changes how rollouts are scheduled, not what they compute; which
    /// other tasks and methods run beside it changes nothing of it (the fingerprint adds its
    /// own task and method); label noise does not reach a method that reads no labels, nor
    /// the supervision target one without an encoder.
    fn identity(&self, memory: Memory) -> String {
        let mut config = Self {
            tasks: Vec::new(),
            methods: Vec::new(),
            eval: EvalConfig { wave: 0, ..self.eval.clone() },
            latency: LatencyConfig::default(),
            ..self.clone()
        };
        if memory == Memory::Observations {
            config.label_noise = 0.0;
            config.label_shift_frames = 0.0;
        }
        if memory != Memory::Keyframes {
            (config.keyframe_oracle_training, config.keyframe_oracle_deployment) = (false, false);
        }
        if memory != Memory::WorkspaceTokens {
            config.supervision = SupervisionTarget::Patch;
            (config.wksp_min_segment_positives, config.wksp_vote_radius) = (1, 0);
        }
        serde_json::to_string(&config).unwrap_or_default()
    }

    /// `cap`: the episode cap (HistoryDP's span); `keyframes`: the Keyframe rule's FIFO size.
    fn method(&self, name: &str, cap: usize, keyframes: usize) -> Result<Method> {
        let stride = self.history_stride.max(1);
        let params = MethodParams { frames: cap.div_ceil(stride), stride, keyframes: keyframes.max(1) };
        Method::from_name(name, &params).map_err(|e| Error::Config(format!("manipulation: {e}")))
    }
}

/// One (task, method) result.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ManipulationCell {
    /// The task.
    pub task: String,
    /// The method.
    pub method: String,
    /// Rollout results.
    pub eval: EvalSummary,
    /// Policy training steps (plus the encoder's, for Wksp).
    pub training_steps: u64,
    /// The last training loss of the policy (mean of its last 100 steps).
    pub final_loss: f64,
    /// Seconds of training and evaluation.
    pub wall_seconds: f64,
    /// Fingerprint of the configuration that produced it.
    pub fingerprint: String,
    /// Wksp on a task with a hidden variable: how well the workspace tokens, and the camera's
    /// tokens, tell it at each offset from the first true event (on the demos).
    #[serde(default)]
    pub probe: Option<ProbeReport>,
    /// The first rollout of each outcome as a filmstrip PNG, by outcome, relative to the
    /// experiment's directory (empty for cells made before filmstrips).
    #[serde(default)]
    pub filmstrips: BTreeMap<String, PathBuf>,
}

/// The experiment's report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ManipulationReport {
    /// The configuration.
    pub config: ManipulationExperimentConfig,
    /// Every cell, by task, then method.
    pub cells: Vec<ManipulationCell>,
    /// Seconds the whole run took (a rerun that reuses cells takes less).
    pub wall_seconds: f64,
    /// The latency table on the first task (measured again by every run).
    #[serde(default)]
    pub latency: Option<LatencyReport>,
}

/// Runs the experiment into `out`, resuming whatever an earlier run finished.
pub fn run_manipulation_experiment(config: &ManipulationExperimentConfig, out: &Path, log: Log) -> Result<ManipulationReport> {
    let started = Instant::now();
    config.check("manipulation")?;
    for m in &config.methods {
        config.method(m, 1, 1)?;
    }
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    write_json(&out.join("config.json"), config)?;
    let mut cells = Vec::new();
    for task in &config.tasks {
        cells.extend(run_cells(config, task, &out.join(task), log)?);
    }
    let latency = match config.tasks.first() {
        Some(task) => {
            let cell = |m: &String| -> Result<PathBuf> { Ok(config.policy_dir(&out.join(task), m, config.method(m, 1, 1)?.memory())) };
            let policies: Vec<PathBuf> = config.methods.iter().map(cell).collect::<Result<_>>()?;
            let report = latency::measure(&policies, &config.task_config(task)?, &config.latency)?;
            log(&format!("{task} latency:\n{}", report.to_markdown()));
            Some(report)
        }
        None => None,
    };
    let report = ManipulationReport { config: config.clone(), cells, wall_seconds: started.elapsed().as_secs_f64(), latency };
    write_report(out, &report, &report.to_markdown())?;
    crate::plot::success_by_task(&report, &out.join("success_by_task.png"))?;
    Ok(report)
}

/// Every method of `config` on `task`, in `dir` (the experiment's `DIR/{task}`): each cell
/// reused when finished by this configuration, else trained and evaluated. The ablations call
/// it with their variants of one configuration, so that they share its datasets and cells.
pub fn run_cells(config: &ManipulationExperimentConfig, task: &str, dir: &Path, log: Log) -> Result<Vec<ManipulationCell>> {
    let task_config = config.task_config(task)?;
    let env = task_config.build()?;
    let labeling = builtin_labeling(task).ok_or_else(|| Error::Internal(format!("{task} has no labeling parameters")))?;
    // The episode cap in policy steps, for HistoryDP's span.
    let cap = serde_json::to_value(&task_config).ok().and_then(|v| v["max_steps"].as_u64()).unwrap_or(1) as usize;
    let noise = config.label_noise;
    // The training labels; the in-loop labeler answers without the shift (see the field).
    let oracle = |sample_rate: usize| OracleLabelerConfig {
        false_positive_rate: noise,
        false_negative_rate: noise,
        sample_rate,
        seed: config.seed,
        shift_frames: config.label_shift_frames,
        ..Default::default()
    };
    // Keyframe's rule and labels at its sample rate, or with oracle timings at every frame.
    let keyframe_rule = |oracle: bool| if oracle { KeyframeConfig { sample_rate: 1, ..labeling.keyframe } } else { labeling.keyframe };
    let keyframe_rate = |oracle: bool| keyframe_rule(oracle).sample_rate.max(1) as usize;
    let workers = 2;
    let demos = pipeline(
        workers,
        SourceConfig::Collect(CollectConfig { task: task_config.clone(), episodes: config.demos, seed: config.seed }),
        vec![StageConfig::Tokenize(TokenizeConfig { backbone: config.backbone.clone(), ..TokenizeConfig::default() })],
        dir.join("demos"),
    )?;
    let image = || Some(ImageFeatures { pooler: config.image_pooler, ..ImageFeatures::mean("tokens.global") });
    let mut cells = Vec::new();
    for name in &config.methods {
        let method = config.method(name, cap, labeling.keyframe.max_events)?;
        let memory = method.memory();
        let variant = |base: &str| config.variant_name(base, memory);
        let method_dir = dir.join(variant(name));
        let fingerprint = wksp_operators::dataset::fingerprint(&[&config.identity(memory), task, name]);
        if let Some(cell) = finished_cell(&method_dir, |c: &ManipulationCell| c.fingerprint == fingerprint) {
            log(&format!("{task} {}: reused ({:.0}% success)", variant(name), 100.0 * cell.eval.success_rate));
            cells.push(cell);
            continue;
        }
        let started = Instant::now();
        let mut memory_probe = None;
        let (data, encoder, extra_steps, features) = match method.memory() {
            Memory::Observations => (demos.clone(), None, 0, image()),
            Memory::Keyframes => {
                let stages = vec![
                    StageConfig::Label(LabelConfig::Oracle(oracle(keyframe_rate(config.keyframe_oracle_training)))),
                    StageConfig::Events(EventsConfig::Keyframe(keyframe_rule(config.keyframe_oracle_training))),
                ];
                (pipeline(workers, SourceConfig::Dataset { path: demos.clone() }, stages, dir.join(config.keyframe_dataset_name()))?, None, 0, image())
            }
            Memory::WorkspaceTokens => {
                let point = PointConfig {
                    pointer: PointerConfig::Oracle(OraclePointerConfig { seed: config.seed, ..Default::default() }),
                    tracking_interval: labeling.tracking_interval,
                    ..Default::default()
                };
                let stages = vec![
                    StageConfig::Label(LabelConfig::Oracle(oracle(labeling.sample_rate))),
                    StageConfig::Events(EventsConfig::Wksp(wksp_rule(config, labeling.wksp))),
                    StageConfig::Point(point),
                    StageConfig::Salient(SalientSetsConfig { max_size: config.salient_max_size, ..Default::default() }),
                ];
                // The salient sets depend on the labels, not on the supervision target.
                let labels = ManipulationExperimentConfig { supervision: SupervisionTarget::Patch, ..config.clone() };
                let salient_dir = dir.join(labels.variant_name("demos-wksp", Memory::WorkspaceTokens));
                let salient = pipeline(workers, SourceConfig::Dataset { path: demos.clone() }, stages, salient_dir)?;
                let mut encoder = config.encoder.clone();
                encoder.input = EncoderInput { tokens: Some("tokens.global".into()), supervision: config.supervision, tokenizer: None };
                encoder.model.slots = config.salient_max_size;
                encoder.proprio_dims = 10;
                let episodes = encoder_training::load_episodes(&Dataset::open(&salient)?, &mut encoder.input)?;
                let encoder_dir = dir.join(variant("encoder"));
                let state = encoder_training::train_encoder(&episodes, &encoder, &encoder_dir, |_, _, _| true)?;
                log(&format!("{task} {}: {} steps, best val loss {:.4}", variant("encoder"), state.step, state.best_val.map_or(f64::NAN, |b| b.0)));
                let encode = vec![StageConfig::Encode(EncodeConfig { run: encoder_dir.clone(), seed: 0 })];
                let encoded = pipeline(workers, SourceConfig::Dataset { path: salient }, encode, dir.join(variant("demos-encoded")))?;
                if let Some(hidden) = builtin_hidden_variable(task) {
                    let features = vec![wksp_operators::core::schema::WORKSPACE_TOKEN.into(), "tokens.global".into()];
                    // A diagnostic: a run too small to probe (one class among its demos) goes on without it.
                    match probe(&encoded, &ProbeConfig { features, target: hidden.into(), ..ProbeConfig::default() }) {
                        Ok(report) => {
                            log(&format!("{task} memory probe:\n{}", report.to_markdown()));
                            memory_probe = Some(report);
                        }
                        Err(e) => log(&format!("{task} memory probe skipped: {e}")),
                    }
                }
                (encoded, Some(encoder_dir), state.step, None)
            }
        };
        let training = PolicyTrainingConfig { method, image: features, proprio_dims: 10, ..config.policy.clone() };
        let deployed = memory == Memory::Keyframes && config.keyframe_oracle_deployment;
        let labeler = match deployed {
            true => OracleLabelerConfig { sample_rate: 1, seed: config.seed, ..Default::default() },
            false => OracleLabelerConfig { shift_frames: 0.0, ..oracle(keyframe_rate(false)) },
        };
        let eval = EvalConfig { labeler, keyframe: keyframe_rule(deployed), ..config.eval.clone() };
        let (state, summary, filmstrips) = train_and_evaluate(
            env.as_ref(),
            &data,
            training,
            encoder.as_deref(),
            &eval,
            CellDirs { policy: &config.policy_dir(dir, name, memory), cell: &method_dir },
            Some(IMAGE_GLOBAL),
        )?;
        let tail = &state.metrics[state.metrics.len().saturating_sub(100)..];
        let cell = ManipulationCell {
            task: task.to_string(),
            method: name.clone(),
            eval: summary,
            training_steps: state.step + extra_steps,
            final_loss: tail.iter().map(|m| m.loss).sum::<f64>() / tail.len().max(1) as f64,
            wall_seconds: started.elapsed().as_secs_f64(),
            fingerprint,
            probe: memory_probe,
            filmstrips: filmstrips.into_iter().map(|(outcome, path)| (outcome, Path::new(task).join(variant(name)).join(path))).collect(),
        };
        write_json(&method_dir.join("cell.json"), &cell)?;
        log(&format!(
            "{task} {}: {:.0}% success [{:.0}%, {:.0}%], outcomes {:?} ({:.0} s)",
            variant(name),
            100.0 * cell.eval.success_rate,
            100.0 * cell.eval.interval[0],
            100.0 * cell.eval.interval[1],
            cell.eval.outcomes,
            cell.wall_seconds
        ));
        cells.push(cell);
    }
    Ok(cells)
}

/// The task's Wksp rule with this configuration's options beyond the paper.
fn wksp_rule(config: &ManipulationExperimentConfig, task_rule: WkspEventsConfig) -> WkspEventsConfig {
    WkspEventsConfig { min_segment_positives: config.wksp_min_segment_positives, vote_radius: config.wksp_vote_radius, ..task_rule }
}

/// The baselines whose memory failure a task's filmstrips show, in order of preference.
const FILMSTRIP_BASELINES: [&str; 3] = ["vanilla-dp", "history-dp", "keyframe"];

/// The paper's cross-task average success and its standard error, where its text gives them
/// (section "Results"): `(method, mean, s.e.)`.
pub const PAPER_AVERAGES: [(&str, f64, f64); 2] = [("wksp", 0.915, 0.022), ("keyframe", 0.668, 0.032)];

impl ManipulationReport {
    /// A method's success rate averaged over the tasks it ran on, with the standard error of
    /// that mean over tasks (0 for a single task): the paper's "91.5% ± 2.2".
    pub fn average(&self, method: &str) -> (f64, f64) {
        let rates: Vec<f64> = self.cells.iter().filter(|x| x.method == method).map(|x| x.eval.success_rate).collect();
        let n = rates.len() as f64;
        let mean = rates.iter().sum::<f64>() / n.max(1.0);
        let se = if rates.len() > 1 { (rates.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt() / n.sqrt() } else { 0.0 };
        (mean, se)
    }

    /// Per task, the filmstrips of one Wksp success and one baseline memory failure (the
    /// paper's figure "filmstrips" shows demonstrations; these are rollouts).
    fn filmstrips_markdown(&self) -> String {
        let mut s = String::from(
            "\n## Filmstrips\n\nPer task, the first Wksp rollout that succeeded and the first memory failure of a baseline (about 32 frames each; red: keyframes, firing decoder slots).\n\n",
        );
        for t in &self.config.tasks {
            let cell = |m: &str| self.cells.iter().find(|x| &x.task == t && x.method == m);
            let wksp = match cell("wksp").and_then(|c| c.filmstrips.get("success")) {
                Some(path) => format!("wksp success: ![]({})", path.display()),
                None => "wksp: no success to show".to_string(),
            };
            let failure = FILMSTRIP_BASELINES
                .iter()
                .find_map(|m| cell(m).and_then(|c| c.filmstrips.get("memory-error")).map(|p| format!("{m} memory error: ![]({})", p.display())))
                .unwrap_or_else(|| "no baseline memory error to show".to_string());
            s.push_str(&format!("- {t}: {wksp}; {failure}\n"));
        }
        s
    }

    /// Success per task and method with its interval, the cross-task average with its standard
    /// error, and failure classes, as Markdown.
    pub fn to_markdown(&self) -> String {
        let c = &self.config;
        let mut s = String::from("# Manipulation: success per task and method\n\n");
        s.push_str(&format!(
            "{} expert demos per task (the paper: 272, HalfAndHalf 300), {}x{} camera (the paper: 224), CubeDrop with {} cubes (the paper: 5), episode cap {}, oracle labels with {} noise, {} closed-loop rollouts per cell (the paper: 100); policies {} steps (the paper: 500k), encoder {} steps; the baselines see frames as {} (the paper: a ResNet trained with the policy). Wall time {:.0} s.\n\n",
            c.demos,
            c.image_size,
            c.image_size,
            c.cube_drop_target,
            c.max_steps.map_or_else(|| "per task".to_string(), |m| m.to_string()),
            c.label_noise,
            c.eval.episodes,
            c.policy.max_steps,
            c.encoder.max_steps,
            c.image_pooler.map_or_else(
                || "each frame's mean frozen patch token".to_string(),
                |p| format!("frozen patch tokens through a {}-wide attention pooler trained with the policy", p.dim)
            ),
            self.wall_seconds
        ));
        s.push_str("| task |");
        for m in &c.methods {
            s.push_str(&format!(" {m} |"));
        }
        s.push_str("\n|---|");
        s.push_str(&"---|".repeat(c.methods.len()));
        s.push('\n');
        for t in &c.tasks {
            s.push_str(&format!("| {t} |"));
            for m in &c.methods {
                match self.cells.iter().find(|x| &x.task == t && &x.method == m) {
                    Some(x) => {
                        s.push_str(&format!(" {:.0}% [{:.0}, {:.0}] |", 100.0 * x.eval.success_rate, 100.0 * x.eval.interval[0], 100.0 * x.eval.interval[1]))
                    }
                    None => s.push_str(" - |"),
                }
            }
            s.push('\n');
        }
        s.push_str("| average (± s.e.) |");
        for m in &c.methods {
            let (mean, se) = self.average(m);
            s.push_str(&format!(" {:.0}% ± {:.0} |", 100.0 * mean, 100.0 * se));
        }
        let paper: Vec<String> = PAPER_AVERAGES.iter().map(|(m, mean, se)| format!("{m} {:.1}% ± {:.1}", 100.0 * mean, 100.0 * se)).collect();
        s.push_str(&format!("\n\nThe paper (figure real-results), on average: {}. The figure: `success_by_task.png`.\n\n", paper.join(", ")));
        s.push_str(
            "| task | method | memory errors | control errors | training steps | final loss | wall s | replan ms |\n|---|---|---|---|---|---|---|---|\n",
        );
        for x in &self.cells {
            s.push_str(&format!(
                "| {} | {} | {} | {} | {} | {:.4} | {:.0} | {:.2} |\n",
                x.task,
                x.method,
                x.eval.outcome_count("memory-error"),
                x.eval.outcome_count("control-error"),
                x.training_steps,
                x.final_loss,
                x.wall_seconds,
                x.eval.mean_replan_ms
            ));
        }
        s.push_str(&self.filmstrips_markdown());
        if let Some(latency) = &self.latency {
            s.push_str("\n## Latency (the paper's table \"latency\")\n\n");
            s.push_str(&latency.to_markdown());
        }
        for x in self.cells.iter().filter(|x| x.probe.is_some()) {
            if let Some(p) = &x.probe {
                s.push_str(&format!("\n## {} {}: memory probe\n\n", x.task, x.method));
                s.push_str(p.to_markdown().split_once("\n\n").map_or("", |(_, rest)| rest));
            }
        }
        s
    }
}
