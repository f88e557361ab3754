//! Embeds every frame with a frozen, trained workspace encoder, so that policy training reads
//! workspace tokens instead of recomputing them (paper appendix B.2: "embed the full dataset
//! with that model").
//!
//! # Schema
//! In: `observation.state` (the encoder's observation; its first `proprio_dims` components are
//! the proprio input), one episode at a time.
//! Out: the input plus `workspace.token` (FixedSizeList<Float32, D>): w_t, from the causal
//! pass over the episode's frames 0..=t with slots z drawn from (seed, episode).
//!
//! # State
//! Per episode: frames are held until the episode ends, then encoded in one causal pass (equal
//! to the step-by-step KV-cached encoding, `operators/tests/workspace_model.rs`).

use std::path::PathBuf;
use std::sync::Arc;

use arrow::array::RecordBatch;
use arrow::datatypes::{DataType, Field, SchemaRef};
use candle_core::{Device, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::batch;
use crate::error::{Error, Location, Result};
use crate::models::seeded_init::normals;
use crate::models::workspace::ObservationInput;
use crate::op::{BatchOp, EpisodeKernel, Stage, WholeEpisodes};
use crate::run_dir::read_json;
use crate::schema::{self, OBSERVATION_STATE};
use crate::tasks::point_goal::f32_rows;
use crate::train_encoder::{EncoderTrainingConfig, WorkspaceModel};

/// `workspace.token`: the workspace token w_t of each frame.
pub const WORKSPACE_TOKEN: &str = "workspace.token";

/// Which trained encoder to embed with.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EncodeConfig {
    /// A `wksp train-encoder` run directory (`config.json`, `model.safetensors`).
    pub run: PathBuf,
    /// Seed of the slots z.
    #[serde(default)]
    pub seed: u64,
}

impl Stage for EncodeConfig {
    fn name(&self) -> &'static str {
        "encode"
    }
    fn config_json(&self) -> serde_json::Value {
        // The weights' identity is part of the provenance: a retrained encoder is a new output.
        let weights = std::fs::read(self.run.join("model.safetensors")).map(|b| crate::dataset::fingerprint_bytes(&[&b])).unwrap_or_default();
        serde_json::json!({ "run": self.run, "seed": self.seed, "weights": weights })
    }
    fn build(&self, input: &SchemaRef) -> Result<Box<dyn BatchOp>> {
        let config_path = self.run.join("config.json");
        let training: EncoderTrainingConfig = read_json(&config_path)?;
        let ObservationInput::State { dim } = training.model.observation else {
            return Err(Error::Config(format!("{}: only state-observation encoders can embed datasets so far", config_path.display())));
        };
        schema::require(input, OBSERVATION_STATE, "encode", &format!("FixedSizeList<Float32, {dim}> like the encoder was trained on"), |t| matches!(t, DataType::FixedSizeList(f, n) if f.data_type() == &DataType::Float32 && *n as usize == dim))?;
        let model = WorkspaceModel::load(&self.run)?;
        let output = schema::with_appended(input, vec![Field::new(WORKSPACE_TOKEN, schema::f32_vector(training.model.hidden), false)], "encode")?;
        Ok(Box::new(WholeEpisodes::new(Encode { model, proprio_dims: training.proprio_dims, seed: self.seed, output }, input)))
    }
}

/// The encoding stage's core; see the module docs.
pub struct Encode {
    model: WorkspaceModel,
    proprio_dims: usize,
    seed: u64,
    output: SchemaRef,
}

impl Encode {
    fn tokens(&self, frames: &RecordBatch, episode: i64) -> Result<Vec<f32>> {
        let (obs, dim) = batch::f32_vector_rows(frames, OBSERVATION_STATE)?;
        let t = frames.num_rows();
        if let Some(i) = obs.iter().position(|v| !v.is_finite()) {
            return Err(Error::data(Location::default().column(OBSERVATION_STATE).episode(episode).frame((i / dim) as i64), "not finite"));
        }
        let hidden = self.model.config.hidden;
        let mut rng = ChaCha8Rng::seed_from_u64(crate::label::mix(self.seed, episode as u64, 3));
        let run = || -> candle_core::Result<Vec<f32>> {
            let obs = Tensor::from_vec(obs, (1, t, dim), &Device::Cpu)?;
            let proprio = obs.narrow(2, 0, self.proprio_dims)?.contiguous()?;
            let z = Tensor::from_vec(normals(&mut rng, t * hidden), (1, t, hidden), &Device::Cpu)?;
            self.model.encoder.forward(&obs, &proprio, &z, false)?.flatten_all()?.to_vec1::<f32>()
        };
        run().map_err(|e| Error::Internal(format!("encode: {e}")))
    }
}

impl EpisodeKernel for Encode {
    fn name(&self) -> &'static str {
        "Encode"
    }
    fn output_schema(&self) -> SchemaRef {
        self.output.clone()
    }
    fn episode(&mut self, frames: RecordBatch, episode: i64) -> Result<RecordBatch> {
        let tokens = self.tokens(&frames, episode)?;
        let mut columns = frames.columns().to_vec();
        columns.push(Arc::new(f32_rows(tokens, self.model.config.hidden)?));
        Ok(RecordBatch::try_new(self.output.clone(), columns)?)
    }
}
