//! The Wksp event rule (paper appendix C.2): sort the positive frames, start a new segment where
//! the gap to the previous positive exceeds `min_event_separation_steps`, take the middle frame
//! of each segment, keep the first `max_events`.
//!
//! Beyond the paper, `min_segment_positives` (default 1: the paper's rule) drops segments of
//! fewer positive frames before the first `max_events` are kept: an isolated false positive
//! then neither becomes an event nor displaces a true one. A true event must then be answered
//! "yes" on that many labeled frames; PointGoal's one-frame event never is.
//!
//! Also beyond the paper, `vote_radius = r` (default 0: no vote, the paper's rule) first replaces
//! each labeled answer by the majority of the answers of the labeled frames within r of it in
//! frame order (2r + 1 answers, itself included; a tie, possible only at an episode's ends,
//! keeps its own answer). An isolated wrong answer is outvoted, in either direction, before
//! segments form; a true event inside an episode must be answered "yes" on more than r
//! consecutive labeled frames (at an episode's ends, where the window is cut, fewer can do).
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
    /// Drop segments of fewer positive frames (1: keep every segment, the paper's rule). Left
    /// out of the recorded configuration when 1, as before the field existed.
    #[serde(skip_serializing_if = "keeps_every_segment")]
    pub min_segment_positives: usize,
    /// Replace each labeled answer by the majority within this many labeled frames of it before
    /// segments form (0: no vote, the paper's rule; module docs). Left out of the recorded
    /// configuration when 0, as before the field existed.
    #[serde(skip_serializing_if = "no_vote")]
    pub vote_radius: usize,
}

fn keeps_every_segment(min_segment_positives: &usize) -> bool {
    *min_segment_positives == 1
}

fn no_vote(vote_radius: &usize) -> bool {
    *vote_radius == 0
}

impl Default for WkspEventsConfig {
    fn default() -> Self {
        Self::paper(20, 5)
    }
}

impl WkspEventsConfig {
    /// The paper's rule with these parameters: every segment kept, no vote.
    pub const fn paper(min_event_separation_steps: i64, max_events: usize) -> Self {
        Self { min_event_separation_steps, max_events, min_segment_positives: 1, vote_radius: 0 }
    }
}

/// The events of one episode from its positive frames (in any order, duplicates allowed).
///
/// ```
/// # use wksp_operators::stages::events::wksp::{WkspEventsConfig, wksp_events};
/// // Two runs of positives, 3..=7 and 40..=41, more than 20 frames apart.
/// let paper = WkspEventsConfig::paper(20, 5);
/// assert_eq!(wksp_events(&[3, 4, 5, 6, 7, 40, 41], &paper), vec![5, 40]);
/// // Segments of at least 3 positives: the run at 40 is dropped.
/// assert_eq!(wksp_events(&[3, 4, 5, 6, 7, 40, 41], &WkspEventsConfig { min_segment_positives: 3, ..paper }), vec![5]);
/// ```
///
/// The vote needs the negative answers too: see [`wksp_events_of_answers`]; this function
/// ignores `vote_radius`.
pub fn wksp_events(positives: &[i64], config: &WkspEventsConfig) -> Vec<i64> {
    let WkspEventsConfig { min_event_separation_steps, max_events, min_segment_positives, .. } = *config;
    let mut sorted = positives.to_vec();
    sorted.sort_unstable();
    sorted.dedup();
    let mut events = Vec::new();
    let mut start = 0;
    for i in 1..=sorted.len() {
        if i == sorted.len() || sorted[i] - sorted[i - 1] > min_event_separation_steps {
            let segment = &sorted[start..i];
            if !segment.is_empty() && segment.len() >= min_segment_positives {
                // The middle position; the lower one for an even count.
                events.push(segment[(segment.len() - 1) / 2]);
            }
            start = i;
        }
    }
    events.truncate(max_events);
    events
}

/// The events of one episode from its labeled answers `(frame, answer)`, one per frame, in any
/// order: the vote over neighbours when `vote_radius > 0`, then [`wksp_events`] of the positives.
///
/// ```
/// # use wksp_operators::stages::events::wksp::{WkspEventsConfig, wksp_events_of_answers};
/// // Labeled every 5th frame: a lone false "yes" at 10, a true event on 40..=60 with a lone "no" at 50.
/// let answers: Vec<(i64, bool)> = (0..14).map(|i| (5 * i, [2, 8, 9, 11, 12].contains(&i))).collect();
/// let paper = WkspEventsConfig::paper(10, 1);
/// assert_eq!(wksp_events_of_answers(&answers, &paper), vec![10]);
/// assert_eq!(wksp_events_of_answers(&answers, &WkspEventsConfig { vote_radius: 1, ..paper }), vec![50]);
/// ```
pub fn wksp_events_of_answers(answers: &[(i64, bool)], config: &WkspEventsConfig) -> Vec<i64> {
    let mut sorted = answers.to_vec();
    sorted.sort_unstable();
    sorted.dedup();
    let positives: Vec<i64> = vote(&sorted, config.vote_radius).into_iter().filter(|(_, yes)| *yes).map(|(frame, _)| frame).collect();
    wksp_events(&positives, config)
}

/// Each answer of `answers` (sorted by frame) replaced by the majority of the answers within
/// `radius` positions of it, itself included; a tie keeps its own answer (module docs).
pub fn vote(answers: &[(i64, bool)], radius: usize) -> Vec<(i64, bool)> {
    if radius == 0 {
        return answers.to_vec();
    }
    // yes_before[i]: the "yes" answers among the first i.
    let yes_before: Vec<usize> = std::iter::once(0)
        .chain(answers.iter().scan(0, |n, (_, yes)| {
            *n += *yes as usize;
            Some(*n)
        }))
        .collect();
    answers
        .iter()
        .enumerate()
        .map(|(i, &(frame, own))| {
            let (lo, hi) = (i.saturating_sub(radius), (i + radius + 1).min(answers.len()));
            let (yes, all) = (yes_before[hi] - yes_before[lo], hi - lo);
            (frame, if 2 * yes == all { own } else { 2 * yes > all })
        })
        .collect()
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
        if self.min_segment_positives == 0 {
            return Err(Error::Config("wksp rule: min_segment_positives must be at least 1 (1: every segment, the paper's rule)".into()));
        }
        if self.vote_radius > MAX_VOTE_RADIUS {
            return Err(Error::Config(format!(
                "wksp rule: vote_radius {} is above {MAX_VOTE_RADIUS} labeled frames; a vote that wide erases whole events",
                self.vote_radius
            )));
        }
        let output = super::output_schema(input, "events (wksp)")?;
        Ok(Box::new(WholeEpisodes::new(WkspEvents { config: *self, output }, input)))
    }
}

/// The widest vote accepted.
pub const MAX_VOTE_RADIUS: usize = 50;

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
        let events = wksp_events_of_answers(&super::answers(&frames)?, &self.config);
        let (index, memory) = event_columns(batch::frame_indices(&frames)?, &events);
        super::with_event_columns(&frames, &self.output, index, memory)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rule(min_event_separation_steps: i64, max_events: usize) -> WkspEventsConfig {
        WkspEventsConfig::paper(min_event_separation_steps, max_events)
    }

    #[test]
    fn the_vote_takes_the_majority_of_its_neighbours_and_keeps_ties() {
        let answers = |bits: &[u8]| -> Vec<(i64, bool)> { bits.iter().enumerate().map(|(i, &b)| (10 * i as i64, b == 1)).collect() };
        let bits = |voted: Vec<(i64, bool)>| -> Vec<u8> { voted.into_iter().map(|(_, yes)| yes as u8).collect() };
        // Radius 1: a lone "yes" and a lone "no" are outvoted; the ends tie and keep their own.
        assert_eq!(bits(vote(&answers(&[1, 0, 0, 1, 0, 0, 1, 1, 0, 1, 1, 1]), 1)), vec![1, 0, 0, 0, 0, 0, 1, 1, 1, 1, 1, 1]);
        // Radius 2 over a run of three "yes": kept whole.
        assert_eq!(bits(vote(&answers(&[0, 0, 0, 1, 1, 1, 0, 0, 0]), 2)), vec![0, 0, 0, 1, 1, 1, 0, 0, 0]);
        // Brute force: every answer against its window, for random answers and radii.
        let mut state = 12345u64;
        for radius in 0..4 {
            let random: Vec<u8> = (0..40)
                .map(|_| {
                    state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                    (state >> 63) as u8
                })
                .collect();
            let voted = bits(vote(&answers(&random), radius));
            for i in 0..random.len() {
                let window = &random[i.saturating_sub(radius)..(i + radius + 1).min(random.len())];
                let yes = window.iter().filter(|&&b| b == 1).count();
                let expected = if 2 * yes == window.len() { random[i] } else { (2 * yes > window.len()) as u8 };
                assert_eq!(voted[i], expected, "radius {radius}, answer {i}");
            }
        }
        assert!(WkspEventsConfig { vote_radius: MAX_VOTE_RADIUS + 1, ..rule(5, 2) }.build(&std::sync::Arc::new(arrow::datatypes::Schema::empty())).is_err());
        assert!(rule(5, 2).config_json().unwrap()["wksp"].get("vote_radius").is_none());
    }

    #[test]
    fn short_segments_are_dropped_before_the_first_events_are_kept() {
        // An isolated positive at 2 would be the first of 2 events and displace the one at 60.
        let positives = [2, 30, 31, 32, 60, 61];
        assert_eq!(wksp_events(&positives, &rule(5, 2)), vec![2, 31]);
        assert_eq!(wksp_events(&positives, &WkspEventsConfig { min_segment_positives: 2, ..rule(5, 2) }), vec![31, 60]);
        assert!(WkspEventsConfig { min_segment_positives: 0, ..rule(5, 2) }.build(&std::sync::Arc::new(arrow::datatypes::Schema::empty())).is_err());
        // The recorded configuration of the paper's rule is the one from before the field.
        assert!(rule(5, 2).config_json().unwrap()["wksp"].get("min_segment_positives").is_none());
    }

    #[test]
    fn segments_split_only_on_gaps_larger_than_the_separation() {
        // Gap of exactly 2 joins, gap of 3 splits.
        assert_eq!(wksp_events(&[10, 12, 15], &rule(2, 9)), vec![10, 15]);
        assert_eq!(wksp_events(&[12, 10, 15, 10], &rule(3, 9)), vec![12]);
    }

    #[test]
    fn even_segments_take_the_lower_middle_and_max_events_keeps_the_first() {
        assert_eq!(wksp_events(&[1, 2, 3, 4], &rule(1, 9)), vec![2]);
        assert_eq!(wksp_events(&[0, 50, 100], &rule(10, 2)), vec![0, 50]);
        assert_eq!(wksp_events(&[], &rule(10, 2)), Vec::<i64>::new());
    }

    #[test]
    fn memory_holds_events_at_or_before_each_frame() {
        let (index, memory) = event_columns(&[0, 1, 2, 3], &[1, 3]);
        assert_eq!(index, vec![None, Some(0), None, Some(1)]);
        assert_eq!(memory, vec![vec![], vec![1], vec![1], vec![1, 3]]);
    }
}
