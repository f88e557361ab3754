//! One diffusion policy, four conditionings: the methods the paper compares (section 4,
//! "Baselines"). Everything a method changes is *what the policy is conditioned on* at step t;
//! the network, the schedule, training and the rollout loop are shared. Each method is one file
//! of [`methods`], listed once in its registry.
//!
//! | method | condition at step t (each observation normalized to [-1, 1]) |
//! |---|---|
//! | `vanilla-dp` | `o_{t-To+1} .. o_t` (To = 2: the previous and current observation) |
//! | `history-dp` | `frames` observations strided back from t: `o_{t-(frames-1)·stride} .. o_{t-stride}, o_t` |
//! | `keyframe` | the Keyframe rule's FIFO of keyframe observations, each with a presence flag, then `o_{t-To+1} .. o_t` |
//! | `wksp` | `[w_k, proprio_k]` for `k = t-To+1 .. t`: frozen workspace tokens and the proprio part of the observation |
//!
//! On image tasks a baseline sees each observed step's frame through the frozen backbone's patch
//! tokens (`train::ImageFeatures`): either o_t is `observation.state` followed by the frame's
//! mean patch token, or, with an [`ImagePooler`], o_t is the state and the condition ends with
//! each observed frame's tokens pooled by a learned attention pooler trained with the policy
//! (in the order of the method's observations; zeros for an empty Keyframe slot). Wksp sees
//! frames only through w_t.
//!
//! Steps before 0 repeat step 0 (Diffusion Policy's padding). [`History`] holds one episode's
//! past as a method needs it; it is filled from a dataset for training ([`train`]) and step by
//! step in closed loop ([`rollout`]), and [`Conditioning::condition`] reads it the same way in both.

pub mod deployment;
pub mod latency;
pub mod memory;
pub mod methods;
pub mod recording;
pub mod rollout;
pub mod rollout_source;
pub mod session;
pub mod train;

use serde::{Deserialize, Serialize};

pub use methods::{Memory, Method, MethodParams, PolicyMethod};

use crate::models::diffusion_policy::MinMax;

/// One episode's past as the policy sees it, normalized; row t is step t.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct History {
    /// Observations.
    pub obs: Vec<Vec<f32>>,
    /// Keyframe: the rule's FIFO after each step (frame indices, oldest first).
    pub memory: Vec<Vec<i64>>,
    /// Wksp: the workspace token of each step.
    pub tokens: Vec<Vec<f32>>,
    /// Baselines with an [`ImagePooler`]: each step's frame as patch tokens (`P·F` values,
    /// each channel normalized), row-major `[P, F]`.
    pub patches: Vec<Vec<f32>>,
}

impl History {
    /// Steps recorded.
    pub fn len(&self) -> usize {
        self.obs.len()
    }
    /// Whether no step is recorded.
    pub fn is_empty(&self) -> bool {
        self.obs.is_empty()
    }
}

/// How a method turns a [`History`] into the policy's condition vector.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Conditioning {
    /// The method.
    pub method: Method,
    /// To.
    pub obs_horizon: usize,
    /// Observation width.
    pub obs_dim: usize,
    /// Wksp: the proprio part is the first `proprio_dims` observation components.
    pub proprio_dims: usize,
    /// Wksp: workspace token width.
    pub token_dim: usize,
    /// Baselines: the learned pooler whose features of each observed frame end the condition.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub image_pooler: Option<ImagePooler>,
}

/// A learned attention pooler over a frame's frozen patch tokens (one query, as the workspace
/// encoder's), trained with the policy: the baselines' stand-in for the paper's image encoder
/// trained with the policy.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ImagePooler {
    /// Features per pooled frame.
    pub dim: usize,
    /// Attention heads (dividing `dim`).
    pub heads: usize,
}

impl Default for ImagePooler {
    fn default() -> Self {
        Self { dim: 64, heads: 4 }
    }
}

impl Conditioning {
    /// Checks the sizes against the method.
    pub fn validate(&self) -> std::result::Result<(), String> {
        if self.obs_horizon == 0 || self.obs_dim == 0 {
            return Err("obs_horizon and the observation width must be positive".into());
        }
        if let Some(p) = self.image_pooler {
            if p.heads == 0 || p.dim == 0 || !p.dim.is_multiple_of(p.heads) {
                return Err(format!("image pooler: width {} must be a positive multiple of its {} heads", p.dim, p.heads));
            }
            if self.method.observation_slots(self) == 0 {
                return Err(format!("{}: observes no frames to pool", self.method.name()));
            }
        }
        self.method.validate(self)
    }

    /// Width of the condition vector: the method's part, then the pooled frames.
    pub fn cond_dim(&self) -> usize {
        self.method.cond_dim(self) + self.pooled_dim()
    }

    /// Width of the pooled frames at the condition's end (0 without an image pooler).
    pub fn pooled_dim(&self) -> usize {
        self.image_pooler.map_or(0, |p| self.method.observation_slots(self) * p.dim)
    }

    /// Appends the method's part of the condition at step `t` of `history` (which holds steps
    /// 0..=t at least) to `out`: all of it but the pooled frames, which need the policy's
    /// pooler (`train::TrainedPolicy::condition`).
    pub fn condition(&self, history: &History, t: usize, out: &mut Vec<f32>) {
        self.method.condition(self, history, t, out);
    }

    /// Appends the step of each frame the pooled part of the condition at `t` reads (`None`:
    /// an empty slot, pooled as zeros); nothing without an image pooler.
    pub fn pooled_steps(&self, history: &History, t: usize, out: &mut Vec<Option<usize>>) {
        if self.image_pooler.is_some() {
            self.method.observed_steps(self, history, t, out);
        }
    }
}

/// The normalizers a policy was trained with (min-max from the training dataset's stats).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Normalizers {
    /// `observation.state`.
    pub obs: MinMax,
    /// `action`.
    pub action: MinMax,
    /// `workspace.token` (Wksp only).
    pub token: Option<MinMax>,
    /// Image features (policies trained with them): of the mean patch token, or with an image
    /// pooler of every patch token.
    #[serde(default)]
    pub image: Option<MinMax>,
}

impl Normalizers {
    /// Checks every normalizer's width against what the policy observes and acts: `min` and
    /// `max` of one length each, state plus image features `conditioning.obs_dim` wide, the
    /// action `action_dim` wide, the token `conditioning.token_dim` wide (with an image pooler
    /// the observation is the state alone, and the image normalizer is required).
    pub fn validate(&self, conditioning: &Conditioning, action_dim: usize) -> std::result::Result<(), String> {
        if conditioning.image_pooler.is_some() && self.image.as_ref().is_none_or(|m| m.min.is_empty()) {
            return Err("normalizers.image: missing, but the policy pools patch tokens".into());
        }
        let in_obs = conditioning.image_pooler.is_none();
        let image = self.image.as_ref().filter(|_| in_obs).map_or(0, |m| m.min.len());
        let expected = [
            ("obs", Some(&self.obs), conditioning.obs_dim.checked_sub(image)),
            ("action", Some(&self.action), Some(action_dim)),
            ("token", self.token.as_ref(), Some(conditioning.token_dim)),
            ("image", self.image.as_ref().filter(|_| in_obs), Some(image)),
        ];
        for (name, norm, width) in expected {
            let Some(norm) = norm else { continue };
            if norm.min.len() != norm.max.len() || Some(norm.min.len()) != width {
                return Err(format!(
                    "normalizers.{name}: min and max have {} and {} values, expected {} each",
                    norm.min.len(),
                    norm.max.len(),
                    width.map_or_else(|| "fewer image features".to_string(), |w| w.to_string())
                ));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn history(n: usize) -> History {
        History {
            obs: (0..n).map(|t| vec![t as f32, -(t as f32)]).collect(),
            memory: (0..n).map(|t| if t >= 3 { vec![3] } else { vec![] }).collect(),
            tokens: (0..n).map(|t| vec![10.0 + t as f32]).collect(),
            patches: Vec::new(),
        }
    }

    use super::methods::{HistoryDp, Keyframe, VanillaDp, Wksp};

    fn cond(method: Method, t: usize) -> Vec<f32> {
        let c = Conditioning { method, obs_horizon: 2, obs_dim: 2, proprio_dims: 1, token_dim: 1, image_pooler: None };
        c.validate().unwrap();
        let mut out = Vec::new();
        c.condition(&history(8), t, &mut out);
        assert_eq!(out.len(), c.cond_dim());
        out
    }

    #[test]
    fn each_method_reads_the_documented_steps() {
        assert_eq!(cond(Method::VanillaDp(VanillaDp), 0), vec![0.0, 0.0, 0.0, 0.0]);
        assert_eq!(cond(Method::VanillaDp(VanillaDp), 5), vec![4.0, -4.0, 5.0, -5.0]);
        assert_eq!(cond(Method::HistoryDp(HistoryDp { frames: 3, stride: 2 }), 5), vec![1.0, -1.0, 3.0, -3.0, 5.0, -5.0]);
        assert_eq!(cond(Method::HistoryDp(HistoryDp { frames: 3, stride: 2 }), 2), vec![0.0, 0.0, 0.0, 0.0, 2.0, -2.0]);
        assert_eq!(cond(Method::Keyframe(Keyframe { keyframes: 1 }), 2), vec![0.0, 0.0, -1.0, 1.0, -1.0, 2.0, -2.0]);
        assert_eq!(cond(Method::Keyframe(Keyframe { keyframes: 1 }), 6), vec![3.0, -3.0, 1.0, 5.0, -5.0, 6.0, -6.0]);
        assert_eq!(cond(Method::Wksp(Wksp), 6), vec![15.0, 5.0, 16.0, 6.0]);
    }

    fn pooled(method: Method, t: usize) -> (usize, Vec<Option<usize>>) {
        let c = Conditioning { method, obs_horizon: 2, obs_dim: 2, proprio_dims: 1, token_dim: 1, image_pooler: Some(ImagePooler { dim: 3, heads: 1 }) };
        let mut steps = Vec::new();
        c.pooled_steps(&history(8), t, &mut steps);
        assert_eq!(c.cond_dim(), c.method.cond_dim(&c) + 3 * steps.len(), "three features per pooled frame");
        (c.validate().map_or(0, |()| steps.len()), steps)
    }

    #[test]
    fn each_baseline_pools_the_frames_whose_observations_it_reads() {
        // The same steps as the observations of `each_method_reads_the_documented_steps`.
        assert_eq!(pooled(Method::VanillaDp(VanillaDp), 5).1, [Some(4), Some(5)]);
        assert_eq!(pooled(Method::HistoryDp(HistoryDp { frames: 3, stride: 2 }), 5).1, [Some(1), Some(3), Some(5)]);
        assert_eq!(pooled(Method::HistoryDp(HistoryDp { frames: 3, stride: 2 }), 2).1, [Some(0), Some(0), Some(2)]);
        assert_eq!(pooled(Method::Keyframe(Keyframe { keyframes: 2 }), 2).1, [None, None, Some(1), Some(2)]);
        assert_eq!(pooled(Method::Keyframe(Keyframe { keyframes: 2 }), 6).1, [Some(3), None, Some(5), Some(6)]);
        // Wksp observes no frames, so a pooler is refused.
        assert_eq!(pooled(Method::Wksp(Wksp), 6), (0, vec![]));
        let c = Conditioning {
            image_pooler: Some(ImagePooler { dim: 6, heads: 4 }),
            ..Conditioning { method: Method::VanillaDp(VanillaDp), obs_horizon: 2, obs_dim: 2, proprio_dims: 1, token_dim: 1, image_pooler: None }
        };
        assert!(c.validate().unwrap_err().contains("multiple of its 4 heads"));
    }
}
