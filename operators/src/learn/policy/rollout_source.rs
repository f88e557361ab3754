//! Rollouts as a dataflow source (`wksp eval --record DIR --workers N`): closed-loop episodes
//! of a trained policy enter a timely dataflow like collected demonstrations do, and the same
//! dataset writer takes them.
//!
//! Work is spread by wave, not by episode: wave k (episodes `k·wave .. (k+1)·wave`, see
//! [`super::rollout::waves`]) is rolled out by worker k mod W, with every episode of the wave
//! replanned in one batch. A wave is therefore the same batch whatever the worker count, and the
//! recorded dataset is the same bytes for any W.
//!
//! # Schema
//! Out: [`super::recording::recording_schema`] (the task's frames, the method's columns and
//! `eval.outcome`), one batch per episode; or, when not recording, no frames at all (only the
//! episodes' ends), which still spreads the rollouts over the workers.
//!
//! # State
//! Each finished episode's [`EpisodeResult`] (outcome, steps, replans, replan time), kept for
//! [`RolloutSource::results`]: the results of this process's workers.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};

use arrow::datatypes::{Schema, SchemaRef};

use super::memory::{Deployment, InLoopVlm, KeyframeLoop};
use super::recording;
use super::rollout::{EpisodeResult, EvalConfig, run_wave, waves};
use super::session::Controller;
use super::train::TrainedPolicy;
use crate::core::dataflow::{FrameSource, SourceItem};
use crate::core::error::{Error, Result};
use crate::tasks::Task;

/// Called with (episodes finished, episodes in all) as waves end, from any worker.
pub type RolloutProgress = Arc<dyn Fn(usize, usize) + Send + Sync>;

/// The rollouts of `config` (see the module docs).
pub struct RolloutSource {
    task: Arc<dyn Task>,
    policy: Arc<TrainedPolicy>,
    deployment: Arc<Deployment>,
    config: EvalConfig,
    /// Keyframe: the VLM in the loop that `config.vlm` names.
    vlm: Option<InLoopVlm>,
    /// The recorded frames' schema before `eval.outcome`; None when not recording.
    step_schema: Option<SchemaRef>,
    /// What flows: the recording's schema, or none.
    schema: SchemaRef,
    results: Mutex<BTreeMap<i64, EpisodeResult>>,
    finished: AtomicUsize,
    /// The largest count shown so far (workers report out of order).
    shown: AtomicUsize,
    progress: Option<RolloutProgress>,
}

impl RolloutSource {
    /// Rollouts of `policy` (deployed with `deployment`) on `task` as `config` says; `record`
    /// makes them carry their frames.
    pub fn new(task: Arc<dyn Task>, policy: Arc<TrainedPolicy>, deployment: Arc<Deployment>, config: EvalConfig, record: bool) -> Result<Self> {
        waves(&config)?;
        let (method, encoder) = (&policy.run.conditioning.method, deployment.encoder_shape());
        let (step_schema, schema) = match record {
            true => (Some(recording::step_schema(task.as_ref(), method, encoder)?), recording::recording_schema(task.as_ref(), method, encoder)?),
            // Nothing flows but the episodes' ends.
            false => (None, Arc::new(Schema::empty())),
        };
        Ok(Self {
            task,
            policy,
            deployment,
            vlm: config.vlm.as_ref().map(InLoopVlm::new).transpose()?,
            config,
            step_schema,
            schema,
            results: Mutex::new(BTreeMap::new()),
            finished: AtomicUsize::new(0),
            shown: AtomicUsize::new(0),
            progress: None,
        })
    }

    /// Reports progress to `progress`.
    pub fn with_progress(mut self, progress: RolloutProgress) -> Self {
        self.progress = Some(progress);
        self
    }

    /// The results of the episodes this process's workers finished, in episode order.
    pub fn results(&self) -> Result<Vec<EpisodeResult>> {
        Ok(self.results.lock().map_err(|_| Error::Internal("rollout results poisoned".into()))?.values().cloned().collect())
    }
}

impl FrameSource for RolloutSource {
    fn schema(&self) -> SchemaRef {
        self.schema.clone()
    }

    fn items(&self, worker: usize, peers: usize) -> Result<Box<dyn Iterator<Item = Result<SourceItem>> + '_>> {
        let keyframe = KeyframeLoop { labeler: &self.config.labeler, rule: &self.config.keyframe, vlm: self.vlm.as_ref() };
        let controller = Controller::new(&self.policy, &self.deployment, keyframe, format!("task {}", self.task.name()))?;
        let mine: Vec<_> = waves(&self.config)?.into_iter().skip(worker).step_by(peers.max(1)).collect();
        Ok(Box::new(mine.into_iter().flat_map(move |wave| {
            let items = run_wave(&controller, self.task.as_ref(), &self.config, wave, self.step_schema.as_ref(), &mut |_| {}).and_then(|rollouts| {
                let mut items = Vec::with_capacity(2 * rollouts.len());
                let mut results = self.results.lock().map_err(|_| Error::Internal("rollout results poisoned".into()))?;
                for (result, frames) in rollouts {
                    let episode = result.episode;
                    results.insert(episode, result);
                    items.extend(frames.map(SourceItem::Frames));
                    items.push(SourceItem::EndEpisode(episode));
                }
                Ok(items)
            });
            match items {
                Ok(items) => {
                    let episodes = items.iter().filter(|i| matches!(i, SourceItem::EndEpisode(_))).count();
                    let finished = self.finished.fetch_add(episodes, Ordering::Relaxed) + episodes;
                    if let Some(progress) = &self.progress
                        && self.shown.fetch_max(finished, Ordering::Relaxed) < finished
                    {
                        progress(finished, self.config.episodes);
                    }
                    items.into_iter().map(Ok).collect::<Vec<_>>()
                }
                Err(e) => vec![Err(e)],
            }
        })))
    }
}
