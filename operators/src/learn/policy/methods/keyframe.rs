//! Keyframe (paper section 4, "Baselines"): the Keyframe rule's FIFO of keyframe observations,
//! each with a presence flag (1 present, -1 an empty slot with zeros), then the last To
//! observations. At deployment the labeler runs in the loop.

use serde::{Deserialize, Serialize};

use super::{Memory, MethodParams, PolicyMethod, recent_observations, recent_steps};
use crate::learn::policy::{Conditioning, History};

/// Keyframe.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Keyframe {
    /// FIFO slots in context.
    pub keyframes: usize,
}

impl PolicyMethod for Keyframe {
    const NAME: &'static str = "keyframe";
    const ABOUT: &'static str = "Keyframe: up to `keyframes` keyframe observations (the Keyframe rule's FIFO) plus the last obs_horizon observations.";
    const MEMORY: Memory = Memory::Keyframes;

    fn from_params(params: &MethodParams) -> Self {
        Self { keyframes: params.keyframes }
    }

    fn validate(&self, _: &Conditioning) -> Result<(), String> {
        if self.keyframes == 0 { Err("keyframe: keyframes must be positive".into()) } else { Ok(()) }
    }

    fn cond_dim(&self, c: &Conditioning) -> usize {
        self.keyframes * (c.obs_dim + 1) + c.obs_horizon * c.obs_dim
    }

    fn condition(&self, c: &Conditioning, history: &History, t: usize, out: &mut Vec<f32>) {
        let kept = self.kept(history, t);
        for slot in 0..self.keyframes {
            match kept.get(slot) {
                Some(&frame) => {
                    out.extend_from_slice(&history.obs[frame as usize]);
                    out.push(1.0);
                }
                None => {
                    out.extend(std::iter::repeat_n(0.0, c.obs_dim));
                    out.push(-1.0);
                }
            }
        }
        recent_observations(c, history, t, out);
    }

    fn observation_slots(&self, c: &Conditioning) -> usize {
        self.keyframes + c.obs_horizon
    }

    fn observed_steps(&self, c: &Conditioning, history: &History, t: usize, out: &mut Vec<Option<usize>>) {
        let kept = self.kept(history, t);
        out.extend((0..self.keyframes).map(|slot| kept.get(slot).map(|&frame| frame as usize)));
        recent_steps(c, t, out);
    }
}

impl Keyframe {
    /// The keyframes in context at `t`: the newest ones when the FIFO holds more than the
    /// context has slots.
    fn kept<'h>(&self, history: &'h History, t: usize) -> &'h [i64] {
        let memory = &history.memory[t];
        &memory[memory.len().saturating_sub(self.keyframes)..]
    }
}
