//! The `wksp` command line.

mod bench;

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand, ValueEnum};
use indexmap::IndexMap;
use indicatif::{ProgressBar, ProgressStyle};
use serde::de::DeserializeOwned;
use wksp::operators::dataset::{Dataset, FeatureStats, STATS_PATH, WriterOptions};
use wksp::operators::stages::events::report::EventReport;
use wksp::operators::core::schema::{EVENT_INDEX, EVENT_MEMORY, LABEL_EVENT, PRIVILEGED_EVENT};
use wksp::pipelines::{CollectConfig, EventsConfig, LabelConfig, PipelineConfig, Progress, RunSummary, SourceConfig, StageConfig, run_pipeline};

#[derive(Parser)]
#[command(name = "wksp", version, about = "Workspace models: VLM-distilled memory for robot policies, as Arrow dataflows", propagate_version = true)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the main job on built-in defaults: the PointGoal experiment's quick preset (all four methods, L in 8..64).
    Quickstart(QuickstartArgs),
    /// Record expert demonstrations of a task as a LeRobot v3 dataset.
    Collect(CollectArgs),
    /// Run a frozen backbone over a camera column once: adds `tokens.<camera>` ([patches, dim] per frame).
    Tokenize(TokenizeArgs),
    /// Label a dataset's frames with answers to the task's event question.
    Label(LabelArgs),
    /// Point at the task's objects on event frames and every tracking interval (after `events`): adds `label.point.event` / `.transient`.
    Point(PointArgs),
    /// Post-process event labels into events (Wksp median rule or Keyframe rising edges).
    Events(EventsArgs),
    /// Build salient sets S_t (events persist, transients at their frame) from post-processed events.
    Salient(SalientArgs),
    /// Train the workspace encoder and set decoder on a dataset with salient sets.
    TrainEncoder(TrainEncoderArgs),
    /// Embed every frame with a trained encoder (adds `workspace.token`).
    Encode(EncodeArgs),
    /// Train a diffusion policy for one method (vanilla-dp, history-dp, keyframe, wksp) on a dataset.
    TrainPolicy(TrainPolicyArgs),
    /// Roll a trained policy out in closed loop: success rate with a 95% interval, per-episode Parquet.
    Eval(EvalArgs),
    /// Run a whole experiment: `point-goal` (success vs. horizon, all methods) or `label-noise` (event rules under noisy labels).
    Experiment(ExperimentArgs),
    /// Time one encoder training step, one policy training step and one replan, in candle and in PyTorch CPU.
    Bench(BenchArgs),
    /// Summarize a dataset: episodes, frames, features, label coverage, events.
    Info(InfoArgs),
    /// Draw one episode's camera frames as a filmstrip PNG, with timesteps and event marks.
    Render(RenderArgs),
    /// Memory probe: how well each feature column tells an episode's hidden variable, by frames
    /// after its first event (held-out ridge classifier, folds by episode).
    Probe(ProbeArgs),
    /// Figures of a dataset: `events` draws an episode's per-frame labels over time with its events marked.
    Plot(PlotArgs),
    /// Run a whole pipeline described by a TOML file as one timely dataflow.
    Run(RunArgs),
}

/// Workers and processes of the timely dataflow (timely's own -n/-p/-h options).
#[derive(Args, Clone)]
struct DataflowArgs {
    /// Worker threads per process.
    #[arg(short = 'w', long, default_value_t = 1)]
    workers: usize,
    /// Number of processes (each runs this same command with its own --process).
    #[arg(short = 'n', long, default_value_t = 1)]
    processes: usize,
    /// Index of this process, 0..processes.
    #[arg(short = 'p', long, default_value_t = 0)]
    process: usize,
    /// File with one host:port per line, one line per process (default: localhost:2101+i); timely's -h, spelled out so that -h is help.
    #[arg(long)]
    hostfile: Option<PathBuf>,
    /// Bound on a data file's size, MB (a new file is started once one holds this much).
    #[arg(long, default_value_t = 100.0)]
    data_file_mb: f64,
}

impl DataflowArgs {
    fn timely(&self) -> Result<timely::Config> {
        if self.workers == 0 || self.processes == 0 {
            bail!("--workers and --processes must be at least 1");
        }
        let communication = if self.processes > 1 {
            if self.process >= self.processes {
                bail!("--process {} is not below --processes {}", self.process, self.processes);
            }
            let addresses = match &self.hostfile {
                Some(path) => {
                    let text = std::fs::read_to_string(path).with_context(|| format!("reading hostfile {}", path.display()))?;
                    let hosts: Vec<String> = text.lines().map(str::trim).filter(|l| !l.is_empty()).take(self.processes).map(String::from).collect();
                    if hosts.len() < self.processes {
                        bail!("{}: {} addresses for --processes {}", path.display(), hosts.len(), self.processes);
                    }
                    hosts
                }
                None => (0..self.processes).map(|i| format!("localhost:{}", 2101 + i)).collect(),
            };
            timely::CommunicationConfig::Cluster { threads: self.workers, process: self.process, addresses, report: false, zerocopy: false }
        } else if self.workers > 1 {
            timely::CommunicationConfig::Process(self.workers)
        } else {
            timely::CommunicationConfig::Thread
        };
        Ok(timely::Config { communication, worker: timely::WorkerConfig::default() })
    }
    fn writer(&self) -> WriterOptions {
        WriterOptions { data_file_bytes: (self.data_file_mb.max(0.0) * 1024.0 * 1024.0) as u64, ..WriterOptions::default() }
    }
}

/// The registry's tasks as the values of `--task`, each with its one-line description.
fn task_names() -> clap::builder::PossibleValuesParser {
    use wksp::operators::tasks::TaskConfig;
    clap::builder::PossibleValuesParser::new(TaskConfig::ALL.iter().map(|(name, about)| clap::builder::PossibleValue::new(*name).help(*about)))
}

#[derive(Args)]
struct CollectArgs {
    /// Task to collect.
    #[arg(long, value_parser = task_names())]
    task: Option<String>,
    /// PointGoal: episode length L (steps until the goal must be reached).
    #[arg(long)]
    horizon: Option<usize>,
    /// PointGoal: steps the expert takes to move to the goal at the end.
    #[arg(long)]
    move_steps: Option<usize>,
    /// CubeDrop: cubes to put in the bowl (the paper: 5).
    #[arg(long)]
    target: Option<usize>,
    /// Franka tasks: episode cap in policy steps.
    #[arg(long)]
    max_steps: Option<usize>,
    /// Franka tasks: square camera image side in pixels (64 .. 224).
    #[arg(long)]
    image_size: Option<usize>,
    /// Franka tasks: also record the wrist camera.
    #[arg(long)]
    wrist_camera: bool,
    /// Number of episodes.
    #[arg(long)]
    episodes: Option<usize>,
    /// Dataset seed (episode e depends only on the seed and e).
    #[arg(long)]
    seed: Option<u64>,
    /// TOML file with the same keys as these flags (task, horizon, episodes, seed, ...); flags override it.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Output dataset directory.
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    dataflow: DataflowArgs,
}

#[derive(Args)]
struct RenderArgs {
    /// Dataset directory (with an image column).
    dir: PathBuf,
    /// Episode index.
    #[arg(long, default_value_t = 0)]
    episode: i64,
    /// Image column.
    #[arg(long, default_value = "observation.images.global")]
    camera: String,
    /// Show every k-th frame (default: about 32 frames in all); event frames are always shown.
    #[arg(long)]
    every: Option<usize>,
    /// Frames per row.
    #[arg(long, default_value_t = 8)]
    columns: usize,
    /// Output PNG.
    #[arg(long)]
    out: PathBuf,
}

#[derive(Args)]
struct PlotArgs {
    #[command(subcommand)]
    figure: PlotFigure,
}

#[derive(Subcommand)]
enum PlotFigure {
    /// One episode's labeler answers per frame (and the truth, where the dataset has it) over time, post-processed events as lines.
    Events {
        /// Dataset directory with `label.event` (and `event.index` after `wksp events`).
        dir: PathBuf,
        /// Episode index.
        #[arg(long, default_value_t = 0)]
        episode: i64,
        /// Output PNG.
        #[arg(long)]
        out: PathBuf,
    },
}

#[derive(Clone, Copy, ValueEnum)]
enum LabelerName {
    /// Answers from privileged simulator state, with seeded noise.
    Oracle,
    /// A VLM behind an OpenAI-compatible chat-completions server (vLLM, SGLang, Ollama, mistral.rs).
    #[value(name = "openai")]
    OpenAi,
}

/// Flags of a VLM behind an OpenAI-compatible server (labelers and pointers named `openai`).
#[derive(Args)]
struct VlmArgs {
    /// Base URL of a server, e.g. http://localhost:8000/v1 (repeat for several; requests go round-robin).
    #[arg(long = "endpoint")]
    endpoints: Vec<String>,
    /// The served model name.
    #[arg(long)]
    model: Option<String>,
    /// Use a built-in task's prompts (paper appendix C): cube-drop, drawer-recall, balance-bar, half-and-half.
    #[arg(long)]
    prompts: Option<String>,
    /// Requests in flight at once per worker.
    #[arg(long)]
    max_in_flight: Option<usize>,
    /// Response cache directory (a rerun pays for nothing twice).
    #[arg(long)]
    cache_dir: Option<PathBuf>,
    /// Environment variable holding the API key.
    #[arg(long)]
    api_key_env: Option<String>,
}

impl VlmArgs {
    /// Config overrides, keys under `prefix` (`""` for a labeler, `"pointer."` for a pointer).
    fn overrides(&self, prefix: &str) -> Vec<(String, Option<toml::Value>)> {
        let endpoints = (!self.endpoints.is_empty()).then(|| toml::Value::Array(self.endpoints.iter().map(|e| toml::Value::String(e.clone())).collect()));
        [
            ("client.endpoints", endpoints),
            ("client.model", text(self.model.as_deref())),
            ("client.max_in_flight", int(self.max_in_flight)),
            ("client.cache_dir", self.cache_dir.as_ref().map(|p| toml::Value::String(p.display().to_string()))),
            ("client.api_key_env", text(self.api_key_env.as_deref())),
            ("prompts.task", text(self.prompts.as_deref())),
        ]
        .into_iter()
        .map(|(k, v)| (format!("{prefix}{k}"), v))
        .collect()
    }
    fn given(&self) -> bool {
        !self.endpoints.is_empty()
            || self.model.is_some()
            || self.prompts.is_some()
            || self.max_in_flight.is_some()
            || self.cache_dir.is_some()
            || self.api_key_env.is_some()
    }
}

#[derive(Clone, Copy, ValueEnum)]
enum PointerName {
    /// True points from privileged simulator state, with jitter and drops.
    Oracle,
    /// A pointing VLM behind an OpenAI-compatible server (Molmo, Molmo2, Qwen3-VL, a JSON wrapper).
    #[value(name = "openai")]
    OpenAi,
}

#[derive(Args)]
struct PointArgs {
    /// Input dataset with `event.index` (from `wksp events`) and an image column.
    input: PathBuf,
    /// The paper's labeling parameters for a Franka task (appendix C, table "Parameters for VLM Prompting"): cube-drop, drawer-recall, balance-bar or half-and-half; --config and the flags override them.
    #[arg(long)]
    preset: Option<String>,
    /// Pointer.
    #[arg(long, value_enum)]
    pointer: Option<PointerName>,
    /// Ask the transient prompt every k frames (0: never).
    #[arg(long)]
    tracking_interval: Option<i64>,
    /// Oracle: standard deviation of the point jitter, pixels.
    #[arg(long)]
    jitter_px: Option<f64>,
    /// Oracle: probability that an answer is dropped.
    #[arg(long)]
    drop_rate: Option<f64>,
    /// Oracle: seed of the noise.
    #[arg(long)]
    seed: Option<u64>,
    /// openai: how the model writes points (molmo, molmo2, qwen3-vl, json).
    #[arg(long)]
    format: Option<String>,
    #[command(flatten)]
    vlm: VlmArgs,
    /// TOML file with the point stage's keys (tracking_interval, [pointer] kind = "oracle" | "openai", ...); flags override it.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Output dataset directory.
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    dataflow: DataflowArgs,
}

#[derive(Args)]
struct LabelArgs {
    /// Input dataset.
    input: PathBuf,
    /// The paper's labeling parameters for a Franka task (appendix C, table "Parameters for VLM Prompting"): cube-drop, drawer-recall, balance-bar or half-and-half; --config and the flags override them.
    #[arg(long)]
    preset: Option<String>,
    /// Labeler.
    #[arg(long, value_enum)]
    labeler: Option<LabelerName>,
    /// Oracle: probability that a true "no" is answered "yes".
    #[arg(long)]
    false_positive_rate: Option<f64>,
    /// Oracle: probability that a true "yes" is answered "no".
    #[arg(long)]
    false_negative_rate: Option<f64>,
    /// Label every k-th frame (frame_index % k == 0).
    #[arg(long)]
    sample_rate: Option<usize>,
    /// Seed of the oracle's noise.
    #[arg(long)]
    seed: Option<u64>,
    #[command(flatten)]
    vlm: VlmArgs,
    /// TOML file with the same keys as these flags (labeler, false_positive_rate, ...); flags override it.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Output dataset directory.
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    dataflow: DataflowArgs,
}

#[derive(Args)]
struct TokenizeArgs {
    /// Input dataset with an image column.
    input: PathBuf,
    /// Backbone: `builtin` (the seeded convolutional patch encoder, no weights), `dinov2:DIR` or `dinov3:DIR` (a Hugging Face model directory: config.json, model.safetensors, preprocessor_config.json).
    #[arg(long)]
    backbone: Option<String>,
    /// Image column to tokenize.
    #[arg(long)]
    camera: Option<String>,
    /// Frames per backbone call.
    #[arg(long)]
    batch_size: Option<usize>,
    /// TOML file with the tokenize stage's keys (backbone, camera, batch_size); flags override it.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Output dataset directory.
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    dataflow: DataflowArgs,
}

#[derive(Clone, Copy, ValueEnum)]
enum RuleName {
    /// Median frame of each run of positives (offline, paper appendix C.2).
    Wksp,
    /// Rising edges with cooldown and a FIFO (causal, the Keyframe baseline).
    Keyframe,
}

#[derive(Args)]
struct EventsArgs {
    /// Input dataset with `label.event`.
    input: PathBuf,
    /// The paper's labeling parameters for a Franka task (appendix C, table "Parameters for VLM Prompting"): cube-drop, drawer-recall, balance-bar or half-and-half; --config and the flags override them.
    #[arg(long)]
    preset: Option<String>,
    /// Post-processing rule.
    #[arg(long, value_enum)]
    rule: Option<RuleName>,
    /// Wksp: a gap larger than this between positives starts a new event.
    #[arg(long)]
    min_event_separation_steps: Option<i64>,
    /// Wksp: keep the first N events; Keyframe: FIFO capacity.
    #[arg(long)]
    max_events: Option<usize>,
    /// Keyframe: never classify frames before this one.
    #[arg(long)]
    ignore_before: Option<i64>,
    /// Keyframe: frames skipped after a keyframe.
    #[arg(long)]
    cooldown: Option<i64>,
    /// Keyframe: classify every k-th frame.
    #[arg(long)]
    sample_rate: Option<i64>,
    /// TOML file with the same keys as these flags (rule, max_events, ...); flags override it.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Output dataset directory.
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    dataflow: DataflowArgs,
}

#[derive(Args)]
struct SalientArgs {
    /// Input dataset with `event.memory`.
    input: PathBuf,
    /// m: the most members a salient set may have (the set decoder's slots).
    #[arg(long)]
    max_size: Option<usize>,
    /// Add the current observation as a transient token every k frames (0: never).
    #[arg(long)]
    tracking_interval: Option<i64>,
    /// TOML file with the same keys as these flags; flags override it.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Output dataset directory.
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    dataflow: DataflowArgs,
}

#[derive(Args)]
struct TrainEncoderArgs {
    /// Input dataset with `salient.step` (from `wksp salient`).
    input: PathBuf,
    #[command(flatten)]
    training: TrainingFlags,
    /// Image tasks: the patch-token column the encoder observes (from `wksp tokenize`, e.g. tokens.global); state tasks observe observation.state.
    #[arg(long)]
    tokens: Option<String>,
    /// Image tasks: what the decoder reconstructs of a salient member: patch (its patch token, the paper's method), point (its labeled point) or image (its frame's mean token).
    #[arg(long)]
    supervision: Option<String>,
    /// Decoder slots m (default: the dataset's salient --max-size, from its provenance).
    #[arg(long)]
    slots: Option<usize>,
}

/// The flags `train-encoder` and `train-policy` share.
#[derive(Args)]
struct TrainingFlags {
    /// Starting configuration: test (seconds), quick (the PointGoal experiment's sizes, CPU), paper (the paper's sizes, for a GPU).
    #[arg(long, default_value = "quick")]
    preset: String,
    /// Training steps.
    #[arg(long)]
    max_steps: Option<u64>,
    /// Batch size: episodes (train-encoder) or windows (train-policy).
    #[arg(long)]
    batch_size: Option<usize>,
    /// Peak learning rate.
    #[arg(long)]
    lr: Option<f64>,
    /// Seed of initialization, batches and noise (and of the encoder's split and slots).
    #[arg(long)]
    seed: Option<u64>,
    /// The proprio input (encoder; wksp policies): the first this many components of observation.state (2 for PointGoal, 10 for the Franka pose).
    #[arg(long)]
    proprio_dims: Option<usize>,
    /// TOML file with the training config's keys laid over the preset; flags override it.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Run directory (config.json, model.safetensors, metrics.parquet, last/); an interrupted run there resumes.
    #[arg(long)]
    out: PathBuf,
}

impl TrainingFlags {
    /// `preset` with the config file and the flags laid over it.
    fn resolve<T: serde::Serialize + DeserializeOwned>(&self, preset: &T, more: Vec<(&str, Option<toml::Value>)>) -> Result<T> {
        let base = toml::Table::try_from(preset).context("preset as TOML")?;
        let mut overrides = vec![
            ("max_steps", int(self.max_steps)),
            ("batch_size", int(self.batch_size)),
            ("lr", float(self.lr)),
            ("seed", int(self.seed)),
            ("proprio_dims", int(self.proprio_dims)),
        ];
        overrides.extend(more);
        merged_over(base, self.config.as_deref(), overrides)
    }
}

/// Runs `train` with a progress bar over `steps` showing the loss; returns its result and the seconds it took.
fn with_step_bar<S>(label: &str, steps: u64, train: impl FnOnce(&mut dyn FnMut(u64, u64, f64) -> bool) -> wksp::operators::Result<S>) -> Result<(S, f64)> {
    let bar = ProgressBar::new(steps);
    bar.set_style(
        ProgressStyle::with_template(&format!("{label} [{{bar:30}}] {{pos}}/{{len}} steps {{msg}} {{elapsed}}"))
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    let started = std::time::Instant::now();
    // Logs (stderr not a terminal) get no bar: a line every twentieth of the run instead.
    let plain = !std::io::stderr().is_terminal();
    let every = steps.div_ceil(20).max(1);
    let result = train(&mut |step, _, loss| {
        bar.set_position(step);
        bar.set_message(format!("loss {loss:.4}"));
        if plain && (step.is_multiple_of(every) || step == steps) {
            eprintln!("{label}: step {step}/{steps}, loss {loss:.4}, {:.0} s", started.elapsed().as_secs_f64());
        }
        true
    });
    bar.finish_and_clear();
    Ok((result?, started.elapsed().as_secs_f64()))
}

#[derive(Args)]
struct EncodeArgs {
    /// Input dataset with `observation.state`.
    input: PathBuf,
    /// A `wksp train-encoder` run directory.
    #[arg(long)]
    run: PathBuf,
    /// Seed of the slots z of an encoder with drawn slots (`slot = "noise"`; a learned slot draws none).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Output dataset directory.
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    dataflow: DataflowArgs,
}

#[derive(Args)]
struct InfoArgs {
    /// Dataset directory.
    dir: PathBuf,
}

#[derive(Args)]
struct ProbeArgs {
    /// Dataset directory.
    dir: PathBuf,
    /// Feature columns, comma-separated, each probed on its own (float vectors or tensors; default workspace.token).
    #[arg(long, value_delimiter = ',')]
    features: Option<Vec<String>>,
    /// The hidden variable: a scalar column constant within each episode (default privileged.com_offset).
    #[arg(long)]
    target: Option<String>,
    /// Offset 0 is this bool column's first true frame (default privileged.event).
    #[arg(long)]
    anchor: Option<String>,
    /// First offset, frames (default -20).
    #[arg(long, allow_hyphen_values = true)]
    from: Option<i64>,
    /// Last offset, frames (default 100).
    #[arg(long)]
    to: Option<i64>,
    /// Offset step, frames (default 10).
    #[arg(long)]
    step: Option<usize>,
    /// Folds by episode (default 5).
    #[arg(long)]
    folds: Option<usize>,
    /// Write report.md and report.json here.
    #[arg(long)]
    out: Option<PathBuf>,
}

#[derive(Args)]
struct RunArgs {
    /// Pipeline file (TOML: source, stages, output).
    pipeline: PathBuf,
    /// Override the pipeline's output directory.
    #[arg(long)]
    out: Option<PathBuf>,
    #[command(flatten)]
    dataflow: DataflowArgs,
}

#[derive(Args)]
struct QuickstartArgs {
    /// Directory of the experiment (datasets, runs, report.md, success_vs_horizon.png).
    #[arg(long, default_value = "wksp-quickstart")]
    out: PathBuf,
}

/// The registry's methods as the values of `--method`, each with its one-line description.
fn method_names() -> clap::builder::PossibleValuesParser {
    use wksp::operators::learn::policy::Method;
    clap::builder::PossibleValuesParser::new(Method::ALL.iter().map(|(name, about)| clap::builder::PossibleValue::new(*name).help(*about)))
}

#[derive(Args)]
struct TrainPolicyArgs {
    /// Input dataset (`observation.state`, `action`; keyframe: `event.memory` of the Keyframe rule; wksp: `workspace.token`).
    input: PathBuf,
    /// What the policy is conditioned on.
    #[arg(long, value_parser = method_names())]
    method: String,
    /// history-dp: observations in context.
    #[arg(long, default_value_t = 8)]
    history_frames: usize,
    /// history-dp: steps between them.
    #[arg(long, default_value_t = 1)]
    history_stride: usize,
    /// keyframe: keyframe slots in context.
    #[arg(long, default_value_t = 1)]
    keyframes: usize,
    /// Image tasks, the baselines: append each frame's mean patch token from this token column (from `wksp tokenize`, e.g. tokens.global) to its observation; rollouts run the same backbone on the camera.
    #[arg(long)]
    image_features: Option<String>,
    #[command(flatten)]
    training: TrainingFlags,
}

#[derive(Args)]
struct EvalArgs {
    /// A `wksp train-policy` run directory.
    policy: PathBuf,
    /// Task to roll out in.
    #[arg(long, value_parser = task_names(), default_value = "point-goal")]
    task: String,
    /// PointGoal: episode length L (as in the training demos).
    #[arg(long, default_value_t = 32)]
    horizon: usize,
    /// CubeDrop: cubes to put in the bowl (as in the training demos).
    #[arg(long)]
    target: Option<usize>,
    /// Franka tasks: episode cap in policy steps.
    #[arg(long)]
    max_steps: Option<usize>,
    /// TOML file with the task's keys, as `wksp collect --config` takes them (flags override it).
    #[arg(long)]
    task_config: Option<PathBuf>,
    /// wksp: the encoder run whose tokens the policy was trained on (default: the one RUN/deployment.json records).
    #[arg(long)]
    encoder: Option<PathBuf>,
    /// Rollouts.
    #[arg(long, default_value_t = 100)]
    episodes: usize,
    /// Seed of the environments and of sampling.
    #[arg(long, default_value_t = 1_000_003)]
    seed: u64,
    /// keyframe: false-positive rate of the labeler in the loop (default: the training labels' rate, from RUN/deployment.json).
    #[arg(long)]
    false_positive_rate: Option<f64>,
    /// keyframe: false-negative rate of the labeler in the loop (default: the training labels' rate).
    #[arg(long)]
    false_negative_rate: Option<f64>,
    /// keyframe: the Keyframe rule's settings, recorded from the training data in RUN/deployment.json (a flag must agree with it): frames never classified.
    #[arg(long)]
    ignore_before: Option<i64>,
    /// keyframe: classify every this many frames.
    #[arg(long)]
    sample_rate: Option<i64>,
    /// keyframe: frames skipped after a keyframe.
    #[arg(long)]
    cooldown: Option<i64>,
    /// keyframe: FIFO capacity.
    #[arg(long)]
    max_events: Option<usize>,
    /// Output directory (episodes.parquet, summary.json).
    #[arg(long)]
    out: PathBuf,
    /// Also write every rollout as an episode of a LeRobot dataset here (the task's frames, the actions taken, the method's memory, `eval.outcome`).
    #[arg(long)]
    record: Option<PathBuf>,
}

#[derive(Args)]
struct BenchArgs {
    /// Sizes: quick (the PointGoal experiment's), image (the quick encoder on whole CubeDrop episodes of 64x64 built-in tokens), paper (the paper's tables; slow on a CPU).
    #[arg(long, value_delimiter = ',', default_value = "quick,paper")]
    presets: Vec<String>,
    /// Timed steps per case (the median is reported).
    #[arg(long, default_value_t = 10)]
    repeats: usize,
    /// Threads for both candle (RAYON_NUM_THREADS) and PyTorch (torch.set_num_threads).
    #[arg(long, default_value_t = 2)]
    threads: usize,
    /// Python with torch, lerobot, diffusers and scipy.
    #[arg(long, default_value = "python3")]
    python: String,
    /// Time candle only.
    #[arg(long)]
    rust_only: bool,
    /// Time the vision path instead: tokenization frames/s and labeling against a 50 ms loopback server.
    #[arg(long)]
    vision: bool,
}

#[derive(Clone, Copy, ValueEnum)]
enum ExperimentName {
    /// Success vs. horizon L for all four methods (paper section 2).
    PointGoal,
    /// Event-time error of the Wksp and Keyframe rules, clean and noisy labels (PointGoal).
    LabelNoise,
    /// CubeDrop with oracle labels at noise 0, 0.05, 0.1, 0.2: event-time error of both rules and salient-set recall.
    ImageLabelNoise,
    /// The four methods on the Franka tasks (the paper's main result): success, failure classes.
    Manipulation,
}

#[derive(Args)]
struct ExperimentArgs {
    /// Which experiment.
    #[arg(value_enum)]
    experiment: ExperimentName,
    /// point-goal: test (seconds), quick (about 15 minutes on 2 cores), paper (L up to 128, 50-400 demos); manipulation: test, quick.
    #[arg(long, default_value = "quick")]
    preset: String,
    /// TOML file with the experiment config's keys laid over its preset or defaults (PointGoalExperimentConfig, LabelNoiseConfig, ImageLabelNoiseConfig, ManipulationExperimentConfig).
    #[arg(long)]
    config: Option<PathBuf>,
    /// point-goal: horizons to run (comma-separated), instead of the preset's.
    #[arg(long, value_delimiter = ',')]
    horizons: Option<Vec<usize>>,
    /// point-goal: threads running horizons side by side.
    #[arg(long)]
    jobs: Option<usize>,
    /// manipulation: tasks to run (comma-separated), instead of the preset's.
    #[arg(long, value_delimiter = ',')]
    tasks: Option<Vec<String>>,
    /// manipulation: the backbone that tokenizes the camera, as for `wksp tokenize` (`builtin`, `dinov2:DIR`, `dinov3:DIR`).
    #[arg(long)]
    backbone: Option<String>,
    /// image-label-noise: CubeDrop demonstrations to label.
    #[arg(long, default_value_t = 20)]
    episodes: usize,
    /// image-label-noise: timely workers.
    #[arg(long, default_value_t = 2)]
    workers: usize,
    /// Output directory; a rerun into it resumes.
    #[arg(long)]
    out: PathBuf,
}

/// A config from an optional TOML file with the CLI flags that were given laid over it.
fn merged<T: DeserializeOwned>(file: Option<&Path>, overrides: Vec<(&str, Option<toml::Value>)>) -> Result<T> {
    merged_over(toml::Table::new(), file, overrides)
}

/// The keys `keys` takes from the labeling parameters of the Franka task `preset`, as a base
/// table for [`merged_over`]; empty without a preset.
fn labeling_preset(preset: Option<&str>, keys: impl Fn(&wksp::operators::tasks::manipulation::Labeling) -> toml::Table) -> Result<toml::Table> {
    let Some(task) = preset else { return Ok(toml::Table::new()) };
    let labeling = wksp::operators::tasks::builtin_labeling(task)
        .with_context(|| format!("--preset {task}: no labeling parameters for it (cube-drop, drawer-recall, balance-bar, half-and-half)"))?;
    Ok(keys(&labeling))
}

/// As [`merged`], over a base table (a preset): the file's keys replace the base's, table by
/// table.
fn merged_over<T: DeserializeOwned>(mut table: toml::Table, file: Option<&Path>, overrides: Vec<(&str, Option<toml::Value>)>) -> Result<T> {
    if let Some(path) = file {
        let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        let from_file = text.parse::<toml::Table>().with_context(|| format!("parsing {}", path.display()))?;
        overlay(&mut table, from_file);
    }
    for (key, value) in overrides {
        if let Some(v) = value {
            // `a.b` sets key b of table a.
            let mut at = &mut table;
            let mut parts: Vec<&str> = key.split('.').collect();
            let last = parts.pop().unwrap_or(key);
            for part in parts {
                let entry = at.entry(part.to_string()).or_insert_with(|| toml::Value::Table(toml::Table::new()));
                let toml::Value::Table(inner) = entry else { bail!("'{part}' is not a table in the configuration") };
                at = inner;
            }
            at.insert(last.to_string(), v);
        }
    }
    let origin = file.map_or_else(|| "command-line flags".to_string(), |p| p.display().to_string());
    // One line: toml puts the key path on a second line.
    T::deserialize(toml::Value::Table(table)).map_err(|e| anyhow::anyhow!("{origin}: {}", e.to_string().trim().replace('\n', " ")))
}

fn overlay(base: &mut toml::Table, top: toml::Table) {
    for (k, v) in top {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(t)) => overlay(b, t),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

fn int<T: TryInto<i64>>(v: Option<T>) -> Option<toml::Value> {
    v.and_then(|v| v.try_into().ok()).map(toml::Value::Integer)
}
fn float(v: Option<f64>) -> Option<toml::Value> {
    v.map(toml::Value::Float)
}
fn text(v: Option<&str>) -> Option<toml::Value> {
    v.map(|s| toml::Value::String(s.to_string()))
}

fn progress_bar(label: &str) -> (ProgressBar, Progress) {
    let bar = ProgressBar::new(0);
    bar.set_style(
        ProgressStyle::with_template("{prefix:>10} [{bar:30}] {pos}/{len} episodes {elapsed}")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    bar.set_prefix(label.to_string());
    let b = bar.clone();
    (
        bar,
        Arc::new(move |done, total| {
            b.set_length(total as u64);
            b.set_position(done as u64);
        }),
    )
}

fn run_with_progress(label: &str, config: &PipelineConfig, dataflow: &DataflowArgs) -> Result<RunSummary> {
    let (bar, progress) = progress_bar(label);
    let summary = run_pipeline(config, dataflow.timely()?, dataflow.writer(), Some(progress));
    bar.finish_and_clear();
    let summary = summary?;
    if summary.up_to_date {
        println!("{}: up to date (same pipeline and input); nothing to do", summary.output.display());
    } else if let Some(info) = &summary.info {
        let resumed = if summary.resumed_episodes > 0 { format!(", resumed after {} episodes", summary.resumed_episodes) } else { String::new() };
        println!("{}: wrote {} episodes, {} frames{resumed}", summary.output.display(), info.total_episodes, info.total_frames);
    }
    if let Some((ok, n)) = summary.expert_success.filter(|(_, n)| *n > 0) {
        println!("expert success: {ok}/{n} = {:.1}%", 100.0 * ok as f64 / n as f64);
    }
    Ok(summary)
}

fn collect(args: &CollectArgs) -> Result<()> {
    let config: CollectConfig = merged(
        args.config.as_deref(),
        vec![
            ("task", text(args.task.as_deref())),
            ("horizon", int(args.horizon)),
            ("move_steps", int(args.move_steps)),
            ("target", int(args.target)),
            ("max_steps", int(args.max_steps)),
            ("station.image_size", int(args.image_size)),
            ("station.wrist_camera", args.wrist_camera.then_some(toml::Value::Boolean(true))),
            ("episodes", int(args.episodes)),
            ("seed", int(args.seed)),
        ],
    )
    .or_else(|e| if args.task.is_none() && args.config.is_none() { bail!("--task is required (e.g. --task point-goal): {e}") } else { Err(e) })?;
    let pipeline = PipelineConfig { source: SourceConfig::Collect(config), stages: vec![], output: args.out.clone() };
    let start = std::time::Instant::now();
    let summary = run_with_progress("collect", &pipeline, &args.dataflow)?;
    let wall = start.elapsed().as_secs_f64();
    // The speed figure of the simulator: simulated seconds per wall second, per worker (core).
    if let Some(info) = summary.info.as_ref().filter(|_| !summary.up_to_date && summary.resumed_episodes == 0) {
        let simulated = info.total_frames as f64 / f64::from(info.fps);
        let workers = (args.dataflow.workers * args.dataflow.processes) as f64;
        println!(
            "speed: {simulated:.1} s simulated in {wall:.1} s wall on {workers} worker(s): {:.1}x real time, {:.1}x per worker",
            simulated / wall,
            simulated / wall / workers
        );
    }
    Ok(())
}

/// The dataset at `dir` and its episode `episode` as one batch.
fn read_episode(dir: &Path, episode: i64) -> Result<(Dataset, arrow::array::RecordBatch)> {
    use arrow::array::AsArray;
    let dataset = Dataset::open(dir)?;
    let batch = dataset
        .read_episodes()
        .find(|b| {
            b.as_ref().map_or(true, |b| b.column_by_name("episode_index").is_some_and(|c| c.as_primitive::<arrow::datatypes::Int64Type>().value(0) == episode))
        })
        .with_context(|| format!("{}: no episode {episode}", dir.display()))??;
    Ok((dataset, batch))
}

fn plot(args: &PlotArgs) -> Result<()> {
    use arrow::array::{Array, AsArray};
    use wksp::pipelines::plot::{EventTimeline, event_timeline};
    let PlotFigure::Events { dir, episode, out } = &args.figure;
    let (dataset, batch) = read_episode(dir, *episode)?;
    let label = batch
        .column_by_name(LABEL_EVENT)
        .and_then(|c| c.as_boolean_opt())
        .with_context(|| format!("{}: no boolean column '{LABEL_EVENT}' (run `wksp label` first)", dir.display()))?;
    let frames = wksp::operators::core::batch::frame_indices(&batch)?;
    let detections: Vec<(i64, bool)> = (0..batch.num_rows()).filter(|&r| label.is_valid(r)).map(|r| (frames[r], label.value(r))).collect();
    let truth =
        batch.column_by_name(PRIVILEGED_EVENT).and_then(|c| c.as_boolean_opt()).map(|t| (0..batch.num_rows()).map(|r| t.is_valid(r) && t.value(r)).collect());
    let events = batch
        .column_by_name(EVENT_INDEX)
        .and_then(|c| c.as_primitive_opt::<arrow::datatypes::Int32Type>())
        .map_or_else(Vec::new, |e| (0..batch.num_rows()).filter(|&r| e.is_valid(r)).map(|r| frames[r]).collect());
    let title = format!(
        "{} episode {episode}: labeler yes (red) / no (grey), truth (green), events (blue)",
        dataset.root().file_name().and_then(|n| n.to_str()).unwrap_or("")
    );
    event_timeline(&title, &EventTimeline { frames: batch.num_rows(), detections: detections.clone(), truth, events: events.clone() }, out)?;
    println!(
        "{}: episode {episode}: {} labeled frames ({} yes), {} events -> {}",
        dir.display(),
        detections.len(),
        detections.iter().filter(|d| d.1).count(),
        events.len(),
        out.display()
    );
    Ok(())
}

fn probe(args: &ProbeArgs) -> Result<()> {
    use wksp::pipelines::probe::{ProbeConfig, probe};
    // Defaults live in `ProbeConfig::default`; a flag replaces one.
    let defaults = ProbeConfig::default();
    let config = ProbeConfig {
        features: args.features.clone().unwrap_or(defaults.features),
        target: args.target.clone().unwrap_or(defaults.target),
        anchor: args.anchor.clone().unwrap_or(defaults.anchor),
        from: args.from.unwrap_or(defaults.from),
        to: args.to.unwrap_or(defaults.to),
        step: args.step.unwrap_or(defaults.step),
        folds: args.folds.unwrap_or(defaults.folds),
        ridge: defaults.ridge,
    };
    let report = probe(&args.dir, &config)?;
    let markdown = report.to_markdown();
    print!("{markdown}");
    if let Some(out) = &args.out {
        std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
        wksp::pipelines::experiments::write_report(out, &report, &markdown)?;
    }
    Ok(())
}

fn render(args: &RenderArgs) -> Result<()> {
    use arrow::array::{Array, AsArray};
    use wksp::operators::core::schema::{EVENT_INDEX, LABEL_EVENT, PRIVILEGED_EVENT};
    use wksp::pipelines::plot::{FilmFrame, filmstrip};
    let (dataset, batch) = read_episode(&args.dir, args.episode)?;
    let images = wksp::operators::core::batch::png_rows(&batch, &args.camera).with_context(|| format!("{} (render needs an image column)", args.dir.display()))?;
    let n = batch.num_rows();
    let flags = |name: &str| batch.column_by_name(name).and_then(|c| c.as_boolean_opt().cloned());
    let event_index = batch.column_by_name(EVENT_INDEX).and_then(|c| c.as_primitive_opt::<arrow::datatypes::Int32Type>().cloned());
    let label = flags(LABEL_EVENT);
    let truth = flags(PRIVILEGED_EVENT);
    // Marks: post-processed events first, else labeler answers, else true event onsets.
    let mark = |t: usize| -> (String, bool) {
        if let Some(e) = &event_index {
            return if e.is_valid(t) { (format!("event {}", e.value(t)), true) } else { (String::new(), false) };
        }
        if let Some(l) = &label {
            return if l.is_valid(t) && l.value(t) { ("yes".into(), true) } else { (String::new(), false) };
        }
        match &truth {
            Some(p) if p.value(t) && (t == 0 || !p.value(t - 1)) => ("event".into(), true),
            _ => (String::new(), false),
        }
    };
    let every = args.every.unwrap_or_else(|| n.div_ceil(32)).max(1);
    let mut frames = Vec::new();
    for (t, png) in images.iter().enumerate().take(n) {
        let (text, highlight) = mark(t);
        if t % every != 0 && !highlight {
            continue;
        }
        let what = format!("{} episode {} frame {t} column {}", args.dir.display(), args.episode, args.camera);
        let png = (*png).with_context(|| format!("{what}: {}", wksp::operators::core::batch::NO_IMAGE_BYTES))?;
        let (rgb, width, height) = wksp::operators::sim::camera::decode_png(png, &what)?;
        frames.push(FilmFrame { frame: t as i64, rgb, width, height, mark: text, highlight });
    }
    let title = format!("{}  episode {}  ({n} frames, every {every}th shown; red: events)", dataset.tasks().first().map_or("", String::as_str), args.episode);
    filmstrip(&title, &frames, args.columns, 128, &args.out)?;
    println!("{}: {} frames of episode {} -> {}", args.dir.display(), frames.len(), args.episode, args.out.display());
    Ok(())
}

/// Runs one stage over a dataset into `out` and prints the output's summary: what every
/// single-stage verb does.
fn run_one_stage(label: &str, input: &Path, stage: StageConfig, out: &Path, dataflow: &DataflowArgs) -> Result<()> {
    let pipeline = PipelineConfig { source: SourceConfig::Dataset { path: input.to_path_buf() }, stages: vec![stage], output: out.to_path_buf() };
    let summary = run_with_progress(label, &pipeline, dataflow)?;
    print_info(&Dataset::open(&summary.output)?, false)
}

fn tokenize(args: &TokenizeArgs) -> Result<()> {
    use wksp::operators::stages::tokenize::TokenizeConfig;
    use wksp::operators::vision::BackboneConfig;
    let mut config: TokenizeConfig = merged(args.config.as_deref(), vec![("camera", text(args.camera.as_deref())), ("batch_size", int(args.batch_size))])?;
    if let Some(b) = &args.backbone {
        config.backbone = BackboneConfig::parse(b)?;
    }
    run_one_stage("tokenize", &args.input, StageConfig::Tokenize(config), &args.out, &args.dataflow)
}

fn label(args: &LabelArgs) -> Result<()> {
    let labeler = match args.labeler {
        Some(LabelerName::OpenAi) => Some("openai"),
        Some(LabelerName::Oracle) => Some("oracle"),
        None if args.config.is_none() => Some("oracle"),
        None => None,
    };
    let vlm = args.vlm.overrides("");
    let mut overrides = vec![("labeler", text(labeler)), ("sample_rate", int(args.sample_rate))];
    if labeler == Some("openai") {
        if args.false_positive_rate.is_some() || args.false_negative_rate.is_some() || args.seed.is_some() {
            bail!("--false-positive-rate, --false-negative-rate and --seed are oracle flags; --labeler openai asks a server");
        }
        overrides.extend(vlm.iter().map(|(k, v)| (k.as_str(), v.clone())));
    } else {
        if args.vlm.given() {
            bail!("--endpoint, --model, --prompts, --max-in-flight, --cache-dir and --api-key-env need --labeler openai");
        }
        overrides.extend([
            ("false_positive_rate", float(args.false_positive_rate)),
            ("false_negative_rate", float(args.false_negative_rate)),
            ("seed", int(args.seed)),
        ]);
    }
    let base = labeling_preset(args.preset.as_deref(), |l| toml::toml! { sample_rate = (l.sample_rate as i64) })?;
    let config: LabelConfig = merged_over(base, args.config.as_deref(), overrides)?;
    run_one_stage("label", &args.input, StageConfig::Label(config), &args.out, &args.dataflow)
}

fn point(args: &PointArgs) -> Result<()> {
    let kind = args.pointer.map(|p| match p {
        PointerName::Oracle => "oracle",
        PointerName::OpenAi => "openai",
    });
    let vlm = args.vlm.overrides("pointer.");
    let mut overrides =
        vec![("pointer.kind", text(kind.or_else(|| args.config.is_none().then_some("oracle")))), ("tracking_interval", int(args.tracking_interval))];
    if kind == Some("openai") {
        overrides.push(("pointer.format", text(args.format.as_deref())));
        overrides.extend(vlm.iter().map(|(k, v)| (k.as_str(), v.clone())));
    } else {
        overrides.extend([("pointer.jitter_px", float(args.jitter_px)), ("pointer.drop_rate", float(args.drop_rate)), ("pointer.seed", int(args.seed))]);
    }
    let base = labeling_preset(args.preset.as_deref(), |l| toml::toml! { tracking_interval = (l.tracking_interval) })?;
    let config: wksp::operators::stages::label::PointConfig = merged_over(base, args.config.as_deref(), overrides)?;
    run_one_stage("point", &args.input, StageConfig::Point(config), &args.out, &args.dataflow)
}

fn events(args: &EventsArgs) -> Result<()> {
    let rule = args.rule.map(|r| match r {
        RuleName::Wksp => "wksp",
        RuleName::Keyframe => "keyframe",
    });
    let rule_name = rule.unwrap_or("wksp");
    let wksp_only = [("min_event_separation_steps", args.min_event_separation_steps.is_some())];
    let keyframe_only = [("ignore_before", args.ignore_before.is_some()), ("cooldown", args.cooldown.is_some()), ("sample_rate", args.sample_rate.is_some())];
    let misplaced = if rule_name == "wksp" { &keyframe_only[..] } else { &wksp_only[..] };
    if let Some((flag, _)) = misplaced.iter().find(|(_, given)| *given) {
        bail!("--{} does not apply to --rule {rule_name}", flag.replace('_', "-"));
    }
    let base = labeling_preset(args.preset.as_deref(), |l| {
        let rule = if rule_name == "wksp" { EventsConfig::Wksp(l.wksp) } else { EventsConfig::Keyframe(l.keyframe) };
        toml::Table::try_from(rule).unwrap_or_default()
    })?;
    let config: EventsConfig = merged_over(
        base,
        args.config.as_deref(),
        vec![
            ("rule", text(rule).or_else(|| args.config.is_none().then(|| toml::Value::String("wksp".into())))),
            ("min_event_separation_steps", int(args.min_event_separation_steps)),
            ("max_events", int(args.max_events)),
            ("ignore_before", int(args.ignore_before)),
            ("cooldown", int(args.cooldown)),
            ("sample_rate", int(args.sample_rate)),
        ],
    )?;
    run_one_stage("events", &args.input, StageConfig::Events(config), &args.out, &args.dataflow)
}

fn salient(args: &SalientArgs) -> Result<()> {
    let config = merged(args.config.as_deref(), vec![("max_size", int(args.max_size)), ("tracking_interval", int(args.tracking_interval))])?;
    run_one_stage("salient", &args.input, StageConfig::Salient(config), &args.out, &args.dataflow)
}

fn train_encoder(args: &TrainEncoderArgs) -> Result<()> {
    use wksp::operators::learn::encoder::{EncoderTrainingConfig, load_episodes, train_encoder};
    let flags = &args.training;
    let mut more = vec![("input.tokens", text(args.tokens.as_deref())), ("input.supervision", text(args.supervision.as_deref()))];
    let dataset = Dataset::open(&args.input)?;
    // The decoder has a slot per member of the largest salient set the dataset was built for,
    // unless the config file or --slots says otherwise.
    let mut preset = EncoderTrainingConfig::preset(&flags.preset)?;
    if let Some(salient) = wksp::operators::stages::salient::SalientSetsConfig::of_dataset(&dataset) {
        preset.model.slots = salient.max_size;
    }
    more.push(("model.slots", int(args.slots)));
    let mut config: EncoderTrainingConfig = flags.resolve(&preset, more)?;
    let episodes = load_episodes(&dataset, &mut config.input)?;
    let (state, seconds) = with_step_bar("train-encoder", config.max_steps, |progress| train_encoder(&episodes, &config, &flags.out, progress))?;
    let (best, at) = state.best_val.unwrap_or((f64::NAN, 0));
    println!(
        "{}: {} steps on {} episodes in {seconds:.1} s; best validation loss {best:.4} at step {at} (model.safetensors); metrics in metrics.parquet",
        flags.out.display(),
        state.step,
        episodes.len(),
    );
    Ok(())
}

fn encode(args: &EncodeArgs) -> Result<()> {
    let stage = StageConfig::Encode(wksp::operators::stages::encode::EncodeConfig { run: args.run.clone(), seed: args.seed });
    run_one_stage("encode", &args.input, stage, &args.out, &args.dataflow)
}

fn run(args: &RunArgs) -> Result<()> {
    let text = std::fs::read_to_string(&args.pipeline).with_context(|| format!("reading {}", args.pipeline.display()))?;
    let mut config = PipelineConfig::from_toml(&text, &args.pipeline.display().to_string())?;
    if let Some(out) = &args.out {
        config.output = out.clone();
    }
    let summary = run_with_progress("run", &config, &args.dataflow)?;
    if summary.info.is_some() {
        print_info(&Dataset::open(&summary.output)?, false)?;
    }
    Ok(())
}

/// Prints a dataset summary; with `full`, also its features and provenance.
fn print_info(dataset: &Dataset, full: bool) -> Result<()> {
    let mut lines = Vec::new();
    let info = dataset.info();
    let root = dataset.root();
    lines.push(format!("{}: {} episodes, {} frames at {} fps, {} task(s)", root.display(), info.total_episodes, info.total_frames, info.fps, info.total_tasks));
    if full {
        for (i, t) in dataset.tasks().iter().enumerate() {
            lines.push(format!("  task {i}: {t}"));
        }
        lines.push("features:".to_string());
        for (name, f) in &info.features {
            let names = f.names.as_ref().map(|n| format!(" {n:?}")).unwrap_or_default();
            lines.push(format!("  {name:<28} {:<8} {:?}{names}", f.dtype, f.shape));
        }
        lines.push("produced by:".to_string());
        for s in &info.wksp_stages {
            lines.push(format!("  {:<8} {}  {}", s.stage, s.fingerprint, s.config));
        }
    }
    let stats_path = root.join(STATS_PATH);
    let stats: IndexMap<String, FeatureStats> =
        serde_json::from_str(&std::fs::read_to_string(&stats_path).with_context(|| format!("reading {}", stats_path.display()))?)
            .with_context(|| format!("parsing {}", stats_path.display()))?;
    if let Some(s) = stats.get(LABEL_EVENT) {
        let labeled = s.rows();
        lines.push(format!(
            "labels: {labeled} of {} frames labeled ({:.1}% coverage), {:.1}% of them positive",
            info.total_frames,
            100.0 * labeled as f64 / info.total_frames.max(1) as f64,
            100.0 * s.mean.first().copied().unwrap_or(0.0)
        ));
    }
    if let Some(s) = stats.get(EVENT_INDEX) {
        lines.push(format!(
            "events: {} over {} episodes ({:.2} per episode)",
            s.rows(),
            info.total_episodes,
            s.rows() as f64 / info.total_episodes.max(1) as f64
        ));
    }
    if info.features.contains_key(EVENT_MEMORY) && info.features.contains_key(PRIVILEGED_EVENT) {
        lines.push(EventReport::of_dataset(dataset)?.render());
    }
    write_stdout(&(lines.join("\n") + "\n"))
}

/// Writes `text` to stdout; a reader that closed the pipe early (`wksp info D | head`) is not
/// an error.
fn write_stdout(text: &str) -> Result<()> {
    use std::io::Write;
    match std::io::stdout().lock().write_all(text.as_bytes()) {
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => Ok(()),
        other => Ok(other?),
    }
}

fn quickstart(args: &QuickstartArgs) -> Result<()> {
    println!("PointGoal (paper section 2): does each method remember a goal shown once, as the horizon L grows?");
    println!("Collect, label, events, salient sets, workspace encoder, four diffusion policies, closed-loop rollouts (preset quick).\n");
    point_goal_experiment(&ExperimentArgs {
        experiment: ExperimentName::PointGoal,
        preset: "quick".into(),
        config: None,
        horizons: None,
        jobs: None,
        tasks: None,
        backbone: None,
        episodes: 20,
        workers: 2,
        out: args.out.clone(),
    })
}

fn experiment(args: &ExperimentArgs) -> Result<()> {
    use wksp::pipelines::experiments::image_label_noise::{ImageLabelNoiseConfig, run_image_label_noise};
    use wksp::pipelines::experiments::label_noise::{LabelNoiseConfig, run_label_noise};
    let started = std::time::Instant::now();
    let log = |line: &str| println!("[{:>5.0} s] {line}", started.elapsed().as_secs_f64());
    let markdown = match args.experiment {
        ExperimentName::PointGoal => return point_goal_experiment(args),
        ExperimentName::LabelNoise => {
            println!("PointGoal (paper section 2): collect expert demos, label them with a noisy oracle, post-process events with both rules.\n");
            let config: LabelNoiseConfig =
                merged_over(toml::Table::try_from(LabelNoiseConfig::default()).context("defaults as TOML")?, args.config.as_deref(), vec![])?;
            run_label_noise(&config, &args.out, &log)?.to_markdown()
        }
        ExperimentName::Manipulation => {
            use wksp::operators::vision::BackboneConfig;
            use wksp::pipelines::experiments::manipulation::{ManipulationExperimentConfig, run_manipulation_experiment};
            let base = toml::Table::try_from(ManipulationExperimentConfig::preset(&args.preset)?).context("preset as TOML")?;
            let tasks = args.tasks.as_ref().map(|t| toml::Value::Array(t.iter().map(|n| toml::Value::String(n.clone())).collect()));
            let mut config: ManipulationExperimentConfig = merged_over(base, args.config.as_deref(), vec![("tasks", tasks)])?;
            if let Some(b) = &args.backbone {
                config.backbone = BackboneConfig::parse(b)?;
            }
            run_manipulation_experiment(&config, &args.out, &log)?.to_markdown()
        }
        ExperimentName::ImageLabelNoise => {
            let defaults = toml::Table::try_from(ImageLabelNoiseConfig::default()).context("defaults as TOML")?;
            let config: ImageLabelNoiseConfig =
                merged_over(defaults, args.config.as_deref(), vec![("episodes", int(Some(args.episodes))), ("workers", int(Some(args.workers)))])?;
            run_image_label_noise(&config, &args.out, &log)?.to_markdown()
        }
    };
    println!("\n{markdown}");
    println!(
        "Report: {0}/report.md, {0}/report.json; datasets under {0}/ (read them with DuckDB, Polars or pandas; `wksp info DIR` summarizes one).",
        args.out.display()
    );
    Ok(())
}

fn point_goal_experiment(args: &ExperimentArgs) -> Result<()> {
    use wksp::pipelines::experiments::point_goal::{PointGoalExperimentConfig, render_markdown, run_point_goal_experiment};
    let preset = PointGoalExperimentConfig::preset(&args.preset)?;
    let base = toml::Table::try_from(&preset).context("preset as TOML")?;
    let horizons = args.horizons.as_ref().map(|h| toml::Value::Array(h.iter().map(|&l| toml::Value::Integer(l as i64)).collect()));
    let config: PointGoalExperimentConfig = merged_over(base, args.config.as_deref(), vec![("horizons", horizons), ("jobs", int(args.jobs))])?;
    let started = std::time::Instant::now();
    let log = |line: &str| println!("[{:>5.0} s] {line}", started.elapsed().as_secs_f64());
    let report = run_point_goal_experiment(&config, &args.out, &log)?;
    println!("\n{}", render_markdown(&report));
    println!("Report: {0}/report.md, {0}/report.json; plot: {0}/success_vs_horizon.png", args.out.display());
    Ok(())
}

fn method_of(args: &TrainPolicyArgs) -> Result<wksp::operators::learn::policy::Method> {
    use wksp::operators::learn::policy::{Method, MethodParams};
    let params = MethodParams { frames: args.history_frames, stride: args.history_stride, keyframes: args.keyframes };
    Method::from_name(&args.method, &params).map_err(anyhow::Error::msg)
}

fn train_policy(args: &TrainPolicyArgs) -> Result<()> {
    use wksp::operators::learn::policy::train::{PolicyTrainingConfig, load_episodes, train_policy};
    let flags = &args.training;
    let mut config: PolicyTrainingConfig =
        flags.resolve(&PolicyTrainingConfig::preset(&flags.preset, method_of(args)?)?, vec![("image.tokens", text(args.image_features.as_deref()))])?;
    let dataset = Dataset::open(&args.input)?;
    let (episodes, normalizers) = load_episodes(&dataset, &config.method, config.image.as_mut())?;
    let (state, seconds) = with_step_bar("train-policy", config.max_steps, |progress| train_policy(&episodes, &normalizers, &config, &flags.out, progress))?;
    wksp::operators::learn::policy::deployment::DeploymentRecord::of_dataset(&dataset, &config.method).save(&flags.out)?;
    let last = state.metrics.last().map_or(f64::NAN, |m| m.1);
    println!(
        "{}: {} {} steps on {} episodes in {seconds:.1} s; last loss {last:.4}; EMA weights in model.safetensors",
        flags.out.display(),
        config.method.name(),
        state.step,
        episodes.len()
    );
    Ok(())
}

fn eval(args: &EvalArgs) -> Result<()> {
    use wksp::operators::learn::policy::deployment::{DeploymentRecord, KeyframeFlags};
    use wksp::operators::learn::policy::recording::write_recording;
    use wksp::operators::learn::policy::rollout::{Deployment, EvalConfig, evaluate, evaluate_recorded, write_results};
    use wksp::operators::learn::policy::train::TrainedPolicy;
    let policy = TrainedPolicy::load(&args.policy)?;
    let horizon = (args.task == "point-goal").then_some(args.horizon);
    let task_config: wksp::pipelines::TaskConfig = merged(
        args.task_config.as_deref(),
        vec![("task", text(Some(&args.task))), ("horizon", int(horizon)), ("target", int(args.target)), ("max_steps", int(args.max_steps))],
    )?;
    let task = task_config.build()?;
    let record = DeploymentRecord::load(&args.policy)?;
    let encoder = record.encoder(args.encoder.as_deref(), &args.policy)?;
    let deployment = Deployment::for_method(&policy.run.conditioning.method, encoder.as_deref())?;
    let flags = KeyframeFlags { ignore_before: args.ignore_before, sample_rate: args.sample_rate, cooldown: args.cooldown, max_events: args.max_events };
    let trained = record.labeler.clone().unwrap_or_default();
    let config = EvalConfig {
        episodes: args.episodes,
        seed: args.seed,
        labeler: wksp::operators::stages::label::OracleLabelerConfig {
            false_positive_rate: args.false_positive_rate.unwrap_or(trained.false_positive_rate),
            false_negative_rate: args.false_negative_rate.unwrap_or(trained.false_negative_rate),
            sample_rate: trained.sample_rate,
            seed: args.seed,
        },
        keyframe: record.keyframe(flags, &args.policy)?,
    };
    let bar = ProgressBar::new(args.episodes as u64);
    bar.set_style(
        ProgressStyle::with_template("eval [{bar:30}] {pos}/{len} episodes {elapsed}").unwrap_or_else(|_| ProgressStyle::default_bar()).progress_chars("=> "),
    );
    if let Some(dir) = args.record.as_ref().filter(|d| d.join(wksp::operators::dataset::INFO_PATH).exists()) {
        // Before the rollouts, not after them: the writer would refuse it then.
        bail!("{} already holds a dataset; remove it or choose another --record", dir.display());
    }
    let progress = |done, _| bar.set_position(done as u64);
    let (results, summary, recorded) = match &args.record {
        Some(_) => evaluate_recorded(task.as_ref(), &policy, &deployment, &config, progress)?,
        None => evaluate(task.as_ref(), &policy, &deployment, &config, progress).map(|(r, s)| (r, s, Vec::new()))?,
    };
    bar.finish_and_clear();
    write_results(&args.out, &results, &summary)?;
    if let Some(dir) = &args.record {
        let provenance = serde_json::json!({
            "policy": args.policy, "encoder": encoder, "method": policy.run.conditioning.method,
            "task": task.name(), "task_config": task.config_json(), "eval": config,
        });
        let info = write_recording(dir, task.as_ref(), provenance, &recorded)?;
        println!("{}: {} rollouts, {} frames", dir.display(), info.total_episodes, info.total_frames);
    }
    println!(
        "{}: {} success {}/{} = {:.1}% (95% interval {:.1}% to {:.1}%), outcomes {:?}, {:.2} ms per replan; per episode: {}",
        args.policy.display(),
        summary.method,
        summary.successes,
        summary.episodes,
        100.0 * summary.success_rate,
        100.0 * summary.interval[0],
        100.0 * summary.interval[1],
        summary.outcomes,
        summary.mean_replan_ms,
        args.out.join("episodes.parquet").display()
    );
    Ok(())
}

/// The PointGoal experiment (and the quickstart) runs its cells on parallel threads (`jobs`), so
/// each candle op runs on one thread there; the other experiments train one model at a time and
/// keep candle's pool: measured on 2 cores with 2 jobs, a policy step takes 104 ms this way and 158 ms with
/// candle's 2-thread pool spinning against the other job (`examples/policy_step_timing.rs`).
/// `wksp bench --threads N` runs candle's pool on N threads.
fn candle_threads_for(command: &Command) {
    let threads = match command {
        Command::Quickstart(_) | Command::Experiment(ExperimentArgs { experiment: ExperimentName::PointGoal, .. })
            if std::env::var_os("RAYON_NUM_THREADS").is_none() =>
        {
            1
        }
        Command::Bench(a) => a.threads.max(1),
        _ => return,
    };
    // SAFETY: called at the start of `main`, before this process starts any thread, so no
    // other thread can read the environment concurrently.
    #[allow(unsafe_code)]
    unsafe {
        std::env::set_var("RAYON_NUM_THREADS", threads.to_string());
    }
}

/// Keeps freed memory in the heap instead of returning it to the kernel, unless
/// `WKSP_KEEP_FREED_MEMORY=0`. candle allocates a fresh buffer per op, and whole-episode batches
/// make many of them tens of megabytes: glibc would map and unmap each, and the kernel zero
/// every page again (`wksp bench --presets image` with and without it measures the cost).
fn keep_freed_memory() {
    if std::env::var_os("WKSP_KEEP_FREED_MEMORY").is_some_and(|v| v == "0") {
        return;
    }
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets allocator parameters; called at the start of `main`, before
    // any thread exists.
    #[allow(unsafe_code)]
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, i32::MAX);
        libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
    }
}

fn main() {
    keep_freed_memory();
    let cli = Cli::parse();
    candle_threads_for(&cli.command);
    let result = match &cli.command {
        Command::Quickstart(a) => quickstart(a),
        Command::Collect(a) => collect(a),
        Command::Tokenize(a) => tokenize(a),
        Command::Label(a) => label(a),
        Command::Point(a) => point(a),
        Command::Events(a) => events(a),
        Command::Salient(a) => salient(a),
        Command::TrainEncoder(a) => train_encoder(a),
        Command::Encode(a) => encode(a),
        Command::TrainPolicy(a) => train_policy(a),
        Command::Eval(a) => eval(a),
        Command::Experiment(a) => experiment(a),
        Command::Bench(a) if a.vision => bench::vision(a.repeats),
        Command::Bench(a) => bench::bench(&a.presets, a.repeats, a.threads, &a.python, a.rust_only),
        Command::Render(a) => render(a),
        Command::Probe(a) => probe(a),
        Command::Plot(a) => plot(a),
        Command::Info(a) => Dataset::open(&a.dir).map_err(anyhow::Error::from).and_then(|d| print_info(&d, true)),
        Command::Run(a) => run(a),
    };
    if let Err(e) = result {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
