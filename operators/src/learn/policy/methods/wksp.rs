//! Wksp (paper section 3): `[w_k, proprio_k]` for `k = t-To+1 .. t`, the frozen workspace
//! tokens and the proprio part (the first `proprio_dims` components) of each observation.

use serde::{Deserialize, Serialize};

use super::{Memory, MethodParams, PolicyMethod};
use crate::learn::policy::{Conditioning, History};

/// Wksp.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Wksp;

impl PolicyMethod for Wksp {
    const NAME: &'static str = "wksp";
    const ABOUT: &'static str = "Wksp: the last obs_horizon workspace tokens, each with the proprio part of its observation.";
    const MEMORY: Memory = Memory::WorkspaceTokens;

    fn from_params(_: &MethodParams) -> Self {
        Self
    }

    fn validate(&self, c: &Conditioning) -> Result<(), String> {
        if c.token_dim == 0 || c.proprio_dims > c.obs_dim {
            return Err(format!("wksp: needs workspace tokens and proprio_dims <= {}", c.obs_dim));
        }
        Ok(())
    }

    fn cond_dim(&self, c: &Conditioning) -> usize {
        c.obs_horizon * (c.token_dim + c.proprio_dims)
    }

    fn condition(&self, c: &Conditioning, history: &History, t: usize, out: &mut Vec<f32>) {
        for k in (0..c.obs_horizon).rev() {
            let s = t.saturating_sub(k);
            out.extend_from_slice(&history.tokens[s]);
            out.extend_from_slice(&history.obs[s][..c.proprio_dims]);
        }
    }

    /// None: Wksp sees frames only through its workspace tokens.
    fn observation_slots(&self, _: &Conditioning) -> usize {
        0
    }

    fn observed_steps(&self, _: &Conditioning, _: &History, _: usize, _: &mut Vec<Option<usize>>) {}
}
