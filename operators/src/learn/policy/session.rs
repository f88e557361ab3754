//! One rollout's deployment state, the same in closed-loop evaluation ([`super::rollout`]) and
//! behind the policy server (`wksp serve`): a [`Controller`] is the trained policy with what
//! its method needs at deployment, loaded once; a [`Session`] is one episode's history, its
//! method's memory (the Wksp encoder's KV cache, the Keyframe FIFO) and its queue of actions.
//!
//! Per control step: [`Controller::observe`] records the step's observation (and, for the
//! methods that need them, the camera frame and the event answer, through [`Sensors`]); when
//! [`Session::needs_replan`], [`Controller::replan`] samples the next chunk of every waiting
//! session in one batch; [`Session::next_action`] gives the action to take. A session's
//! sampling noise comes from (seed, episode, its replan count) alone, so its chunks do not
//! depend on which sessions share its batch (beyond the last bits of batched matmuls).

use std::collections::VecDeque;

use super::History;
use super::memory::{Deployment, KeyframeLoop, RolloutMemory, camera_tokens};
use super::train::TrainedPolicy;
use crate::core::error::{Error, Result};
use crate::models::diffusion_policy::MinMax;
use crate::stages::label::mix;
use crate::tasks::Env;
use crate::tasks::recorder::FrameValue;
use crate::vision::patch::mean_token;
use crate::vision::{Backbone, RgbImage};

/// What a deployed policy may read at a step besides the state: camera frames, and the true
/// answer to the task's event question (what the Keyframe method's in-loop labeler is asked;
/// on a robot, the answer its VLM gave).
pub trait Sensors {
    /// The frame of the camera whose image column is `column`, if there is one.
    fn frame(&self, column: &str) -> Option<RgbImage>;
    /// The event answer, if known.
    fn event(&self) -> Option<bool>;
}

/// A simulated environment's sensors: its cameras, and the true event answer.
pub struct EnvSensors<'e>(pub &'e dyn Env);

impl Sensors for EnvSensors<'_> {
    fn frame(&self, column: &str) -> Option<RgbImage> {
        self.0.frame(column)
    }
    fn event(&self) -> Option<bool> {
        Some(self.0.event())
    }
}

/// A step's sensors captured from an environment (its frames of `cameras` and its event
/// answer), for a caller that observes them later: a chunk observed at once, or timing that
/// leaves the camera's rendering out.
pub struct CapturedSensors {
    frames: Vec<(String, RgbImage)>,
    event: Option<bool>,
}

impl CapturedSensors {
    /// The frames of `cameras` that `env` has, and its event answer, now.
    pub fn capture(env: &dyn Env, cameras: &[String]) -> Self {
        Self { frames: cameras.iter().filter_map(|c| env.frame(c).map(|f| (c.clone(), f))).collect(), event: Some(env.event()) }
    }
}

impl Sensors for CapturedSensors {
    fn frame(&self, column: &str) -> Option<RgbImage> {
        self.frames.iter().find(|(c, _)| c == column).map(|(_, f)| f.clone())
    }
    fn event(&self) -> Option<bool> {
        self.event
    }
}

/// A baseline's image features: the frozen backbone of its tokenize stage, the camera, the
/// training data's token shape, their normalizer, and whether the policy pools the patches
/// (else it observes their mean).
struct ImageFeatures<'a> {
    backbone: Box<dyn Backbone>,
    camera: String,
    shape: [usize; 2],
    norm: &'a MinMax,
    pooled: bool,
}

/// A trained policy ready to act: loaded once, shared by every session.
pub struct Controller<'a> {
    /// The policy.
    pub policy: &'a TrainedPolicy,
    deployment: &'a Deployment,
    keyframe: KeyframeLoop<'a>,
    image: Option<ImageFeatures<'a>>,
    /// Width of the raw state the policy observes.
    pub state_dim: usize,
    /// Who sends the observations, for errors (`task cube-drop`, `the client`).
    source: String,
    /// Whether each session seeds the in-loop labeler with its own seed (a server, whose
    /// clients seed their sessions as `wksp eval` seeds its run) rather than with the
    /// labeler's configured seed (an evaluation).
    labeler_seed_per_session: bool,
    /// Whether a Wksp session extends the encoder's KV cache (else it re-encodes its history).
    encoder_cache: bool,
}

impl<'a> Controller<'a> {
    /// Checks `deployment` against `policy` and loads a baseline's image backbone; `source`
    /// names who will send the observations.
    pub fn new(policy: &'a TrainedPolicy, deployment: &'a Deployment, keyframe: KeyframeLoop<'a>, source: impl Into<String>) -> Result<Self> {
        let conditioning = &policy.run.conditioning;
        if let Some((hidden, _)) = deployment.encoder_shape()
            && hidden != conditioning.token_dim
        {
            return Err(Error::Config(format!("the encoder's tokens are {hidden} wide but the policy was trained on {}-wide tokens", conditioning.token_dim)));
        }
        let image = match &policy.run.training.image {
            None => None,
            Some(features) => {
                let tokenizer = features
                    .tokenizer
                    .as_ref()
                    .ok_or_else(|| Error::Config(format!("the policy's image features ({}) name no tokenize stage in its dataset", features.tokens)))?;
                let norm = policy.run.normalizers.image.as_ref().ok_or_else(|| Error::Internal("image features without their normalizer".into()))?;
                Some(ImageFeatures {
                    backbone: tokenizer.build_backbone()?,
                    camera: tokenizer.camera.clone(),
                    shape: [features.patches, norm.min.len()],
                    norm,
                    pooled: conditioning.image_pooler.is_some(),
                })
            }
        };
        let state_dim = conditioning.obs_dim - image.as_ref().filter(|i| !i.pooled).map_or(0, |i| i.shape[1]);
        Ok(Self { policy, deployment, keyframe, image, state_dim, source: source.into(), labeler_seed_per_session: false, encoder_cache: true })
    }

    /// Seeds each session's in-loop labeler with the session's seed (what a server needs).
    pub fn with_labeler_seed_per_session(mut self) -> Self {
        self.labeler_seed_per_session = true;
        self
    }

    /// Makes every Wksp session re-encode its whole history at each observation instead of
    /// extending the encoder's KV cache: the same tokens (to rounding), for measuring what the
    /// cache saves.
    pub fn without_encoder_cache(mut self) -> Self {
        self.encoder_cache = false;
        self
    }

    /// The camera columns the policy reads (a baseline's image features; a Wksp image
    /// encoder's frames).
    pub fn cameras(&self) -> Vec<String> {
        let mut cameras: Vec<String> = self.image.iter().map(|i| i.camera.clone()).collect();
        if let Some(camera) = self.deployment.camera() {
            cameras.push(camera.to_string());
        }
        if let Some(vlm) = self.keyframe.vlm.filter(|_| matches!(self.deployment, Deployment::Keyframe))
            && !cameras.contains(&vlm.camera)
        {
            cameras.push(vlm.camera.clone());
        }
        cameras
    }

    /// Whether the method reads the event answer (Keyframe's in-loop oracle; a VLM in the
    /// loop reads the frame instead).
    pub fn needs_event(&self) -> bool {
        matches!(self.deployment, Deployment::Keyframe) && self.keyframe.vlm.is_none()
    }

    /// Whether a Wksp session extends the encoder's KV cache (else it re-encodes its history).
    pub fn uses_encoder_cache(&self) -> bool {
        self.encoder_cache
    }

    /// The steps on which a Keyframe policy's labeler answers: every this many.
    pub fn event_every(&self) -> usize {
        self.keyframe.sample_rate()
    }

    /// A fresh session for episode `episode` of a run seeded with `seed`.
    pub fn session(&self, seed: u64, episode: i64) -> Result<Session<'a>> {
        let labeler_seed = if self.labeler_seed_per_session { seed } else { self.keyframe.labeler.seed };
        Ok(Session {
            seed,
            episode,
            history: History::default(),
            memory: self.deployment.start(self.keyframe, labeler_seed, &self.policy.run.normalizers, (seed, episode), self.encoder_cache)?,
            queue: VecDeque::new(),
            replans: 0,
        })
    }

    /// Records step `t` of `session`: `raw` is the state (not normalized), `sensors` what else
    /// the method reads.
    pub fn observe(&self, session: &mut Session, sensors: &dyn Sensors, t: usize, raw: &[f32]) -> Result<()> {
        self.observe_chunk(session, &[sensors], t, &[raw])
    }

    /// Records the steps `t0..t0 + raws.len()` of `session` at once (`sensors[i]` and `raws[i]`
    /// of step `t0 + i`): each frame batch goes through the backbone, and the Wksp encoder, in
    /// one call. The history is the one [`Controller::observe`] step by step would give (to
    /// the rounding of batched arithmetic); a chunk refused leaves the session as it was.
    pub fn observe_chunk(&self, session: &mut Session, sensors: &[&dyn Sensors], t0: usize, raws: &[&[f32]]) -> Result<()> {
        if raws.is_empty() {
            return Err(Error::Internal("observe_chunk: an empty chunk".into()));
        }
        if sensors.len() != raws.len() {
            return Err(Error::Internal(format!("observe_chunk: {} sensors for {} observations", sensors.len(), raws.len())));
        }
        if t0 != session.history.len() {
            return Err(Error::Config(format!("{}: step {t0} observed, but the session is at step {}", self.source, session.history.len())));
        }
        for (i, raw) in raws.iter().enumerate() {
            let t = t0 + i;
            if raw.len() != self.state_dim {
                return Err(Error::Config(format!(
                    "{}: its observations are {} wide, but the policy observes {} (was it trained on another task?)",
                    self.source,
                    raw.len(),
                    self.state_dim
                )));
            }
            if raw.iter().any(|v| !v.is_finite()) {
                return Err(Error::Config(format!("{}: step {t}: the state is not finite", self.source)));
            }
        }
        let mut rows: Vec<Vec<f32>> = raws.iter().map(|raw| self.policy.run.normalizers.obs.normalize(raw)).collect();
        let mut patches = Vec::new();
        if let Some(image) = &self.image {
            let tokens = camera_tokens(sensors, image.backbone.as_ref(), &image.camera, image.shape)?;
            let values = tokens.flatten_all().and_then(|t| t.to_vec1::<f32>()).map_err(|e| Error::Internal(format!("rollout: {e}")))?;
            for (obs, frame) in rows.iter_mut().zip(values.chunks(image.shape[0] * image.shape[1])) {
                if image.pooled {
                    patches.push(image.norm.normalize(frame));
                } else {
                    obs.extend(image.norm.normalize(&mean_token(frame, image.shape[1])));
                }
            }
        }
        let history = &mut session.history;
        history.obs.extend(rows);
        history.patches.extend(patches);
        // A chunk the memory refuses (no frame) leaves the session as it was.
        session.memory.observe_chunk(sensors, t0, raws, history).inspect_err(|_| {
            history.obs.truncate(t0);
            history.patches.truncate(t0);
            history.memory.truncate(t0);
            history.tokens.truncate(t0);
        })
    }

    /// Samples the next chunk of every session in `sessions` (each of which needs one) in one
    /// batch, and queues its first `action_horizon` actions from the current step on.
    pub fn replan(&self, sessions: &mut [&mut Session]) -> Result<()> {
        if sessions.is_empty() {
            return Ok(());
        }
        let mut cond = Vec::with_capacity(sessions.len() * self.policy.run.conditioning.cond_dim());
        for s in sessions.iter() {
            self.condition(s, &mut cond)?;
        }
        let seeds: Vec<u64> = sessions.iter().map(|s| s.noise_seed()).collect();
        let chunks = self.policy.act_rows(&cond, &seeds)?;
        for (s, chunk) in sessions.iter_mut().zip(chunks) {
            s.accept(chunk, self);
        }
        Ok(())
    }

    /// The condition row of `session` at its current step (for a caller that batches itself).
    pub fn condition(&self, session: &Session, out: &mut Vec<f32>) -> Result<()> {
        let t = session.history.len().checked_sub(1).ok_or_else(|| Error::Internal("replan before the first observation".into()))?;
        self.policy.condition(&session.history, t, out)
    }
}

/// One episode at deployment; see the module docs.
pub struct Session<'a> {
    seed: u64,
    episode: i64,
    history: History,
    memory: Box<dyn RolloutMemory + 'a>,
    queue: VecDeque<Vec<f32>>,
    replans: usize,
}

impl Session<'_> {
    /// Whether the action queue is used up, so that the current step needs a new chunk.
    pub fn needs_replan(&self) -> bool {
        self.queue.is_empty()
    }
    /// Chunks sampled so far.
    pub fn replans(&self) -> usize {
        self.replans
    }
    /// Steps observed so far.
    pub fn steps(&self) -> usize {
        self.history.len()
    }
    /// What the session has observed, as the policy's condition reads it.
    pub fn history(&self) -> &History {
        &self.history
    }
    /// The seed of the next chunk's noise: (seed, episode, replan count) alone.
    pub fn noise_seed(&self) -> u64 {
        mix(mix(self.seed, self.episode as u64, 5), self.replans as u64, 6)
    }
    /// Queues a sampled chunk (denormalized, `pred_horizon` rows): the actions from the current
    /// step on, `action_horizon` of them.
    pub fn accept(&mut self, chunk: Vec<Vec<f32>>, controller: &Controller) {
        let pc = &controller.policy.run.training.policy;
        self.queue.extend(chunk.into_iter().skip(pc.obs_horizon - 1).take(pc.action_horizon));
        self.replans += 1;
    }
    /// The action to take now.
    pub fn next_action(&mut self) -> Result<Vec<f32>> {
        self.queue.pop_front().ok_or_else(|| Error::Internal("no action queued: replan first".into()))
    }
    /// This step's values of the method's recorded columns.
    pub fn recorded(&self) -> Result<Vec<FrameValue>> {
        self.memory.recorded()
    }
}
