//! The Wksp event rule (paper appendix C.2): sort the positive frames, start a new segment where
//! the gap to the previous positive exceeds `min_event_separation_steps`, take the middle frame
//! of each segment, keep the first `max_events`.
//!
//! # Schema
//! In: `episode_index`, `frame_index`, `label.event`.
//! Out: the input plus `event.index` and `event.memory` (every event at or before the frame:
//! events persist once they happen).
//!
//! # State
//! Per episode: the episode is held until it ends, since a segment's median needs all of it.

use arrow::array::RecordBatch;
use arrow::datatypes::SchemaRef;
use serde::{Deserialize, Serialize};

use crate::core::batch;
use crate::core::error::{Error, Result};
use crate::core::op::{BatchOp, EpisodeKernel, Stage, WholeEpisodes};

/// Wksp rule parameters (defaults: the paper's CubeDrop row).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct WkspEventsConfig {
    /// A gap larger than this between consecutive positive frames starts a new event.
    pub min_event_separation_steps: i64,
    /// Keep at most this many events (the first ones).
    pub max_events: usize,
}

impl Default for WkspEventsConfig {
    fn default() -> Self {
        Self { min_event_separation_steps: 20, max_events: 5 }
    }
}

/// The events of one episode from its positive frames (in any order, duplicates allowed).
///
/// ```
/// # use wksp_operators::stages::events::wksp::wksp_events;
/// // Two runs of positives, 3..=7 and 40..=41, more than 20 frames apart.
/// assert_eq!(wksp_events(&[3, 4, 5, 6, 7, 40, 41], 20, 5), vec![5, 40]);
/// ```
pub fn wksp_events(positives: &[i64], min_event_separation_steps: i64, max_events: usize) -> Vec<i64> {
    let mut sorted = positives.to_vec();
    sorted.sort_unstable();
    sorted.dedup();
    let mut events = Vec::new();
    let mut start = 0;
    for i in 1..=sorted.len() {
        if i == sorted.len() || sorted[i] - sorted[i - 1] > min_event_separation_steps {
            let segment = &sorted[start..i];
            if !segment.is_empty() {
                // The middle position; the lower one for an even count.
                events.push(segment[(segment.len() - 1) / 2]);
            }
            start = i;
        }
    }
    events.truncate(max_events);
    events
}

/// Per-frame `event.index` and `event.memory` for `frame_indices` given an episode's events.
pub fn event_columns(frame_indices: &[i64], events: &[i64]) -> (Vec<Option<i32>>, Vec<Vec<i64>>) {
    let index = frame_indices.iter().map(|f| events.iter().position(|e| e == f).map(|p| p as i32)).collect();
    let memory = frame_indices.iter().map(|f| events.iter().copied().filter(|e| e <= f).collect()).collect();
    (index, memory)
}

impl Stage for WkspEventsConfig {
    fn name(&self) -> &'static str {
        "events"
    }
    fn config_json(&self) -> Result<serde_json::Value> {
        Ok(serde_json::json!({ "rule": "wksp", "wksp": self }))
    }
    fn build(&self, input: &SchemaRef) -> Result<Box<dyn BatchOp>> {
        if self.min_event_separation_steps < 0 {
            return Err(Error::Config("wksp rule: min_event_separation_steps must be >= 0".into()));
        }
        let output = super::output_schema(input, "events (wksp)")?;
        Ok(Box::new(WholeEpisodes::new(WkspEvents { config: *self, output }, input)))
    }
}

/// The Wksp rule's core; see the module docs.
pub struct WkspEvents {
    config: WkspEventsConfig,
    output: SchemaRef,
}

impl EpisodeKernel for WkspEvents {
    fn name(&self) -> &'static str {
        "WkspEvents"
    }
    fn output_schema(&self) -> SchemaRef {
        self.output.clone()
    }
    fn episode(&mut self, frames: RecordBatch, _episode: i64) -> Result<RecordBatch> {
        let events = wksp_events(&super::positives(&frames)?, self.config.min_event_separation_steps, self.config.max_events);
        let (index, memory) = event_columns(batch::frame_indices(&frames)?, &events);
        super::with_event_columns(&frames, &self.output, index, memory)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn segments_split_only_on_gaps_larger_than_the_separation() {
        // Gap of exactly 2 joins, gap of 3 splits.
        assert_eq!(wksp_events(&[10, 12, 15], 2, 9), vec![10, 15]);
        assert_eq!(wksp_events(&[12, 10, 15, 10], 3, 9), vec![12]);
    }

    #[test]
    fn even_segments_take_the_lower_middle_and_max_events_keeps_the_first() {
        assert_eq!(wksp_events(&[1, 2, 3, 4], 1, 9), vec![2]);
        assert_eq!(wksp_events(&[0, 50, 100], 10, 2), vec![0, 50]);
        assert_eq!(wksp_events(&[], 10, 2), Vec::<i64>::new());
    }

    #[test]
    fn memory_holds_events_at_or_before_each_frame() {
        let (index, memory) = event_columns(&[0, 1, 2, 3], &[1, 3]);
        assert_eq!(index, vec![None, Some(0), None, Some(1)]);
        assert_eq!(memory, vec![vec![], vec![1], vec![1], vec![1, 3]]);
    }
}
