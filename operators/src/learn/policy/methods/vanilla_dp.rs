//! VanillaDP (paper section 4, "Baselines"): the last To observations,
//! `o_{t-To+1} .. o_t` (To = 2: the previous and current observation).

use serde::{Deserialize, Serialize};

use super::{Memory, MethodParams, PolicyMethod, recent_observations, recent_steps};
use crate::learn::policy::{Conditioning, History};

/// VanillaDP.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct VanillaDp;

impl PolicyMethod for VanillaDp {
    const NAME: &'static str = "vanilla-dp";
    const ABOUT: &'static str = "VanillaDP: the last obs_horizon observations.";
    const MEMORY: Memory = Memory::Observations;

    fn from_params(_: &MethodParams) -> Self {
        Self
    }

    fn cond_dim(&self, c: &Conditioning) -> usize {
        c.obs_horizon * c.obs_dim
    }

    fn condition(&self, c: &Conditioning, history: &History, t: usize, out: &mut Vec<f32>) {
        recent_observations(c, history, t, out);
    }

    fn observation_slots(&self, c: &Conditioning) -> usize {
        c.obs_horizon
    }

    fn observed_steps(&self, c: &Conditioning, _: &History, t: usize, out: &mut Vec<Option<usize>>) {
        recent_steps(c, t, out);
    }
}
