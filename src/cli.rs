//! The `wksp` command line's arguments. Each verb's flags that set configuration keys derive
//! `Serialize` into the TOML table of the keys they set (flags not given are left out), and
//! `wksp_pipelines::resolve` lays that table over the preset or defaults and the `--config`
//! file: one key, one meaning, whether written in a file or as a flag.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand, ValueEnum};
use serde::Serialize;
use wksp::operators::core::cluster::{ClusterAuth, Workers};
use wksp::operators::dataset::WriterOptions;

#[derive(Parser)]
#[command(name = "wksp", version, about = "Workspace models: VLM-distilled memory for robot policies, as Arrow dataflows", propagate_version = true)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand)]
pub enum Command {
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
    /// Correct event answers in place: sets `label.event` and recomputes the later stages (events, point, salient) of the episodes it changes only.
    Relabel(RelabelArgs),
    /// Train the workspace encoder and set decoder on a dataset with salient sets.
    TrainEncoder(TrainEncoderArgs),
    /// Embed every frame with a trained encoder (adds `workspace.token`).
    Encode(EncodeArgs),
    /// Train a diffusion policy for one method (vanilla-dp, history-dp, keyframe, wksp) on a dataset.
    TrainPolicy(TrainPolicyArgs),
    /// Roll a trained policy out in closed loop: success rate with a 95% interval, per-episode Parquet.
    Eval(EvalArgs),
    /// Serve a trained policy over HTTP: one session per episode, replans batched across sessions.
    Serve(ServeArgs),
    /// The paper's latency table for trained policies: the mean time per action chunk (perception of the previous chunk plus the replan), one environment at a time, per method and variant (batched frames, the encoder's KV cache), relative to vanilla-dp.
    Latency(LatencyArgs),
    /// Export a VanillaDP policy on state observations as a LeRobot pretrained_model directory (DiffusionPolicy.from_pretrained loads it).
    ExportPolicy(ExportPolicyArgs),
    /// Run a whole experiment: `point-goal` (success vs. horizon, all methods) or `label-noise` (event rules under noisy labels).
    Experiment(ExperimentArgs),
    /// Time one encoder training step, one policy training step and one replan, in candle and in PyTorch CPU.
    Bench(BenchArgs),
    /// Summarize a dataset: episodes, frames, features, label coverage, events.
    Info(InfoArgs),
    /// Draw one episode's camera frames as a filmstrip PNG, with timesteps and event marks.
    Render(RenderArgs),
    /// Write one episode as a Rerun recording (.rrd): frames with the VLM's points and the salient patches, state, action, labels, events, and an encoder's slot probabilities and token components.
    View(ViewArgs),
    /// Memory probe: how well each feature column tells an episode's hidden variable, by frames
    /// after its first event (held-out ridge classifier, folds by episode).
    Probe(ProbeArgs),
    /// Figures of a dataset: `events` draws an episode's per-frame labels over time with its events marked; `decoder` its decoder slots' firing; `tokens` its workspace tokens' principal components.
    Plot(PlotArgs),
    /// Run a whole pipeline described by a TOML file as one timely dataflow.
    Run(RunArgs),
    /// Bound a VLM response cache: remove the least recently used replies until it holds at most --max-mb.
    CachePrune(CachePruneArgs),
}

/// `wksp relabel`.
#[derive(Args)]
#[command(group = clap::ArgGroup::new("which").required(true).args(["corrections", "episode"]))]
pub struct RelabelArgs {
    /// The dataset, relabeled in place (atomically: a reader sees it before or after).
    pub dir: PathBuf,
    /// Corrections: Parquet or CSV with columns episode_index, frame_index, answer (yes/no or Boolean).
    #[arg(long)]
    pub corrections: Option<PathBuf>,
    /// One correction: the episode...
    #[arg(long, requires_all = ["frame", "answer"], conflicts_with = "corrections")]
    pub episode: Option<i64>,
    /// ...its frame...
    #[arg(long, requires = "episode")]
    pub frame: Option<i64>,
    /// ...and the answer: yes or no.
    #[arg(long, requires = "episode")]
    pub answer: Option<String>,
}

/// Workers and processes of the timely dataflow (timely's own -n/-p/-h options).
#[derive(Args, Clone)]
pub struct DataflowArgs {
    /// Worker threads per process.
    #[arg(short = 'w', long, default_value_t = 1)]
    pub workers: usize,
    /// Number of processes (each runs this same command with its own --process).
    #[arg(short = 'n', long, default_value_t = 1)]
    pub processes: usize,
    /// Index of this process, 0..processes.
    #[arg(short = 'p', long, default_value_t = 0)]
    pub process: usize,
    /// File with one host:port per line, one line per process (default: localhost:2101+i); timely's -h, spelled out so that -h is help.
    /// Processes authenticate with the secret in WKSP_CLUSTER_SECRET; without it only loopback addresses are allowed.
    #[arg(long)]
    pub hostfile: Option<PathBuf>,
    /// Seconds to wait for every other process to connect and prove the cluster secret.
    #[arg(long, default_value_t = 60.0)]
    pub connect_timeout: f64,
    /// Bound on a data file's size, MB (a new file is started once one holds this much).
    #[arg(long, default_value_t = 100.0)]
    pub data_file_mb: f64,
    /// Store camera frames as MP4 videos (LeRobot's `dtype: video`; H.264, yuv420p) instead of PNG bytes in the data files.
    #[arg(long)]
    pub video: bool,
    /// Grow an existing --out made by the same pipeline: with collect, to --episodes (a rerun is then up to date); over a dataset, by the input's episodes the output lacks (an input episode that changed since is refused).
    #[arg(long)]
    pub append: bool,
}

impl DataflowArgs {
    /// The workers and processes, with the cluster's secret from WKSP_CLUSTER_SECRET.
    pub fn workers(&self) -> Result<Workers> {
        if self.workers == 0 || self.processes == 0 {
            bail!("--workers and --processes must be at least 1");
        }
        if !(self.connect_timeout.is_finite() && self.connect_timeout > 0.0 && self.connect_timeout <= 86_400.0) {
            bail!("--connect-timeout must be a number of seconds in (0, 86400], not {}", self.connect_timeout);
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
        let auth = ClusterAuth { connect_timeout: Duration::from_secs_f64(self.connect_timeout), ..ClusterAuth::from_env() };
        Ok(Workers { timely: timely::Config { communication, worker: timely::WorkerConfig::default() }, auth })
    }
    pub fn writer(&self) -> WriterOptions {
        WriterOptions { data_file_bytes: (self.data_file_mb.max(0.0) * 1024.0 * 1024.0) as u64, video: self.video, ..WriterOptions::default() }
    }
}

/// The registry's tasks as the values of `--task`, each with its one-line description.
pub fn task_names() -> clap::builder::PossibleValuesParser {
    use wksp::operators::tasks::TaskConfig;
    clap::builder::PossibleValuesParser::new(TaskConfig::ALL.iter().map(|(name, about)| clap::builder::PossibleValue::new(*name).help(*about)))
}

/// `collect`: the flags are the keys of [`wksp::pipelines::CollectConfig`].
#[derive(Args, Serialize)]
pub struct CollectArgs {
    /// Task to collect.
    #[arg(long, value_parser = task_names())]
    pub task: Option<String>,
    /// PointGoal: episode length L (steps until the goal must be reached).
    #[arg(long)]
    pub horizon: Option<usize>,
    /// PointGoal: steps the expert takes to move to the goal at the end.
    #[arg(long)]
    pub move_steps: Option<usize>,
    /// CubeDrop: cubes to put in the bowl (the paper: 5).
    #[arg(long)]
    pub target: Option<usize>,
    /// Franka tasks: episode cap in policy steps.
    #[arg(long)]
    pub max_steps: Option<usize>,
    #[command(flatten)]
    pub station: StationFlags,
    /// Number of episodes.
    #[arg(long)]
    pub episodes: Option<usize>,
    /// Dataset seed (episode e depends only on the seed and e).
    #[arg(long)]
    pub seed: Option<u64>,
    /// TOML file with the same keys as these flags (task, horizon, episodes, seed, ...); flags override it.
    #[arg(long)]
    #[serde(skip)]
    pub config: Option<PathBuf>,
    /// Output dataset directory.
    #[arg(long, required_unless_present = "stream_to")]
    #[serde(skip)]
    pub out: Option<PathBuf>,
    /// Stream the episodes to a `[source] kind = "stream"` run listening at ADDR (host:port) instead of writing a dataset.
    #[arg(long, value_name = "ADDR", conflicts_with = "out")]
    #[serde(skip)]
    pub stream_to: Option<String>,
    /// --stream-to: send only the episodes e with e mod N = K (K/N), so that N senders share a collection.
    #[arg(long, value_name = "K/N", default_value = "0/1", requires = "stream_to")]
    #[serde(skip)]
    pub shard: String,
    #[command(flatten)]
    #[serde(skip)]
    pub dataflow: DataflowArgs,
}

/// The Franka station's flags (`station.*` keys).
#[derive(Args, Serialize)]
pub struct StationFlags {
    /// Franka tasks: square camera image side in pixels (64 .. 224).
    #[arg(long)]
    pub image_size: Option<usize>,
    /// Franka tasks: also record the wrist camera.
    #[arg(long)]
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub wrist_camera: bool,
}

#[derive(Args)]
pub struct RenderArgs {
    /// Dataset directory (with an image column).
    pub dir: PathBuf,
    /// Episode index.
    #[arg(long, default_value_t = 0)]
    pub episode: i64,
    /// Image column.
    #[arg(long, default_value = "observation.images.global")]
    pub camera: String,
    /// Show every k-th frame (default: about 32 frames in all); event frames are always shown.
    #[arg(long)]
    pub every: Option<usize>,
    /// Frames per row.
    #[arg(long, default_value_t = 8)]
    pub columns: usize,
    /// Write the episode as an MP4 video instead (every frame, scaled 4 times, captioned with its timestep and events; H.264 at the dataset's fps).
    #[arg(long)]
    pub mp4: bool,
    /// Output PNG (MP4 with --mp4).
    #[arg(long)]
    pub out: PathBuf,
}

#[derive(Args)]
pub struct ViewArgs {
    /// Dataset directory (any wksp or LeRobot dataset; a recorded rollout too).
    pub dir: PathBuf,
    /// Episode index.
    #[arg(long, default_value_t = 0)]
    pub episode: i64,
    /// A `wksp train-encoder` run: embed the episode with its encoder (slots seeded 0, as `wksp encode` by default) and draw its decoder's slot probabilities and the tokens' principal components.
    #[arg(long)]
    pub encoder: Option<PathBuf>,
    /// Output Rerun recording (open it with `rerun E.rrd`).
    #[arg(long)]
    pub out: PathBuf,
}

#[derive(Args)]
pub struct PlotArgs {
    #[command(subcommand)]
    pub figure: PlotFigure,
}

#[derive(Subcommand)]
pub enum PlotFigure {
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
    /// One episode's decoder slot existence probabilities per step, the true event onsets and the post-processed events marked (also as OUT.csv).
    Decoder {
        /// A dataset with `workspace.token` (an encoded dataset or a recorded rollout), or any dataset the encoder reads with --encoder.
        dir: PathBuf,
        /// Episode index.
        #[arg(long, default_value_t = 0)]
        episode: i64,
        /// The encoder run (`wksp train-encoder`) whose decoder reads the tokens; the episode is encoded anew with it.
        #[arg(long)]
        encoder: Option<PathBuf>,
        /// Output PNG.
        #[arg(long)]
        out: PathBuf,
    },
    /// One episode's workspace tokens on their first two principal components over time, beside each frame's mean patch token, events marked (also as OUT.csv).
    Tokens {
        /// A dataset with `workspace.token`, or any dataset the encoder reads with --encoder.
        dir: PathBuf,
        /// Episode index.
        #[arg(long, default_value_t = 0)]
        episode: i64,
        /// The encoder run to encode the episode with.
        #[arg(long)]
        encoder: Option<PathBuf>,
        /// A baseline policy run with an image pooler (`--image-pooler`): its pooled view of each frame drawn beside, for contrast.
        #[arg(long)]
        policy: Option<PathBuf>,
        /// Output PNG.
        #[arg(long)]
        out: PathBuf,
    },
    /// The encoder's attention around the salient step: per layer, relative to the mean attention at the same distance, averaged over episodes, the true event shaded (also as OUT.csv).
    Attention {
        /// A dataset with the encoder's observation columns and `event.index` (its salient sets, or the encoded demos).
        dir: PathBuf,
        /// The encoder run (`wksp train-encoder`).
        #[arg(long)]
        encoder: PathBuf,
        /// Episodes to average over (the paper: 10).
        #[arg(long, default_value_t = 10)]
        episodes: usize,
        /// Steps each side of the salient step.
        #[arg(long, default_value_t = 40)]
        window: usize,
        /// Output PNG.
        #[arg(long)]
        out: PathBuf,
    },
    /// The manipulation experiment's figure (success per task and method, grouped bars) from its report.json.
    Manipulation {
        /// The experiment's report.json.
        report: PathBuf,
        /// Output PNG.
        #[arg(long)]
        out: PathBuf,
    },
}

#[derive(Clone, Copy, ValueEnum, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum LabelerName {
    /// Answers from privileged simulator state, with seeded noise.
    Oracle,
    /// A VLM behind an OpenAI-compatible chat-completions server (vLLM, SGLang, Ollama, mistral.rs).
    #[value(name = "openai")]
    OpenAi,
}

/// Flags of a VLM behind an OpenAI-compatible server (labelers and pointers named `openai`):
/// the `client.*` and `prompts.task` keys.
#[derive(Args, Serialize)]
pub struct VlmArgs {
    #[command(flatten)]
    pub client: ClientFlags,
    #[command(flatten)]
    pub prompts: PromptFlags,
}

/// The VLM client's flags.
#[derive(Args, Serialize)]
pub struct ClientFlags {
    /// Base URL of a server, e.g. http://localhost:8000/v1 (repeat for several; requests go round-robin).
    #[arg(long = "endpoint")]
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub endpoints: Vec<String>,
    /// The served model name.
    #[arg(long)]
    pub model: Option<String>,
    /// Requests in flight at once per worker.
    #[arg(long)]
    pub max_in_flight: Option<usize>,
    /// Response cache directory (a rerun pays for nothing twice).
    #[arg(long)]
    pub cache_dir: Option<PathBuf>,
    /// Environment variable holding the API key.
    #[arg(long)]
    pub api_key_env: Option<String>,
}

/// The prompts' flag.
#[derive(Args, Serialize)]
pub struct PromptFlags {
    /// Use a built-in task's prompts (paper appendix C): cube-drop, drawer-recall, balance-bar, half-and-half.
    #[arg(long = "prompts", id = "prompts", value_name = "PROMPTS")]
    pub task: Option<String>,
}

impl VlmArgs {
    /// Whether any of these flags was given.
    pub fn given(&self) -> bool {
        let c = &self.client;
        !c.endpoints.is_empty()
            || c.model.is_some()
            || self.prompts.task.is_some()
            || c.max_in_flight.is_some()
            || c.cache_dir.is_some()
            || c.api_key_env.is_some()
    }
}

#[derive(Clone, Copy, ValueEnum, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum PointerName {
    /// True points from privileged simulator state, with jitter and drops.
    Oracle,
    /// A pointing VLM behind an OpenAI-compatible server (Molmo, Molmo2, Qwen3-VL, a JSON wrapper).
    #[value(name = "openai")]
    OpenAi,
}

/// `point`: `tracking_interval` and the `pointer.*` keys of [`wksp::operators::stages::label::PointConfig`].
#[derive(Args, Serialize)]
pub struct PointArgs {
    /// Input dataset with `event.index` (from `wksp events`) and an image column.
    #[serde(skip)]
    pub input: PathBuf,
    /// The paper's labeling parameters of this Franka task (appendix C, table "Parameters for VLM Prompting"): cube-drop, drawer-recall, balance-bar or half-and-half; --config and the flags override them.
    #[arg(long)]
    #[serde(skip)]
    pub task: Option<String>,
    /// Ask the transient prompt every k frames (0: never).
    #[arg(long)]
    pub tracking_interval: Option<i64>,
    #[command(flatten)]
    pub pointer: PointerFlags,
    /// TOML file with the point stage's keys (tracking_interval, [pointer] kind = "oracle" | "openai", ...); flags override it.
    #[arg(long)]
    #[serde(skip)]
    pub config: Option<PathBuf>,
    /// Output dataset directory.
    #[arg(long)]
    #[serde(skip)]
    pub out: PathBuf,
    #[command(flatten)]
    #[serde(skip)]
    pub dataflow: DataflowArgs,
}

/// The pointer's flags (`pointer.*` keys).
#[derive(Args, Serialize)]
pub struct PointerFlags {
    /// Pointer.
    #[arg(long = "pointer", value_enum, value_name = "POINTER")]
    pub kind: Option<PointerName>,
    /// Oracle: standard deviation of the point jitter, pixels.
    #[arg(long)]
    pub jitter_px: Option<f64>,
    /// Oracle: probability that an answer is dropped.
    #[arg(long)]
    pub drop_rate: Option<f64>,
    /// Oracle: seed of the noise.
    #[arg(long)]
    pub seed: Option<u64>,
    /// openai: how the model writes points (molmo, molmo2, qwen3-vl, json).
    #[arg(long)]
    pub format: Option<String>,
    #[command(flatten)]
    #[serde(flatten)]
    pub vlm: VlmArgs,
}

/// `label`: the keys of [`wksp::pipelines::LabelConfig`].
#[derive(Args, Serialize)]
pub struct LabelArgs {
    /// Input dataset.
    #[serde(skip)]
    pub input: PathBuf,
    /// The paper's labeling parameters of this Franka task (appendix C, table "Parameters for VLM Prompting"): cube-drop, drawer-recall, balance-bar or half-and-half; --config and the flags override them.
    #[arg(long)]
    #[serde(skip)]
    pub task: Option<String>,
    /// Labeler.
    #[arg(long, value_enum)]
    pub labeler: Option<LabelerName>,
    /// Oracle: probability that a true "no" is answered "yes".
    #[arg(long)]
    pub false_positive_rate: Option<f64>,
    /// Oracle: probability that a true "yes" is answered "no".
    #[arg(long)]
    pub false_negative_rate: Option<f64>,
    /// Label every k-th frame (frame_index % k == 0).
    #[arg(long)]
    pub sample_rate: Option<usize>,
    /// Seed of the oracle's noise.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Oracle: frames a wrong answer lasts (1: each frame on its own; more: bursts, as a VLM errs on frames that look alike).
    #[arg(long)]
    pub burst_frames: Option<usize>,
    /// Oracle: standard deviation, in frames, of each true "yes" segment's shift (start and end together), as a VLM sees an event begin early or late.
    #[arg(long)]
    pub shift_frames: Option<f64>,
    /// Oracle: most frames each true "yes" segment's end is stretched by (uniform in 0..=K), as a VLM keeps seeing an event after it ended.
    #[arg(long)]
    pub stretch_frames: Option<usize>,
    #[command(flatten)]
    #[serde(flatten)]
    pub vlm: VlmArgs,
    /// TOML file with the same keys as these flags (labeler, false_positive_rate, ...); flags override it.
    #[arg(long)]
    #[serde(skip)]
    pub config: Option<PathBuf>,
    /// Output dataset directory.
    #[arg(long)]
    #[serde(skip)]
    pub out: PathBuf,
    #[command(flatten)]
    #[serde(skip)]
    pub dataflow: DataflowArgs,
}

/// `tokenize`: the keys of [`wksp::operators::stages::tokenize::TokenizeConfig`].
#[derive(Args, Serialize)]
pub struct TokenizeArgs {
    /// Input dataset with an image column.
    #[serde(skip)]
    pub input: PathBuf,
    /// Backbone: `builtin` (the seeded convolutional patch encoder, no weights), `dinov2:DIR` or `dinov3:DIR` (a Hugging Face model directory: config.json, model.safetensors, preprocessor_config.json).
    #[arg(long)]
    #[serde(skip)]
    pub backbone: Option<String>,
    /// Image column to tokenize.
    #[arg(long)]
    pub camera: Option<String>,
    /// Frames per backbone call.
    #[arg(long)]
    pub batch_size: Option<usize>,
    /// TOML file with the tokenize stage's keys (backbone, camera, batch_size); flags override it.
    #[arg(long)]
    #[serde(skip)]
    pub config: Option<PathBuf>,
    /// Output dataset directory.
    #[arg(long)]
    #[serde(skip)]
    pub out: PathBuf,
    #[command(flatten)]
    #[serde(skip)]
    pub dataflow: DataflowArgs,
}

#[derive(Clone, Copy, ValueEnum, Serialize, PartialEq)]
#[serde(rename_all = "lowercase")]
pub enum RuleName {
    /// Median frame of each run of positives (offline, paper appendix C.2).
    Wksp,
    /// Rising edges with cooldown and a FIFO (causal, the Keyframe baseline).
    Keyframe,
}

/// `events`: the keys of [`wksp::pipelines::EventsConfig`].
#[derive(Args, Serialize)]
pub struct EventsArgs {
    /// Input dataset with `label.event`.
    #[serde(skip)]
    pub input: PathBuf,
    /// The paper's labeling parameters of this Franka task (appendix C, table "Parameters for VLM Prompting"): cube-drop, drawer-recall, balance-bar or half-and-half; --config and the flags override them.
    #[arg(long)]
    #[serde(skip)]
    pub task: Option<String>,
    /// Post-processing rule.
    #[arg(long, value_enum)]
    pub rule: Option<RuleName>,
    /// Wksp: a gap larger than this between positives starts a new event.
    #[arg(long)]
    pub min_event_separation_steps: Option<i64>,
    /// Wksp: keep the first N events; Keyframe: FIFO capacity.
    #[arg(long)]
    pub max_events: Option<usize>,
    /// Wksp: drop segments of fewer positive frames (1, the default: the paper's rule).
    #[arg(long)]
    pub min_segment_positives: Option<usize>,
    /// Wksp: replace each labeled answer by the majority within R labeled frames of it before segments form (0, the default: the paper's rule).
    #[arg(long)]
    pub vote_radius: Option<usize>,
    /// Keyframe: never classify frames before this one.
    #[arg(long)]
    pub ignore_before: Option<i64>,
    /// Keyframe: frames skipped after a keyframe.
    #[arg(long)]
    pub cooldown: Option<i64>,
    /// Keyframe: classify every k-th frame.
    #[arg(long)]
    pub sample_rate: Option<i64>,
    /// TOML file with the same keys as these flags (rule, max_events, ...); flags override it.
    #[arg(long)]
    #[serde(skip)]
    pub config: Option<PathBuf>,
    /// Output dataset directory.
    #[arg(long)]
    #[serde(skip)]
    pub out: PathBuf,
    #[command(flatten)]
    #[serde(skip)]
    pub dataflow: DataflowArgs,
}

/// `salient`: the keys of [`wksp::operators::stages::salient::SalientSetsConfig`].
#[derive(Args, Serialize)]
pub struct SalientArgs {
    /// Input dataset with `event.memory`.
    #[serde(skip)]
    pub input: PathBuf,
    /// m: the most members a salient set may have (the set decoder's slots).
    #[arg(long)]
    pub max_size: Option<usize>,
    /// Add the current observation as a transient token every k frames (0: never).
    #[arg(long)]
    pub tracking_interval: Option<i64>,
    /// TOML file with the same keys as these flags; flags override it.
    #[arg(long)]
    #[serde(skip)]
    pub config: Option<PathBuf>,
    /// Output dataset directory.
    #[arg(long)]
    #[serde(skip)]
    pub out: PathBuf,
    #[command(flatten)]
    #[serde(skip)]
    pub dataflow: DataflowArgs,
}

/// `train-encoder`: the keys of [`wksp::operators::learn::encoder::EncoderTrainingConfig`].
#[derive(Args, Serialize)]
pub struct TrainEncoderArgs {
    /// Input dataset with `salient.step` (from `wksp salient`).
    #[serde(skip)]
    pub input: PathBuf,
    #[command(flatten)]
    #[serde(flatten)]
    pub training: TrainingFlags,
    #[command(flatten)]
    #[serde(rename = "input")]
    pub encoder_input: EncoderInputFlags,
    #[command(flatten)]
    pub model: EncoderModelFlags,
}

/// What the encoder observes and reconstructs (`input.*` keys).
#[derive(Args, Serialize)]
pub struct EncoderInputFlags {
    /// Image tasks: the patch-token column the encoder observes (from `wksp tokenize`, e.g. tokens.global); state tasks observe observation.state.
    #[arg(long)]
    pub tokens: Option<String>,
    /// Image tasks: what the decoder reconstructs of a salient member: patch (its patch token, the paper's method), point (its labeled point) or image (its frame's mean token).
    #[arg(long)]
    pub supervision: Option<String>,
}

/// The encoder model's flags (`model.*` keys).
#[derive(Args, Serialize)]
pub struct EncoderModelFlags {
    /// Decoder slots m (default: the dataset's salient --max-size, from its provenance).
    #[arg(long)]
    pub slots: Option<usize>,
}

/// The flags `train-encoder` and `train-policy` share.
#[derive(Args, Serialize)]
pub struct TrainingFlags {
    /// Starting configuration: test (seconds), quick (the PointGoal experiment's sizes, CPU), paper (the paper's sizes, for a GPU).
    #[arg(long, default_value = "quick")]
    #[serde(skip)]
    pub preset: String,
    /// Training steps.
    #[arg(long)]
    pub max_steps: Option<u64>,
    /// Batch size: episodes (train-encoder) or windows (train-policy).
    #[arg(long)]
    pub batch_size: Option<usize>,
    /// Peak learning rate.
    #[arg(long)]
    pub lr: Option<f64>,
    /// Seed of initialization, batches and noise (and of the encoder's split and slots).
    #[arg(long)]
    pub seed: Option<u64>,
    /// The proprio input (encoder; wksp policies): the first this many components of observation.state (2 for PointGoal, 10 for the Franka pose).
    #[arg(long)]
    pub proprio_dims: Option<usize>,
    /// TOML file with the training config's keys laid over the preset; flags override it.
    #[arg(long)]
    #[serde(skip)]
    pub config: Option<PathBuf>,
    /// Run directory (config.json, model.safetensors, metrics.parquet, last/); an interrupted run there resumes.
    #[arg(long)]
    #[serde(skip)]
    pub out: PathBuf,
}

#[derive(Args)]
pub struct EncodeArgs {
    /// Input dataset with `observation.state`.
    pub input: PathBuf,
    /// A `wksp train-encoder` run directory.
    #[arg(long)]
    pub run: PathBuf,
    /// Seed of the slots z of an encoder with drawn slots (`slot = "noise"`; a learned slot draws none).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output dataset directory.
    #[arg(long)]
    pub out: PathBuf,
    #[command(flatten)]
    pub dataflow: DataflowArgs,
}

#[derive(Args)]
pub struct InfoArgs {
    /// Dataset directory.
    pub dir: PathBuf,
}

/// `probe`: the keys of [`wksp::pipelines::probe::ProbeConfig`].
#[derive(Args, Serialize)]
pub struct ProbeArgs {
    /// Dataset directory.
    #[serde(skip)]
    pub dir: PathBuf,
    /// Feature columns, comma-separated, each probed on its own (float vectors or tensors; default workspace.token); `pooled:RUN` probes what the baseline policy run RUN's image pooler makes of each frame.
    #[arg(long, value_delimiter = ',')]
    pub features: Option<Vec<String>>,
    /// The hidden variable: a scalar column constant within each episode (default privileged.com_offset).
    #[arg(long)]
    pub target: Option<String>,
    /// Offset 0 is this bool column's first true frame (default privileged.event).
    #[arg(long)]
    pub anchor: Option<String>,
    /// First offset, frames (default -20).
    #[arg(long, allow_hyphen_values = true)]
    pub from: Option<i64>,
    /// Last offset, frames (default 100).
    #[arg(long)]
    pub to: Option<i64>,
    /// Offset step, frames (default 10).
    #[arg(long)]
    pub step: Option<usize>,
    /// Folds by episode (default 5).
    #[arg(long)]
    pub folds: Option<usize>,
    /// Write report.md and report.json here.
    #[arg(long)]
    #[serde(skip)]
    pub out: Option<PathBuf>,
}

#[derive(Args)]
pub struct CachePruneArgs {
    /// The cache directory (a labeler's or pointer's `cache_dir`).
    pub dir: PathBuf,
    /// The most the cache may hold afterwards, MB.
    #[arg(long, allow_hyphen_values = true)]
    pub max_mb: f64,
}

#[derive(Args)]
pub struct RunArgs {
    /// Pipeline file (TOML: source, stages, output).
    pub pipeline: PathBuf,
    /// Override the pipeline's output directory.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Keep running: each time the dataset source gains episodes (a commit of `collect --append` or a recorder), process the new ones and append them to the output; Ctrl-C stops after the batch in progress.
    #[arg(long)]
    pub follow: bool,
    /// With --follow: seconds between checks of the input.
    #[arg(long, default_value_t = 0.5)]
    pub poll: f64,
    #[command(flatten)]
    pub dataflow: DataflowArgs,
}

#[derive(Args)]
pub struct QuickstartArgs {
    /// Directory of the experiment (datasets, runs, report.md, success_vs_horizon.png).
    #[arg(long, default_value = "wksp-quickstart")]
    pub out: PathBuf,
}

/// The registry's methods as the values of `--method`, each with its one-line description.
pub fn method_names() -> clap::builder::PossibleValuesParser {
    use wksp::operators::learn::policy::Method;
    clap::builder::PossibleValuesParser::new(Method::ALL.iter().map(|(name, about)| clap::builder::PossibleValue::new(*name).help(*about)))
}

/// `train-policy`: the keys of [`wksp::operators::learn::policy::train::PolicyTrainingConfig`]
/// (the method and its parameters choose the preset).
#[derive(Args, Serialize)]
pub struct TrainPolicyArgs {
    /// Input dataset (`observation.state`, `action`; keyframe: `event.memory` of the Keyframe rule; wksp: `workspace.token`).
    #[serde(skip)]
    pub input: PathBuf,
    /// What the policy is conditioned on.
    #[arg(long, value_parser = method_names())]
    #[serde(skip)]
    pub method: String,
    /// history-dp: observations in context.
    #[arg(long, default_value_t = 8)]
    #[serde(skip)]
    pub history_frames: usize,
    /// history-dp: steps between them.
    #[arg(long, default_value_t = 1)]
    #[serde(skip)]
    pub history_stride: usize,
    /// keyframe: keyframe slots in context.
    #[arg(long, default_value_t = 1)]
    #[serde(skip)]
    pub keyframes: usize,
    #[command(flatten)]
    pub image: ImageFeatureFlags,
    /// Also keep the EMA weights every this many steps (a multiple of the checkpoint interval, 500 at the quick preset) as OUT/snapshots/step-N, a run directory `wksp eval` takes: a learning curve from one run.
    #[arg(long)]
    pub snapshot_every: Option<u64>,
    #[command(flatten)]
    #[serde(flatten)]
    pub training: TrainingFlags,
}

/// The baselines' image features (`image.*` keys).
#[derive(Args, Serialize)]
pub struct ImageFeatureFlags {
    /// Image tasks, the baselines: append each frame's mean patch token from this token column (from `wksp tokenize`, e.g. tokens.global) to its observation; rollouts run the same backbone on the camera.
    #[arg(long = "image-features", value_name = "IMAGE_FEATURES")]
    pub tokens: Option<String>,
    /// With --image-features: pool each frame's patch tokens with a learned attention pooler this many features wide (4 heads), trained with the policy, instead of taking their frozen mean.
    #[arg(long = "image-pooler", value_name = "DIM", requires = "tokens")]
    #[serde(rename = "pooler", serialize_with = "pooler_of_width", skip_serializing_if = "Option::is_none")]
    pub pooler_dim: Option<usize>,
}

/// `--image-pooler DIM` as the `image.pooler` table.
fn pooler_of_width<S: serde::Serializer>(dim: &Option<usize>, s: S) -> Result<S::Ok, S::Error> {
    use wksp::operators::learn::policy::ImagePooler;
    dim.map(|dim| ImagePooler { dim, ..ImagePooler::default() }).serialize(s)
}

#[derive(Args)]
pub struct LatencyArgs {
    /// `wksp train-policy` run directories, one per method (a vanilla-dp run gives the relative column its unit).
    #[arg(required = true)]
    pub policies: Vec<PathBuf>,
    #[command(flatten)]
    pub rollout: RolloutTaskArgs,
    /// Rollouts timed per row.
    #[arg(long, default_value_t = 1)]
    pub episodes: usize,
    /// Seed of the environments and of sampling.
    #[arg(long, default_value_t = 1_000_003)]
    pub seed: u64,
    /// Keyframe's VLM: the reply time of the loopback mock server it is timed against, ms (without --vlm-endpoint).
    #[arg(long, default_value_t = 100)]
    pub vlm_reply_ms: u64,
    /// Keyframe's VLM: a real OpenAI-compatible server to time instead (base URL, e.g. http://localhost:8000/v1).
    #[arg(long, requires = "vlm_model")]
    pub vlm_endpoint: Option<String>,
    /// The served model's name at --vlm-endpoint.
    #[arg(long)]
    pub vlm_model: Option<String>,
    /// The environment variable holding --vlm-endpoint's API key (sent as a bearer token).
    #[arg(long, requires = "vlm_endpoint")]
    pub vlm_api_key_env: Option<String>,
    /// Also write the table as JSON here.
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// The task a policy rolls out in (`eval`, `latency`): the keys of [`wksp::pipelines::TaskConfig`].
#[derive(Args)]
pub struct RolloutTaskArgs {
    /// Task to roll out in.
    #[arg(long, value_parser = task_names(), default_value = "point-goal")]
    pub task: String,
    /// PointGoal: episode length L (as in the training demos).
    #[arg(long, default_value_t = 32)]
    pub horizon: usize,
    /// CubeDrop: cubes to put in the bowl (as in the training demos).
    #[arg(long)]
    pub target: Option<usize>,
    /// Franka tasks: episode cap in policy steps.
    #[arg(long)]
    pub max_steps: Option<usize>,
    /// TOML file with the task's keys, as `wksp collect --config` takes them (flags override it).
    #[arg(long)]
    pub task_config: Option<PathBuf>,
}

#[derive(Args)]
pub struct EvalArgs {
    /// A `wksp train-policy` run directory (not with --server, whose policy it is).
    #[arg(required_unless_present = "server")]
    pub policy: Option<PathBuf>,
    /// Drive the rollouts through a running `wksp serve` at this address (host:port) instead of in process.
    #[arg(long, conflicts_with_all = ["policy", "encoder", "record", "false_positive_rate", "false_negative_rate", "ignore_before", "sample_rate", "cooldown", "max_events"])]
    pub server: Option<String>,
    #[command(flatten)]
    pub rollout: RolloutTaskArgs,
    /// wksp: the encoder run whose tokens the policy was trained on (default: the one RUN/deployment.json records).
    #[arg(long)]
    pub encoder: Option<PathBuf>,
    /// Rollouts.
    #[arg(long, default_value_t = 100)]
    pub episodes: usize,
    /// Rollouts alive at once per worker (episodes run in waves of this many, each replanned in one batch: bounded memory; each rollout's noise is its own).
    #[arg(long, default_value_t = 32)]
    pub wave: usize,
    /// Worker threads the waves are spread over (wave k on worker k mod N: results and the recording do not depend on N).
    #[arg(short = 'w', long, default_value_t = 1, conflicts_with = "server")]
    pub workers: usize,
    /// Seed of the environments and of sampling.
    #[arg(long, default_value_t = 1_000_003)]
    pub seed: u64,
    /// keyframe: false-positive rate of the labeler in the loop (default: the training labels' rate, from RUN/deployment.json).
    #[arg(long)]
    pub false_positive_rate: Option<f64>,
    /// keyframe on `openai` labels: the OpenAI-compatible server (base URL) of the VLM asked in the loop, the training labels' model and prompts (from RUN/deployment.json).
    #[arg(long, conflicts_with = "server")]
    pub vlm_endpoint: Option<String>,
    /// keyframe on `openai` labels: the environment variable holding --vlm-endpoint's API key (sent as a bearer token; not recorded with the labels).
    #[arg(long, requires = "vlm_endpoint")]
    pub vlm_api_key_env: Option<String>,
    /// keyframe: false-negative rate of the labeler in the loop (default: the training labels' rate).
    #[arg(long)]
    pub false_negative_rate: Option<f64>,
    /// keyframe: the Keyframe rule's settings, recorded from the training data in RUN/deployment.json (a flag must agree with it): frames never classified.
    #[arg(long)]
    pub ignore_before: Option<i64>,
    /// keyframe: classify every this many frames.
    #[arg(long)]
    pub sample_rate: Option<i64>,
    /// keyframe: frames skipped after a keyframe.
    #[arg(long)]
    pub cooldown: Option<i64>,
    /// keyframe: FIFO capacity.
    #[arg(long)]
    pub max_events: Option<usize>,
    /// Output directory (episodes.parquet, summary.json).
    #[arg(long)]
    pub out: PathBuf,
    /// Also write every rollout as an episode of a LeRobot dataset here (the task's frames, the actions taken, the method's memory, `eval.outcome`).
    #[arg(long)]
    pub record: Option<PathBuf>,
    /// Save the first N rollouts of each outcome (success, memory-error, control-error) as MP4s in OUT/videos/, captioned with the step, the outcome and the method's events.
    #[arg(long, default_value_t = 0, conflicts_with = "server")]
    pub videos: usize,
}

#[derive(Args)]
pub struct ExportPolicyArgs {
    /// A `wksp train-policy` run directory (method vanilla-dp, state observations).
    pub policy: PathBuf,
    /// The LeRobot directory to write (config.json, model.safetensors, the pre- and post-processors, wksp_reference.safetensors).
    #[arg(long)]
    pub lerobot: PathBuf,
    /// How many leading observation components are LeRobot's observation.state (the rest are observation.environment_state; default: all but the last).
    #[arg(long)]
    pub robot_state_dims: Option<usize>,
}

#[derive(Args)]
pub struct ServeArgs {
    /// A `wksp train-policy` run directory.
    pub policy: PathBuf,
    /// wksp: the encoder run (default: the one RUN/deployment.json records).
    #[arg(long)]
    pub encoder: Option<PathBuf>,
    /// Address to listen on (loopback by default; port 0 picks a free one).
    #[arg(long, default_value = "127.0.0.1:7070")]
    pub listen: String,
    /// Requests handled at once.
    #[arg(long, default_value_t = 16)]
    pub threads: usize,
    /// Sessions idle this many seconds are closed.
    #[arg(long, default_value_t = 300.0)]
    pub idle_timeout: f64,
    /// Sessions open at most.
    #[arg(long, default_value_t = 1024)]
    pub max_sessions: usize,
    /// Milliseconds a replan waits for other sessions' replans to share its batch.
    #[arg(long, default_value_t = 5.0)]
    pub batch_window_ms: f64,
    /// keyframe: false-positive rate of the in-loop labeler (default: the training labels' rate).
    #[arg(long)]
    pub false_positive_rate: Option<f64>,
    /// keyframe: false-negative rate of the in-loop labeler.
    #[arg(long)]
    pub false_negative_rate: Option<f64>,
    /// keyframe on `openai` labels: the OpenAI-compatible server (base URL) of the VLM this server asks about each session's sampled frames.
    #[arg(long, conflicts_with_all = ["false_positive_rate", "false_negative_rate"])]
    pub vlm_endpoint: Option<String>,
    /// The environment variable holding --vlm-endpoint's API key (sent as a bearer token).
    #[arg(long, requires = "vlm_endpoint")]
    pub vlm_api_key_env: Option<String>,
}

#[derive(Args)]
pub struct BenchArgs {
    /// Sizes: quick (the PointGoal experiment's), image (the quick encoder on whole CubeDrop episodes of 64x64 built-in tokens), paper (the paper's tables; slow on a CPU).
    #[arg(long, value_delimiter = ',', default_value = "quick,paper")]
    pub presets: Vec<String>,
    /// Timed steps per case (the median is reported).
    #[arg(long, default_value_t = 10)]
    pub repeats: usize,
    /// Threads for both candle (RAYON_NUM_THREADS) and PyTorch (torch.set_num_threads).
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
    /// Python with torch, lerobot, diffusers and scipy.
    #[arg(long, default_value = "python3")]
    pub python: String,
    /// Time candle only.
    #[arg(long)]
    pub rust_only: bool,
    /// Time the vision path instead: tokenization frames/s and labeling against a 50 ms loopback server.
    #[arg(long)]
    pub vision: bool,
    /// Time the simulator instead: each Franka task's scripted expert on one core for --repeats episodes, against real time, with the camera's share.
    #[arg(long, conflicts_with_all = ["vision", "online", "serve"])]
    pub sim: bool,
    /// Time the online path instead: the PointGoal pipeline over --online-episodes from scratch, grown by 10 with --append, and one frame relabeled, --repeats times (median and fastest).
    #[arg(long)]
    pub online: bool,
    /// Time the data stages' scaling instead: each stage of the CubeDrop image pipeline (collect, tokenize, label, events, point, salient, encode) on 1 and 2 workers over --scaling-episodes demos, --repeats times (medians, speed-up).
    #[arg(long, conflicts_with_all = ["vision", "sim", "online", "serve"])]
    pub scaling: bool,
    /// --scaling: five-cube CubeDrop demos.
    #[arg(long, default_value_t = 8, requires = "scaling")]
    pub scaling_episodes: usize,
    /// --online: episodes of the full run.
    #[arg(long, default_value_t = 1000, requires = "online")]
    pub online_episodes: usize,
    /// Load the policy server instead: this policy run behind `wksp serve` on loopback, N clients rolling out --serve-task.
    #[arg(long)]
    pub serve: Option<PathBuf>,
    /// --serve: the encoder run of a Wksp policy (default: the recorded one).
    #[arg(long, requires = "serve")]
    pub encoder: Option<PathBuf>,
    /// --serve: the task the clients roll out.
    #[arg(long, value_parser = task_names(), default_value = "point-goal", requires = "serve")]
    pub serve_task: String,
    /// --serve: TOML file with the task's keys (PointGoal's horizon, a Franka task's episode cap).
    #[arg(long, requires = "serve")]
    pub serve_task_config: Option<PathBuf>,
    /// --serve: concurrent client counts.
    #[arg(long, value_delimiter = ',', default_value = "1,4,16,64", requires = "serve")]
    pub clients: Vec<usize>,
    /// --serve: episodes each client rolls out.
    #[arg(long, default_value_t = 2, requires = "serve")]
    pub serve_episodes: usize,
}

#[derive(Clone, Copy, PartialEq, ValueEnum)]
pub enum ExperimentName {
    /// Success vs. horizon L for all four methods (paper section 2).
    PointGoal,
    /// Event-time error of the Wksp and Keyframe rules, clean and noisy labels (PointGoal).
    LabelNoise,
    /// CubeDrop with oracle labels at noise 0, 0.05, 0.1, 0.2: event-time error of both rules and salient-set recall.
    ImageLabelNoise,
    /// The four methods on the Franka tasks (the paper's main result): success, failure classes.
    Manipulation,
    /// The encoder supervised by patch, point or image targets (the paper's table), on a manipulation run's cells.
    Supervision,
    /// Wksp and Keyframe success as the oracle's label noise grows, on a manipulation run's cells.
    NoiseSuccess,
    /// Keyframe on oracle and jittered keyframe timings (the paper's aliasing study), on a manipulation run's cells.
    Jitter,
}

#[derive(Args)]
pub struct ExperimentArgs {
    /// Which experiment.
    #[arg(value_enum)]
    pub experiment: ExperimentName,
    /// point-goal: test (seconds), quick (about 15 minutes on 2 cores), paper (L up to 128, 50-400 demos); manipulation, supervision, noise-success, jitter: test, quick.
    #[arg(long, default_value = "quick")]
    pub preset: String,
    /// TOML file with the experiment config's keys laid over its preset or defaults (PointGoalExperimentConfig, LabelNoiseConfig, ImageLabelNoiseConfig, ManipulationExperimentConfig; supervision, noise-success and jitter take the manipulation run's file, whose `methods` and, for noise-success, `label_noise` they replace).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// point-goal: horizons to run (comma-separated), instead of the preset's.
    #[arg(long, value_delimiter = ',')]
    pub horizons: Option<Vec<usize>>,
    /// point-goal: threads running horizons side by side.
    #[arg(long)]
    pub jobs: Option<usize>,
    /// manipulation, supervision, noise-success, jitter: tasks to run (comma-separated), instead of the preset's (or the file's).
    #[arg(long, value_delimiter = ',')]
    pub tasks: Option<Vec<String>>,
    /// manipulation: the backbone that tokenizes the camera, as for `wksp tokenize` (`builtin`, `dinov2:DIR`, `dinov3:DIR`).
    #[arg(long)]
    pub backbone: Option<String>,
    /// supervision: targets to compare (comma-separated: patch, point, image; default all three).
    #[arg(long, value_delimiter = ',')]
    pub targets: Option<Vec<String>>,
    /// noise-success: the oracle's false positive = false negative rates (comma-separated; default 0,0.05,0.1,0.2).
    #[arg(long, value_delimiter = ',')]
    pub noise_rates: Option<Vec<f64>>,
    /// jitter: standard deviations, in frames, of the training event times' jitter under oracle timings (comma-separated; default 0,5,10,20).
    #[arg(long, value_delimiter = ',')]
    pub shift_frames: Option<Vec<f64>>,
    /// noise-success: methods (comma-separated, of wksp, keyframe; default both).
    #[arg(long, value_delimiter = ',')]
    pub methods: Option<Vec<String>>,
    /// manipulation, supervision, noise-success: the Wksp rule's minimum segment, beyond the paper (the config's `wksp_min_segment_positives`; 1, the default: the paper's rule); the Wksp cells (and noise-success's report) are the `-kN` variants.
    #[arg(long)]
    pub min_segment_positives: Option<usize>,
    /// manipulation, supervision, noise-success: the Wksp rule's vote over R labeled neighbours, beyond the paper (`wksp_vote_radius`; 0, the default: none); `-voteR` variants.
    #[arg(long)]
    pub vote_radius: Option<usize>,
    /// image-label-noise: CubeDrop demonstrations to label.
    #[arg(long, default_value_t = 20)]
    pub episodes: usize,
    /// image-label-noise: timely workers.
    #[arg(long, default_value_t = 2)]
    pub workers: usize,
    /// Output directory; a rerun into it resumes.
    #[arg(long)]
    pub out: PathBuf,
}

impl ExperimentArgs {
    /// The flags that set keys of this experiment's config, as a table over it.
    pub fn flags(&self) -> toml::Table {
        let mut table = toml::Table::new();
        let mut set = |key: &str, value: Option<toml::Value>| {
            if let Some(v) = value {
                table.insert(key.to_string(), v);
            }
        };
        match self.experiment {
            ExperimentName::PointGoal => {
                set("horizons", self.horizons.as_ref().map(|h| h.iter().map(|&l| toml::Value::Integer(l as i64)).collect::<Vec<_>>().into()));
                set("jobs", self.jobs.map(|j| toml::Value::Integer(j as i64)));
            }
            ExperimentName::Manipulation | ExperimentName::Supervision | ExperimentName::NoiseSuccess | ExperimentName::Jitter => {
                set("tasks", self.tasks.as_ref().map(|t| t.iter().map(|n| toml::Value::String(n.clone())).collect::<Vec<_>>().into()));
                if self.experiment != ExperimentName::Jitter {
                    set("wksp_min_segment_positives", self.min_segment_positives.map(|k| toml::Value::Integer(k as i64)));
                    set("wksp_vote_radius", self.vote_radius.map(|r| toml::Value::Integer(r as i64)));
                }
            }
            ExperimentName::ImageLabelNoise => {
                set("episodes", Some(toml::Value::Integer(self.episodes as i64)));
                set("workers", Some(toml::Value::Integer(self.workers as i64)));
            }
            ExperimentName::LabelNoise => {}
        }
        table
    }
}

/// `eval`'s task flags: the keys of [`wksp::pipelines::TaskConfig`] (the horizon is PointGoal's).
#[derive(Serialize)]
pub struct EvalTaskFlags<'a> {
    task: &'a str,
    horizon: Option<usize>,
    target: Option<usize>,
    max_steps: Option<usize>,
}

impl RolloutTaskArgs {
    /// The task flags, as a table over `--task-config`.
    pub fn task_flags(&self) -> EvalTaskFlags<'_> {
        EvalTaskFlags { task: &self.task, horizon: (self.task == "point-goal").then_some(self.horizon), target: self.target, max_steps: self.max_steps }
    }
}
