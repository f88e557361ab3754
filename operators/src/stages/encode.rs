//! Embeds every frame with a frozen, trained workspace encoder, so that policy training reads
//! workspace tokens instead of recomputing them (paper appendix B.2: "embed the full dataset
//! with that model").
//!
//! # Schema
//! In: `observation.state` (its first `proprio_dims` components are the proprio input) and the
//! encoder's observation: `observation.state` itself for a state encoder, the patch-token
//! column it was trained on (`tokens.global`) for an image one; one episode at a time.
//! Out: the input plus `workspace.token` (FixedSizeList<Float32, D>): w_t, from the causal
//! pass over the episode's frames 0..=t with slots z (drawn, for an encoder with `SlotInput::Noise`, from (seed, episode)).
//!
//! # State
//! Per episode: frames are held until the episode ends, then encoded in one causal pass (equal
//! to the step-by-step KV-cached encoding, `operators/tests/workspace_model.rs`).

use std::path::PathBuf;
use std::sync::Arc;

use arrow::array::RecordBatch;
use arrow::datatypes::{DataType, Field, SchemaRef};
use serde::{Deserialize, Serialize};

use crate::core::error::{Error, Result};
use crate::core::op::{BatchOp, EpisodeKernel, Stage, WholeEpisodes};
use crate::core::schema::{self, OBSERVATION_STATE};
use crate::learn::encoder::{EncoderInput, EncoderTrainingConfig, WorkspaceModel, observations};
use crate::learn::run_dir::read_json;
use crate::models::workspace::ObservationInput;
use crate::tasks::point_goal::f32_rows;

pub use crate::core::schema::WORKSPACE_TOKEN;

/// Which trained encoder to embed with.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EncodeConfig {
    /// A `wksp train-encoder` run directory (`config.json`, `model.safetensors`).
    pub run: PathBuf,
    /// Seed of the slots z of an encoder with drawn slots (a learned slot draws none).
    #[serde(default)]
    pub seed: u64,
}

impl Stage for EncodeConfig {
    fn name(&self) -> &'static str {
        "encode"
    }
    fn config_json(&self) -> Result<serde_json::Value> {
        // The weights' identity is part of the provenance: a retrained encoder is a new output.
        let path = self.run.join("model.safetensors");
        let weights = std::fs::read(&path).map_err(|e| Error::io(&path, e))?;
        Ok(serde_json::json!({ "run": self.run, "seed": self.seed, "weights": crate::dataset::fingerprint_bytes(&[&weights]) }))
    }
    fn plan(&self, input: &SchemaRef) -> Result<SchemaRef> {
        self.checked(input).map(|(_, output)| output)
    }
    fn build(&self, input: &SchemaRef) -> Result<Box<dyn BatchOp>> {
        let (training, output) = self.checked(input)?;
        let model = WorkspaceModel::load(&self.run)?;
        Ok(Box::new(WholeEpisodes::new(Encode { model, input: training.input, proprio_dims: training.proprio_dims, seed: self.seed, output }, input)))
    }
}

impl EncodeConfig {
    /// Checks `input` against the encoder run's config (its weights are not read): the config
    /// and the output schema.
    fn checked(&self, input: &SchemaRef) -> Result<(EncoderTrainingConfig, SchemaRef)> {
        let config_path = self.run.join("config.json");
        let training: EncoderTrainingConfig = read_json(&config_path)?;
        let vector = |n: usize| move |t: &DataType| matches!(t, DataType::FixedSizeList(f, m) if f.data_type() == &DataType::Float32 && *m as usize == n);
        let trained_on = "like the encoder was trained on";
        match (&training.input.tokens, training.model.observation) {
            (None, ObservationInput::State { dim }) => {
                schema::require(input, OBSERVATION_STATE, "encode", &format!("FixedSizeList<Float32, {dim}> {trained_on}"), vector(dim))?;
            }
            (Some(column), ObservationInput::Patches { patches, dim }) => {
                schema::require(
                    input,
                    OBSERVATION_STATE,
                    "encode",
                    &format!("a FixedSizeList<Float32> with at least {} components", training.proprio_dims),
                    |t| matches!(t, DataType::FixedSizeList(f, m) if f.data_type() == &DataType::Float32 && *m as usize >= training.proprio_dims),
                )?;
                schema::require(
                    input,
                    column,
                    "encode",
                    &format!("[{patches}, {dim}] float32 patch tokens {trained_on} (run `wksp tokenize` with its backbone)"),
                    |t| schema::types_compatible(&schema::tensor_type(patches, dim), t),
                )?;
            }
            _ => return Err(Error::Config(format!("{}: the observation input and the token column disagree", config_path.display()))),
        }
        let output = schema::with_appended(input, vec![Field::new(WORKSPACE_TOKEN, schema::f32_vector(training.model.hidden), false)], "encode")?;
        Ok((training, output))
    }
}

/// The encoding stage's core; see the module docs.
pub struct Encode {
    model: WorkspaceModel,
    input: EncoderInput,
    proprio_dims: usize,
    seed: u64,
    output: SchemaRef,
}

impl EpisodeKernel for Encode {
    fn name(&self) -> &'static str {
        "Encode"
    }
    fn output_schema(&self) -> SchemaRef {
        self.output.clone()
    }
    fn episode(&mut self, frames: RecordBatch, _episode: i64) -> Result<RecordBatch> {
        let observed = observations(&frames, &self.input)?;
        let tokens = self
            .model
            .workspace_tokens(&observed, self.proprio_dims, self.seed)?
            .flatten_all()
            .and_then(|t| t.to_vec1::<f32>())
            .map_err(|e| Error::Internal(format!("encode: {e}")))?;
        let mut columns = frames.columns().to_vec();
        columns.push(Arc::new(f32_rows(tokens, self.model.config.hidden)?));
        Ok(RecordBatch::try_new(self.output.clone(), columns)?)
    }
}
