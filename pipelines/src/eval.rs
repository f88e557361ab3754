//! `wksp eval`: roll a trained policy out in closed loop on a task, with what its run recorded
//! for deployment (`RUN/deployment.json`: the Keyframe rule, its labeler, the encoder run), and
//! write the results (`OUT/episodes.parquet`, `OUT/summary.json`) and, when asked, every rollout
//! as an episode of a LeRobot dataset (see [`wksp_operators::learn::policy::recording`]).

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use arrow::array::RecordBatch;
use wksp_operators::core::dataflow::{self, EpisodeSink, FrameSource, RunOptions};

use wksp_operators::dataset::DatasetInfo;
use wksp_operators::learn::policy::deployment::{DeploymentRecord, KeyframeFlags};
use wksp_operators::learn::policy::recording::{RecordingWriter, outcome_of};
use wksp_operators::learn::policy::rollout::{Deployment, EvalConfig, EvalSummary, summarize, write_results};
use wksp_operators::learn::policy::rollout_source::{RolloutProgress, RolloutSource};
use wksp_operators::learn::policy::train::TrainedPolicy;
use wksp_operators::stages::events::KeyframeConfig;
use wksp_operators::stages::label::OracleLabelerConfig;
use wksp_operators::stages::label::openai::{ClientConfig, OpenAiLabelerConfig};
use wksp_operators::tasks::TaskConfig;
use wksp_operators::{Error, Result};

/// One evaluation.
#[derive(Debug, Clone)]
pub struct EvalRequest {
    /// A `wksp train-policy` run directory.
    pub policy: PathBuf,
    /// The task to roll out in.
    pub task: TaskConfig,
    /// Wksp: the encoder run (None: the one the run's deployment record names).
    pub encoder: Option<PathBuf>,
    /// Rollouts.
    pub episodes: usize,
    /// Seed of the environments and of sampling.
    pub seed: u64,
    /// Keyframe: the in-loop labeler's error rates (None: the training labels' rates).
    pub false_positive_rate: Option<f64>,
    /// See `false_positive_rate`.
    pub false_negative_rate: Option<f64>,
    /// Keyframe: rule settings, each of which must agree with the recorded rule.
    pub keyframe: KeyframeFlags,
    /// Keyframe on `openai` labels: the server (base URL) of the VLM asked in the loop.
    pub vlm_endpoint: Option<String>,
    /// The environment variable holding that server's API key (None: no key sent).
    pub vlm_api_key_env: Option<String>,
    /// Rollouts alive at once, per worker (a wave is replanned in one batch).
    pub wave: usize,
    /// Worker threads the waves are spread over (the results do not depend on it).
    pub workers: usize,
    /// Where `episodes.parquet` and `summary.json` go.
    pub out: PathBuf,
    /// Also record every rollout as a dataset here.
    pub record: Option<PathBuf>,
    /// Save the first this many rollouts of each outcome (success, memory error, control
    /// error) as captioned MP4s in `out/videos/` (0: none).
    pub videos: usize,
}

/// A trained policy with what its run recorded for deployment: the Wksp encoder, the
/// Keyframe rule and its in-loop labeler (what `wksp eval` and `wksp serve` load).
pub struct LoadedPolicy {
    /// The policy.
    pub policy: TrainedPolicy,
    /// What its method needs besides the policy.
    pub deployment: Deployment,
    /// The encoder run, for a Wksp policy.
    pub encoder: Option<PathBuf>,
    /// Keyframe: the labeler asked in the loop (its seed is each rollout's or session's).
    pub labeler: OracleLabelerConfig,
    /// Keyframe: the rule run on its answers.
    pub keyframe: KeyframeConfig,
    /// Keyframe on `openai` labels: the training labels' VLM settings (model, prompts, sample
    /// rate, camera; the server is the caller's to give, [`LoadedPolicy::in_loop_vlm`]).
    pub vlm: Option<OpenAiLabelerConfig>,
}

impl LoadedPolicy {
    /// The VLM to ask in the loop, at `endpoint`: None for a policy on oracle labels (or none);
    /// an error for a policy on `openai` labels without a server to ask.
    pub fn in_loop_vlm(&self, endpoint: Option<&str>, api_key_env: Option<&str>) -> Result<Option<OpenAiLabelerConfig>> {
        match (&self.vlm, endpoint) {
            (None, _) => Ok(None),
            (Some(vlm), Some(url)) => {
                // The key's variable is never recorded with the labels (credentials are not
                // provenance), so it comes from the caller or not at all.
                let api_key_env = api_key_env.unwrap_or_default().to_string();
                Ok(Some(OpenAiLabelerConfig { client: ClientConfig { endpoints: vec![url.to_string()], api_key_env, ..vlm.client.clone() }, ..vlm.clone() }))
            }
            (Some(vlm), None) => Err(Error::Config(format!(
                "the policy's keyframes came from the VLM {} (labels of `wksp label --labeler openai`): give the server to ask in the loop (--vlm-endpoint URL)",
                vlm.client.model
            ))),
        }
    }

    /// [`Self::in_loop_vlm`] for a verb whose `--vlm-endpoint` is this policy's alone (eval,
    /// serve): an endpoint given for a policy that asks no VLM is refused rather than ignored.
    pub fn own_in_loop_vlm(&self, endpoint: Option<&str>, api_key_env: Option<&str>) -> Result<Option<OpenAiLabelerConfig>> {
        let vlm = self.in_loop_vlm(endpoint, api_key_env)?;
        if vlm.is_none() && endpoint.is_some() {
            return Err(Error::Config("--vlm-endpoint: the policy asks no VLM in the loop (only a Keyframe policy on openai labels does)".into()));
        }
        Ok(vlm)
    }

    /// An error for a policy that asks a VLM in the loop, for `what` (a verb that cannot).
    pub fn refuse_in_loop_vlm(&self, what: &str) -> Result<()> {
        match &self.vlm {
            None => Ok(()),
            Some(vlm) => Err(Error::Config(format!(
                "{what}: the policy's keyframes came from the VLM {}, which {what} does not ask in the loop yet; evaluate it with `wksp eval --vlm-endpoint URL`",
                vlm.client.model
            ))),
        }
    }
}

/// Loads the policy run `dir` for deployment: `encoder` overrides the recorded encoder run,
/// the rates override the in-loop labeler's (default: the training labels' rates), and each
/// Keyframe flag must agree with the recorded rule.
pub fn load_policy(
    dir: &Path,
    encoder: Option<&Path>,
    false_positive_rate: Option<f64>,
    false_negative_rate: Option<f64>,
    keyframe: KeyframeFlags,
    seed: u64,
) -> Result<LoadedPolicy> {
    let policy = TrainedPolicy::load(dir)?;
    let record = DeploymentRecord::load(dir)?;
    let encoder = record.encoder(encoder, dir)?;
    let deployment = Deployment::for_method(&policy.run.conditioning.method, encoder.as_deref())?;
    let trained = record.labeler.clone().unwrap_or_default();
    let labeler = OracleLabelerConfig {
        false_positive_rate: false_positive_rate.unwrap_or(trained.false_positive_rate),
        false_negative_rate: false_negative_rate.unwrap_or(trained.false_negative_rate),
        sample_rate: trained.sample_rate,
        seed,
        burst_frames: trained.burst_frames,
        // The in-loop oracle answers each frame as it comes: a moved segment needs the truth
        // of frames ahead, so only the training labels' flips are reproduced.
        shift_frames: 0.0,
        stretch_frames: 0,
    };
    let keyframe = record.keyframe(keyframe, dir)?;
    Ok(LoadedPolicy { policy, deployment, encoder, labeler, keyframe, vlm: record.vlm })
}

/// Runs `request` as a dataflow on `request.workers` threads (the rollouts of [`RolloutSource`],
/// into the recording's dataset writer when asked); `progress(done, total)` as waves end.
/// Returns the summary and the recorded dataset's info when it was asked for.
pub fn run_eval(request: &EvalRequest, progress: Option<RolloutProgress>) -> Result<(EvalSummary, Option<DatasetInfo>)> {
    if request.workers == 0 {
        return Err(Error::Config("eval: --workers must be at least 1".into()));
    }
    if request.record.is_some() && request.episodes == 0 {
        return Err(Error::Config("no rollouts to record (--episodes 0)".into()));
    }
    let task = request.task.build()?;
    let loaded =
        load_policy(&request.policy, request.encoder.as_deref(), request.false_positive_rate, request.false_negative_rate, request.keyframe, request.seed)?;
    let vlm = loaded.own_in_loop_vlm(request.vlm_endpoint.as_deref(), request.vlm_api_key_env.as_deref())?;
    // Flags that would change nothing are refused rather than ignored.
    if vlm.is_some() && (request.false_positive_rate.is_some() || request.false_negative_rate.is_some()) {
        return Err(Error::Config("--false-positive-rate / --false-negative-rate set the oracle's errors, but this policy asks its VLM in the loop".into()));
    }
    let LoadedPolicy { policy, deployment, encoder, labeler, keyframe, .. } = loaded;
    let config = EvalConfig { episodes: request.episodes, seed: request.seed, labeler, keyframe, vlm, wave: request.wave };
    let method = policy.run.conditioning.method.clone();
    let camera = match request.videos {
        0 => None,
        _ => Some(
            task.schema()
                .fields()
                .iter()
                .find(|f| wksp_operators::core::schema::image_shape(f).is_some())
                .map(|f| f.name().clone())
                .ok_or_else(|| Error::Config(format!("--videos: {} has no camera to film", task.name())))?,
        ),
    };
    let recording = request.record.is_some() || camera.is_some();
    let mut source = RolloutSource::new(task.clone(), Arc::new(policy), Arc::new(deployment), config.clone(), recording)?;
    if let Some(progress) = progress {
        source = source.with_progress(progress);
    }
    let source = Arc::new(source);
    let info = Arc::new(Mutex::new(None));
    let writer = match &request.record {
        None => None,
        Some(dir) => {
            let provenance = serde_json::json!({
                "policy": request.policy, "encoder": encoder, "method": method,
                "task": task.name(), "task_config": task.config_json(), "eval": config,
            });
            // Opened (and locked) before the rollouts, so an existing dataset there is refused
            // before any runs; the writer takes each episode as the dataflow's frontier passes it.
            Some(RecordingWriter::create(dir, task.as_ref(), provenance, source.schema())?)
        }
    };
    let videos = camera.map(|camera| RolloutVideos {
        camera,
        dir: request.out.join("videos"),
        per_outcome: request.videos,
        method: method.name().to_string(),
        fps: task.fps(),
        written: Default::default(),
    });
    let sink: Box<dyn EpisodeSink> = Box::new(RecordingSink { writer, videos, info: info.clone() });
    // A worker hands over a whole wave at once: let each run two waves ahead of the slowest,
    // or the workers would take turns instead of running side by side.
    let options = RunOptions { max_in_flight: (2 * request.wave.max(1) * request.workers) as u64, ..RunOptions::default() };
    dataflow::run(timely::Config::process(request.workers), source.clone(), vec![], || Ok(sink), options)?;
    let results = source.results()?;
    if results.len() != request.episodes {
        return Err(Error::Internal(format!("eval: {} of {} rollouts came back", results.len(), request.episodes)));
    }
    let summary = summarize(method.name(), &results);
    write_results(&request.out, &results, &summary)?;
    let info = info.lock().map_err(|_| Error::Internal("recording info poisoned".into()))?.take();
    Ok((summary, info))
}

/// The first rollouts of each outcome, filmed (`wksp eval --videos N`).
struct RolloutVideos {
    camera: String,
    dir: PathBuf,
    per_outcome: usize,
    method: String,
    fps: u32,
    /// Videos written per outcome.
    written: std::collections::BTreeMap<String, usize>,
}

impl RolloutVideos {
    /// Films `frames` (one recorded rollout, in episode order) if its outcome has fewer than
    /// `per_outcome` videos yet.
    fn offer(&mut self, frames: &RecordBatch) -> Result<()> {
        let outcome = outcome_of(frames)?.to_string();
        let count = self.written.entry(outcome.clone()).or_default();
        if *count >= self.per_outcome {
            return Ok(());
        }
        *count += 1;
        let episode = wksp_operators::core::batch::episode_of(frames)?;
        let out = self.dir.join(format!("{outcome}-episode-{episode:04}.mp4"));
        let title = format!("{} episode {episode}: {outcome}", self.method);
        crate::inspect::write_episode_video(frames, &self.camera, &title, self.fps, &format!("rollout {episode}"), &out).map(|_| ())
    }
}

/// The dataflow's sink: the recording's writer, the rollout videos, or neither.
struct RecordingSink {
    writer: Option<RecordingWriter>,
    videos: Option<RolloutVideos>,
    info: Arc<Mutex<Option<DatasetInfo>>>,
}

impl EpisodeSink for RecordingSink {
    fn episode(&mut self, frames: RecordBatch) -> Result<()> {
        if let Some(videos) = &mut self.videos {
            videos.offer(&frames)?;
        }
        match &mut self.writer {
            Some(writer) => writer.push(&frames),
            None => Ok(()),
        }
    }
    fn finish(self: Box<Self>) -> Result<()> {
        if let Some(writer) = self.writer {
            let info = writer.finish()?;
            *self.info.lock().map_err(|_| Error::Internal("recording info poisoned".into()))? = Some(info);
        }
        Ok(())
    }
}

/// Runs `episodes` rollouts of `task` through the policy server at `server` (`wksp eval
/// --server`), seeded as `wksp eval` seeds them, `wave` at once, and writes the results to
/// `out`: the same outcomes as in-process evaluation of the served policy.
pub fn run_remote_eval(
    server: &str,
    task: &TaskConfig,
    episodes: usize,
    seed: u64,
    wave: usize,
    out: &Path,
    progress: impl FnMut(usize, usize),
) -> Result<EvalSummary> {
    let task = task.build()?;
    let (results, summary) = crate::serve::client::evaluate_remote(server, task.as_ref(), episodes, seed, wave, progress)?;
    write_results(out, &results, &summary)?;
    Ok(summary)
}
