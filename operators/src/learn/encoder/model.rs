//! The workspace model a `wksp train-encoder` run holds: the causal encoder that turns each
//! step's observation and proprio into a workspace token w_t, and the DETR-style set decoder
//! that reconstructs the salient set S_t from it (paper section 3.1). Encode, rollout and bench
//! load it from a run directory; [`super::train`] trains it.

use std::path::Path;

use candle_core::Device;
use candle_nn::VarMap;

use super::train::EncoderTrainingConfig;
use crate::core::error::{Error, Result};
use crate::learn::run_dir::read_json;
use crate::learn::training::model_err;
use crate::models::seeded_init::SeededVarMap;
use crate::models::workspace::{SetDecoder, WorkspaceEncoder, WorkspaceModelConfig};

/// The trained model, in memory.
pub struct WorkspaceModel {
    /// Encoder.
    pub encoder: WorkspaceEncoder,
    /// Decoder.
    pub decoder: SetDecoder,
    /// Weights.
    pub vars: VarMap,
    /// Configuration.
    pub config: WorkspaceModelConfig,
}

impl WorkspaceModel {
    /// A freshly initialized model (seeded).
    pub fn new(config: &WorkspaceModelConfig, seed: u64) -> Result<Self> {
        let vars = VarMap::new();
        let vb = SeededVarMap::builder(&vars, seed, &Device::Cpu);
        let encoder = WorkspaceEncoder::new(config, vb.pp("encoder")).map_err(model_err)?;
        let decoder = SetDecoder::new(config, vb.pp("decoder")).map_err(model_err)?;
        Ok(Self { encoder, decoder, vars, config: config.clone() })
    }

    /// Loads `model.safetensors` and `config.json` from a run directory.
    pub fn load(run: &Path) -> Result<Self> {
        let config: EncoderTrainingConfig = read_json(&run.join("config.json"))?;
        let mut model = Self::new(&config.model, config.seed)?;
        model.vars.load(run.join("model.safetensors")).map_err(|e| Error::model(run.join("model.safetensors"), e))?;
        Ok(model)
    }
}
