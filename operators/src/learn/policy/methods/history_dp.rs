//! HistoryDP (paper section 4, "Baselines"): `frames` observations strided back from t,
//! `o_{t-(frames-1)·stride} .. o_{t-stride}, o_t` (stride 1: the full recent history).

use serde::{Deserialize, Serialize};

use super::{Memory, MethodParams, PolicyMethod};
use crate::learn::policy::{Conditioning, History};

/// HistoryDP.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct HistoryDp {
    /// Observations in context.
    pub frames: usize,
    /// Steps between them (1: the full history of the last `frames` steps).
    pub stride: usize,
}

impl PolicyMethod for HistoryDp {
    const NAME: &'static str = "history-dp";
    const ABOUT: &'static str = "HistoryDP: `frames` observations, `stride` steps apart, ending at t.";
    const MEMORY: Memory = Memory::Observations;

    fn from_params(params: &MethodParams) -> Self {
        Self { frames: params.frames, stride: params.stride }
    }

    fn validate(&self, _: &Conditioning) -> Result<(), String> {
        if self.frames == 0 || self.stride == 0 { Err("history-dp: frames and stride must be positive".into()) } else { Ok(()) }
    }

    fn cond_dim(&self, c: &Conditioning) -> usize {
        self.frames * c.obs_dim
    }

    fn condition(&self, _: &Conditioning, history: &History, t: usize, out: &mut Vec<f32>) {
        for j in (0..self.frames).rev() {
            out.extend_from_slice(&history.obs[t.saturating_sub(j * self.stride)]);
        }
    }

    fn observation_slots(&self, _: &Conditioning) -> usize {
        self.frames
    }

    fn observed_steps(&self, _: &Conditioning, _: &History, t: usize, out: &mut Vec<Option<usize>>) {
        out.extend((0..self.frames).rev().map(|j| Some(t.saturating_sub(j * self.stride))));
    }
}
