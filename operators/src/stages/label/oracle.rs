//! The oracle labeler: answers the event question from privileged state, with a seeded noise
//! model so that noisy-VLM behaviour can be studied without a VLM.
//!
//! # Schema
//! In: `episode_index`, `frame_index` (Int64), `privileged.event` (Boolean: the true answer).
//! Out: the input plus `label.event` (Boolean): the answer on sampled frames
//! (`frame_index % sample_rate == 0`), null on the others.
//!
//! # Noise
//! A true "yes" becomes "no" with probability `false_negative_rate`; a true "no" becomes "yes"
//! with probability `false_positive_rate`; independently per frame, drawn from
//! (seed, episode, frame) alone.
//!
//! # State
//! Stateless: each frame is answered on its own.

use std::sync::Arc;

use arrow::array::{Array, AsArray, BooleanArray, RecordBatch};
use arrow::datatypes::{DataType, Field, SchemaRef};
use serde::{Deserialize, Serialize};

use super::uniform;
use crate::core::batch;
use crate::core::error::{Error, Result};
use crate::core::op::{BatchOp, Stage};
use crate::core::schema::{self, EPISODE_INDEX, FRAME_INDEX, LABEL_EVENT, PRIVILEGED_EVENT};

/// Oracle labeler parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OracleLabelerConfig {
    /// Probability that a true "no" is answered "yes".
    pub false_positive_rate: f64,
    /// Probability that a true "yes" is answered "no".
    pub false_negative_rate: f64,
    /// Label every `sample_rate`-th frame (frames with `frame_index % sample_rate == 0`).
    pub sample_rate: usize,
    /// Seed of the noise.
    pub seed: u64,
}

impl Default for OracleLabelerConfig {
    fn default() -> Self {
        Self { false_positive_rate: 0.0, false_negative_rate: 0.0, sample_rate: 1, seed: 0 }
    }
}

impl OracleLabelerConfig {
    fn validate(&self) -> Result<()> {
        for (name, p) in [("false_positive_rate", self.false_positive_rate), ("false_negative_rate", self.false_negative_rate)] {
            if !(0.0..=1.0).contains(&p) {
                return Err(Error::Config(format!("oracle labeler: {name} must be in [0, 1], got {p}")));
            }
        }
        if self.sample_rate == 0 {
            return Err(Error::Config("oracle labeler: sample_rate must be at least 1".into()));
        }
        Ok(())
    }

    /// The noisy answer for a frame whose true answer is `truth`.
    pub fn answer(&self, truth: bool, episode: i64, frame: i64) -> bool {
        let u = uniform(self.seed, episode as u64, frame as u64);
        if truth { u >= self.false_negative_rate } else { u < self.false_positive_rate }
    }
}

impl Stage for OracleLabelerConfig {
    fn name(&self) -> &'static str {
        "label"
    }
    fn config_json(&self) -> Result<serde_json::Value> {
        Ok(serde_json::json!({ "labeler": "oracle", "oracle": self }))
    }
    fn build(&self, input: &SchemaRef) -> Result<Box<dyn BatchOp>> {
        self.validate()?;
        let stage = "label (oracle)";
        schema::require(input, EPISODE_INDEX, stage, "Int64", |t| t == &DataType::Int64)?;
        schema::require(input, FRAME_INDEX, stage, "Int64", |t| t == &DataType::Int64)?;
        schema::require(input, PRIVILEGED_EVENT, stage, "Boolean ground truth of the event question", |t| t == &DataType::Boolean)?;
        let output = schema::with_appended(input, vec![Field::new(LABEL_EVENT, DataType::Boolean, true)], stage)?;
        Ok(Box::new(OracleLabeler { config: self.clone(), output }))
    }
}

/// The oracle labeler's core; see the module docs.
pub struct OracleLabeler {
    config: OracleLabelerConfig,
    output: SchemaRef,
}

impl BatchOp for OracleLabeler {
    fn name(&self) -> &'static str {
        "OracleLabeler"
    }
    fn output_schema(&self) -> SchemaRef {
        self.output.clone()
    }
    fn process(&mut self, frames: RecordBatch) -> Result<Vec<RecordBatch>> {
        let episodes = batch::i64_column(&frames, EPISODE_INDEX)?;
        let indices = batch::i64_column(&frames, FRAME_INDEX)?;
        let truth = frames.column_by_name(PRIVILEGED_EVENT).map(|c| c.as_boolean()).ok_or_else(|| Error::Internal("validated column vanished".into()))?;
        let labels: BooleanArray = (0..frames.num_rows())
            .map(|r| {
                let (e, f) = (episodes.value(r), indices.value(r));
                let sampled = f.rem_euclid(self.config.sample_rate as i64) == 0 && truth.is_valid(r);
                sampled.then(|| self.config.answer(truth.value(r), e, f))
            })
            .collect();
        let mut columns = frames.columns().to_vec();
        columns.push(Arc::new(labels));
        Ok(vec![RecordBatch::try_new(self.output.clone(), columns)?])
    }
}
