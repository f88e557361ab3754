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
//! With `burst_frames = B > 1` the errors come in bursts, as a VLM's do on frames that look
//! alike: a burst starts at frame s with probability rate / B (one draw per (seed, episode, s))
//! and makes every frame s..s+B−1 answer wrongly (false positives where the truth is "no",
//! false negatives where it is "yes", each at its own rate). A frame is then wrong with
//! probability 1 − (1 − rate/B)^B, a little under the rate (0.096 for 0.1 at B = 10), and
//! errors stay a function of (seed, episode, frame). B = 1 is the independent model, draw for
//! draw.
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
    /// Frames a wrong answer lasts: 1 for independent errors, more for bursts (module docs).
    /// Left out of the stage's recorded configuration when 1, as before the field existed.
    #[serde(skip_serializing_if = "independent")]
    pub burst_frames: usize,
}

fn independent(burst_frames: &usize) -> bool {
    *burst_frames == 1
}

impl Default for OracleLabelerConfig {
    fn default() -> Self {
        Self { false_positive_rate: 0.0, false_negative_rate: 0.0, sample_rate: 1, seed: 0, burst_frames: 1 }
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
        if self.burst_frames == 0 {
            return Err(Error::Config("oracle labeler: burst_frames must be at least 1 (1: independent errors)".into()));
        }
        Ok(())
    }

    /// The noisy answer for a frame whose true answer is `truth`.
    pub fn answer(&self, truth: bool, episode: i64, frame: i64) -> bool {
        let rate = if truth { self.false_negative_rate } else { self.false_positive_rate };
        let burst = self.burst_frames.max(1) as i64;
        // Wrong if a burst covering this frame started at one of the last `burst` frames.
        let wrong = (frame + 1 - burst..=frame).any(|s| s >= 0 && uniform(self.seed, episode as u64, s as u64) < rate / burst as f64);
        truth != wrong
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

#[cfg(test)]
mod tests {
    use super::*;

    /// The wrong answers among `frames` frames of one truth, and the mean length of their runs.
    fn errors(config: &OracleLabelerConfig, truth: bool, frames: i64) -> (usize, f64) {
        let wrong: Vec<bool> = (0..frames).map(|f| config.answer(truth, 3, f) != truth).collect();
        let runs = wrong.windows(2).filter(|w| w[1] && !w[0]).count() + usize::from(wrong[0]);
        let count = wrong.iter().filter(|&&w| w).count();
        (count, count as f64 / runs.max(1) as f64)
    }

    #[test]
    fn one_frame_bursts_are_the_independent_model_and_longer_ones_come_in_runs() {
        let independent = OracleLabelerConfig { false_positive_rate: 0.1, false_negative_rate: 0.2, seed: 9, ..Default::default() };
        for f in 0..2000 {
            let u = uniform(9, 3, f as u64);
            assert_eq!(independent.answer(false, 3, f), u < 0.1, "frame {f}");
            assert_eq!(independent.answer(true, 3, f), u >= 0.2, "frame {f}");
        }
        let frames = 20_000;
        let (count, run) = errors(&independent, false, frames);
        assert!((count as f64 / frames as f64 - 0.1).abs() < 0.01 && run < 1.3, "independent: {count} wrong, runs of {run}");
        let bursts = OracleLabelerConfig { burst_frames: 10, ..independent.clone() };
        for (truth, rate) in [(false, 0.1f64), (true, 0.2)] {
            let (count, run) = errors(&bursts, truth, frames);
            let expected = 1.0 - (1.0 - rate / 10.0).powi(10);
            assert!((count as f64 / frames as f64 - expected).abs() < 0.015, "truth {truth}: {count} wrong of {frames}, expected {expected}");
            assert!(run > 8.0, "truth {truth}: runs of {run} frames");
        }
        assert!(OracleLabelerConfig { burst_frames: 0, ..Default::default() }.validate().is_err());
        // The recorded configuration of independent errors is the one from before the field.
        assert!(independent.config_json().unwrap()["oracle"].get("burst_frames").is_none());
        assert_eq!(bursts.config_json().unwrap()["oracle"]["burst_frames"], 10);
    }
}
