//! The Keyframe rule (paper appendix C.2), causal as a deployed Keyframe baseline runs it:
//! classify from `ignore_before` on, every `sample_rate` frames; a frame answered "yes" after
//! a "no" (a rising edge) is a keyframe; after a keyframe skip `cooldown` frames, then sample
//! every `sample_rate` again; keep the keyframes in a FIFO of `max_events` (the oldest is
//! evicted).
//!
//! The rule consumes `label.event` on the frames it samples; a frame the labeler did not
//! sample (null) is passed over and the next labeled frame is used. The first classification
//! counts as following a "no".
//!
//! # Schema
//! In: `episode_index`, `frame_index`, `label.event`.
//! Out: the input plus `event.index` (ordinal of the keyframe among all detected in the
//! episode) and `event.memory` (the FIFO after the frame).
//!
//! # State
//! Per episode: the sampling position, the previous answer and the FIFO. Output is emitted
//! frame by frame, as the frames arrive.

use std::collections::{HashMap, VecDeque};

use arrow::array::{Array, RecordBatch};
use arrow::datatypes::SchemaRef;
use serde::{Deserialize, Serialize};

use crate::core::batch;
use crate::core::error::{Error, Result};
use crate::core::op::{BatchOp, Stage};

/// Keyframe rule parameters (defaults: the paper's CubeDrop row, sampling every labeled frame).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct KeyframeConfig {
    /// Frames before this one are never classified.
    pub ignore_before: i64,
    /// Classify every `sample_rate` frames.
    pub sample_rate: i64,
    /// Frames skipped after a keyframe.
    pub cooldown: i64,
    /// FIFO capacity.
    pub max_events: usize,
}

impl Default for KeyframeConfig {
    fn default() -> Self {
        Self { ignore_before: 0, sample_rate: 1, cooldown: 30, max_events: 5 }
    }
}

/// The rule's state within one episode.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct KeyframeState {
    next_sample: i64,
    previous: bool,
    fifo: VecDeque<i64>,
    detected: i32,
}

impl KeyframeState {
    /// A fresh state for `config`.
    pub fn new(config: &KeyframeConfig) -> Self {
        Self { next_sample: config.ignore_before, ..Self::default() }
    }

    /// Feeds frame `frame` with answer `label` (None: not labeled); returns the keyframe
    /// ordinal if it is one. Frames must come in increasing order.
    pub fn push(&mut self, config: &KeyframeConfig, frame: i64, label: Option<bool>) -> Option<i32> {
        let answer = label.filter(|_| frame >= self.next_sample)?;
        self.next_sample = frame + config.sample_rate;
        let rising = answer && !self.previous;
        self.previous = answer;
        if !rising {
            return None;
        }
        self.next_sample = frame + config.cooldown.max(config.sample_rate);
        self.fifo.push_back(frame);
        if self.fifo.len() > config.max_events {
            self.fifo.pop_front();
        }
        self.detected += 1;
        Some(self.detected - 1)
    }

    /// The keyframes remembered now, oldest first.
    pub fn memory(&self) -> Vec<i64> {
        self.fifo.iter().copied().collect()
    }
}

impl Stage for KeyframeConfig {
    fn name(&self) -> &'static str {
        "events"
    }
    fn config_json(&self) -> Result<serde_json::Value> {
        Ok(serde_json::json!({ "rule": "keyframe", "keyframe": self }))
    }
    fn build(&self, input: &SchemaRef) -> Result<Box<dyn BatchOp>> {
        if self.sample_rate < 1 || self.cooldown < 0 || self.max_events == 0 {
            return Err(Error::Config("keyframe rule: sample_rate >= 1, cooldown >= 0 and max_events >= 1 are required".into()));
        }
        let output = super::output_schema(input, "events (keyframe)")?;
        Ok(Box::new(Keyframes { config: *self, output, open: HashMap::new() }))
    }
}

/// The Keyframe rule's core; see the module docs.
pub struct Keyframes {
    config: KeyframeConfig,
    output: SchemaRef,
    open: HashMap<i64, KeyframeState>,
}

impl BatchOp for Keyframes {
    fn name(&self) -> &'static str {
        "Keyframes"
    }
    fn output_schema(&self) -> SchemaRef {
        self.output.clone()
    }
    fn process(&mut self, frames: RecordBatch) -> Result<Vec<RecordBatch>> {
        let episode = batch::episode_of(&frames)?;
        let labels = super::labels(&frames)?;
        let indices = batch::frame_indices(&frames)?;
        let state = self.open.entry(episode).or_insert_with(|| KeyframeState::new(&self.config));
        let mut index = Vec::with_capacity(frames.num_rows());
        let mut memory = Vec::with_capacity(frames.num_rows());
        for (r, &frame) in indices.iter().enumerate() {
            let label = labels.is_valid(r).then(|| labels.value(r));
            index.push(state.push(&self.config, frame, label));
            memory.push(state.memory());
        }
        Ok(vec![super::with_event_columns(&frames, &self.output, index, memory)?])
    }
    fn end_episode(&mut self, episode: i64) -> Result<Vec<RecordBatch>> {
        self.open.remove(&episode);
        Ok(Vec::new())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(config: &KeyframeConfig, labels: &[Option<bool>]) -> (Vec<i64>, Vec<i64>) {
        let mut s = KeyframeState::new(config);
        let keyframes = (0..labels.len() as i64).filter(|&f| s.push(config, f, labels[f as usize]).is_some()).collect();
        (keyframes, s.memory())
    }

    #[test]
    fn rising_edges_with_cooldown_and_fifo() {
        let c = KeyframeConfig { ignore_before: 0, sample_rate: 1, cooldown: 3, max_events: 2 };
        let y = Some(true);
        let n = Some(false);
        // Rising at 1; 2..=3 skipped by the cooldown; 4 is yes after yes (no edge: the answer
        // before the cooldown still counts); 6 rises; 7..=8 skipped; 9 is no; 10 rises and
        // evicts 1 from the FIFO.
        let labels = [n, y, y, n, y, n, y, y, n, n, y, n];
        let (keyframes, memory) = run(&c, &labels);
        assert_eq!(keyframes, vec![1, 6, 10]);
        assert_eq!(memory, vec![6, 10]);
    }

    #[test]
    fn ignore_before_sample_rate_and_first_yes() {
        let c = KeyframeConfig { ignore_before: 2, sample_rate: 2, cooldown: 0, max_events: 5 };
        let y = Some(true);
        // Frame 0..1 ignored; 2 is the first classification: a yes counts as rising.
        let (keyframes, _) = run(&c, &[y, y, y, y, Some(false), y, y]);
        assert_eq!(keyframes, vec![2, 6]);
        // Unlabeled frames are passed over.
        let (keyframes, _) = run(&c, &[None, None, None, y, None, None]);
        assert_eq!(keyframes, vec![3]);
    }
}
