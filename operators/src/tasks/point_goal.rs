//! PointGoal, the memory task of the paper's section 2.
//!
//! A 1D agent starts at `x = 0` and must be at the goal `g ∈ {-1, +1}` after `horizon` (L)
//! steps. The goal is shown in the observation at exactly one salient step `t_s`; at every
//! other step the goal signal is 0. The expert holds `x = 0` and moves to `g` only in the last
//! `move_steps` steps, so when the policy must act nothing in the current observation reveals
//! `g`: only memory of `t_s` does.
//!
//! The paper draws `t_s ~ U(1, L)`; here `t_s ~ U{1, ..., L - move_steps}`, the steps before the
//! expert starts moving, so that acting always needs memory (a goal first shown while the agent
//! is already moving would make the task partly unsolvable for any policy).
//!
//! # Schema
//! | column | type | meaning |
//! |---|---|---|
//! | `observation.state` | f32 x 3 | `[x, phase, goal_signal]`, `phase = t / L`; `[x, phase]` is the proprio part |
//! | `action` | f32 x 1 | absolute target position; the agent moves toward it by at most `max_step` |
//! | `privileged.goal` | f32 | `g` |
//! | `privileged.salient_step` | i64 | `t_s` |
//! | `privileged.event` | bool | `t == t_s`: the event question "is the goal shown?" |
//!
//! Success: `|x_L - g| <= tolerance`. The default tolerance, 0.25 (a quarter of the way from 0
//! to g, one expert step), judges memory: a policy that goes the right way and nearly arrives
//! succeeds; a diffusion policy's last action is off by a few hundredths to about 0.15 after a
//! short CPU training, so a tighter tolerance would mostly measure sampling precision.

use std::collections::HashMap;
use std::sync::Arc;

use arrow::array::{FixedSizeListArray, Float32Array};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::recorder::{FrameRecorder, FrameValue};
use super::{Demonstration, Outcome, Task, TaskSpec, episode_seed};
use crate::core::error::{Error, Result};
use crate::core::schema::{self, ACTION, OBSERVATION_STATE, PRIVILEGED_EVENT};

/// PointGoal's Wksp event rule, defined once: one event per episode; positives closer than 4
/// frames are one run (the experiment, `wksp experiment label-noise` and the README's tour).
pub const WKSP_EVENTS: crate::stages::events::WkspEventsConfig = crate::stages::events::WkspEventsConfig::paper(4, 1);
/// PointGoal's Keyframe rule: every labeled frame classified, a FIFO of one keyframe.
pub const KEYFRAME: crate::stages::events::KeyframeConfig =
    crate::stages::events::KeyframeConfig { ignore_before: 0, sample_rate: 1, cooldown: 1, max_events: 1 };

/// `privileged.goal`: the goal g.
pub const PRIVILEGED_GOAL: &str = "privileged.goal";
/// `privileged.salient_step`: the step t_s at which the goal is shown.
pub const PRIVILEGED_SALIENT_STEP: &str = "privileged.salient_step";

/// PointGoal parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PointGoalConfig {
    /// L: steps per episode; success is judged after the last one.
    pub horizon: usize,
    /// Steps the expert takes to move from 0 to g at the end of the episode.
    pub move_steps: usize,
    /// Largest position change per step.
    pub max_step: f32,
    /// Largest final distance to g that counts as success (see the module docs).
    pub tolerance: f32,
    /// Policy rate, Hz (only timestamps depend on it).
    pub fps: u32,
}

impl Default for PointGoalConfig {
    fn default() -> Self {
        Self { horizon: 32, move_steps: 4, max_step: 0.5, tolerance: 0.25, fps: 20 }
    }
}

/// The PointGoal task.
#[derive(Debug, Clone)]
pub struct PointGoal {
    config: PointGoalConfig,
    schema: SchemaRef,
}

impl PointGoal {
    /// Validates `config`.
    pub fn new(config: PointGoalConfig) -> Result<Self> {
        if config.move_steps == 0 || config.horizon <= config.move_steps {
            return Err(Error::Config(format!("point-goal: horizon ({}) must exceed move_steps ({}) >= 1", config.horizon, config.move_steps)));
        }
        if config.max_step * config.move_steps as f32 + 1e-6 < 1.0 {
            return Err(Error::Config(format!("point-goal: max_step {} x move_steps {} cannot reach the goal", config.max_step, config.move_steps)));
        }
        if !(config.tolerance.is_finite() && config.tolerance > 0.0) || config.fps == 0 {
            return Err(Error::Config("point-goal: tolerance and fps must be positive".into()));
        }
        let mut fields = schema::frame_key_fields();
        fields.push(Field::new(OBSERVATION_STATE, schema::f32_vector(3), false));
        fields.push(Field::new(ACTION, schema::f32_vector(1), false));
        fields.push(Field::new(PRIVILEGED_GOAL, DataType::Float32, false));
        fields.push(Field::new(PRIVILEGED_SALIENT_STEP, DataType::Int64, false));
        fields.push(Field::new(PRIVILEGED_EVENT, DataType::Boolean, false));
        Ok(Self { config, schema: Arc::new(Schema::new(fields)) })
    }

    /// The configuration.
    pub fn config(&self) -> &PointGoalConfig {
        &self.config
    }

    /// A fresh environment for episode seed `seed`.
    pub fn reset(&self, seed: u64) -> PointGoalEnv {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let goal = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
        let salient_step = rng.random_range(1..=self.config.horizon - self.config.move_steps);
        PointGoalEnv { config: self.config.clone(), goal, salient_step, t: 0, x: 0.0 }
    }
}

/// One PointGoal episode in progress.
#[derive(Debug, Clone, PartialEq)]
pub struct PointGoalEnv {
    config: PointGoalConfig,
    goal: f32,
    salient_step: usize,
    t: usize,
    x: f32,
}

impl PointGoalEnv {
    /// `[x, phase, goal_signal]` at the current step.
    pub fn observation(&self) -> [f32; 3] {
        let signal = if self.t == self.salient_step { self.goal } else { 0.0 };
        [self.x, self.t as f32 / self.config.horizon as f32, signal]
    }
    /// The expert's absolute target: 0 until the last `move_steps` steps, then a straight line
    /// to g.
    pub fn expert_action(&self) -> [f32; 1] {
        let start = self.config.horizon - self.config.move_steps;
        if self.t < start { [0.0] } else { [self.goal * (self.t - start + 1) as f32 / self.config.move_steps as f32] }
    }
    /// Moves toward the target by at most `max_step`.
    pub fn step(&mut self, action: &[f32]) {
        let target = action.first().copied().unwrap_or(self.x);
        let delta = (target - self.x).clamp(-self.config.max_step, self.config.max_step);
        self.x += if delta.is_finite() { delta } else { 0.0 };
        self.t += 1;
    }
    /// Current step t.
    pub fn t(&self) -> usize {
        self.t
    }
    /// The goal g.
    pub fn goal(&self) -> f32 {
        self.goal
    }
    /// The salient step t_s.
    pub fn salient_step(&self) -> usize {
        self.salient_step
    }
    /// Whether L steps were taken.
    pub fn done(&self) -> bool {
        self.t >= self.config.horizon
    }
    /// This step's frame after the key columns (`observation.state`, `action`, `privileged.goal`,
    /// `privileged.salient_step`, `privileged.event`), with `action` as the action taken.
    fn values(&self, action: &[f32]) -> Vec<FrameValue> {
        vec![
            FrameValue::Floats(self.observation().to_vec()),
            FrameValue::Floats(action.to_vec()),
            FrameValue::Float(self.goal),
            FrameValue::Int(self.salient_step as i64),
            FrameValue::Bool(self.t == self.salient_step),
        ]
    }
    /// Whether the agent ended within tolerance of g.
    pub fn success(&self) -> bool {
        self.done() && (self.x - self.goal).abs() <= self.config.tolerance
    }
}

impl TaskSpec for PointGoalConfig {
    const NAME: &'static str = "point-goal";
    const ABOUT: &'static str = "The 1D memory task of the paper's section 2: reach the goal shown once at the start.";
    fn build(&self) -> Result<std::sync::Arc<dyn Task>> {
        Ok(std::sync::Arc::new(PointGoal::new(self.clone())?))
    }
}

impl Task for PointGoal {
    fn name(&self) -> &'static str {
        <PointGoalConfig as TaskSpec>::NAME
    }
    fn config_json(&self) -> serde_json::Value {
        serde_json::to_value(&self.config).unwrap_or_default()
    }
    fn schema(&self) -> SchemaRef {
        self.schema.clone()
    }
    fn fps(&self) -> u32 {
        self.config.fps
    }
    fn description(&self) -> String {
        format!("Reach the goal shown once, at step {}.", self.config.horizon)
    }
    fn names(&self) -> HashMap<String, Vec<String>> {
        HashMap::from([(OBSERVATION_STATE.to_string(), vec!["x".into(), "phase".into(), "goal_signal".into()]), (ACTION.to_string(), vec!["target_x".into()])])
    }
    fn demonstrate(&self, seed: u64, episode: i64) -> Result<Demonstration> {
        let mut env = self.reset(episode_seed(seed, episode));
        let mut recorder = FrameRecorder::new(self.schema.clone(), self.config.fps)?;
        while !env.done() {
            let a = env.expert_action();
            recorder.push(env.values(&a))?;
            env.step(&a);
        }
        Ok(Demonstration { frames: recorder.finish(episode)?, success: env.success() })
    }
    fn env(&self, seed: u64) -> Box<dyn super::Env> {
        Box::new(self.reset(seed))
    }
}

impl super::Env for PointGoalEnv {
    fn observation(&self) -> Vec<f32> {
        PointGoalEnv::observation(self).to_vec()
    }
    fn event(&self) -> bool {
        self.t == self.salient_step
    }
    fn step(&mut self, action: &[f32]) {
        PointGoalEnv::step(self, action);
    }
    fn t(&self) -> usize {
        self.t
    }
    fn done(&self) -> bool {
        PointGoalEnv::done(self)
    }
    fn frame_values(&self, action: &[f32]) -> Option<Vec<FrameValue>> {
        Some(self.values(action))
    }
    fn outcome(&self) -> Outcome {
        if self.success() {
            Outcome::Success
        } else if self.x * self.goal <= 0.0 {
            Outcome::MemoryError
        } else {
            Outcome::ControlError
        }
    }
}

/// Row-major values as a `FixedSizeList<Float32, dims>` column.
pub fn f32_rows(values: Vec<f32>, dims: usize) -> Result<FixedSizeListArray> {
    let item = Arc::new(Field::new_list_field(DataType::Float32, true));
    Ok(FixedSizeListArray::try_new(item, dims as i32, Arc::new(Float32Array::from(values)), None)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn expert_succeeds_and_goal_is_shown_once_before_the_move() {
        let task = PointGoal::new(PointGoalConfig { horizon: 8, ..Default::default() }).unwrap();
        for seed in 0..200 {
            let mut env = task.reset(seed);
            let mut shown = Vec::new();
            while !env.done() {
                let obs = env.observation();
                if obs[2] != 0.0 {
                    shown.push((env.t(), obs[2]));
                }
                // Holding still until the move: the current observation never reveals g then.
                if env.t() >= 8 - 4 {
                    assert!(obs[2] == 0.0 || env.t() == env.salient_step());
                }
                let a = env.expert_action();
                env.step(&a);
            }
            assert_eq!(shown, vec![(env.salient_step(), env.goal())]);
            assert!((1..=4).contains(&env.salient_step()));
            assert!(env.success(), "seed {seed}");
        }
    }

    #[test]
    fn a_policy_without_memory_fails_half_the_time() {
        // Always moving to +1 is the best memoryless guess: right for g = +1 only.
        let task = PointGoal::new(PointGoalConfig::default()).unwrap();
        let wins = (0..1000)
            .filter(|&seed| {
                let mut env = task.reset(seed);
                while !env.done() {
                    env.step(&[1.0]);
                }
                env.success()
            })
            .count();
        assert!((430..=570).contains(&wins), "{wins}");
    }

    #[test]
    fn bad_configs_are_rejected() {
        assert!(PointGoal::new(PointGoalConfig { horizon: 4, ..Default::default() }).is_err());
        assert!(PointGoal::new(PointGoalConfig { max_step: 0.1, ..Default::default() }).is_err());
    }
}
