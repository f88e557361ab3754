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
//! A VLM also errs where the event is: it sees it begin a little early or late, and keeps
//! seeing it after it ended. `shift_frames = S > 0` moves each true "yes" segment (a maximal
//! run of frames whose truth is "yes"), start and end together, by round(N(0, S²)) frames;
//! `stretch_frames = K > 0` extends its end by a uniform whole number of frames in 0..=K.
//! Both are drawn once per segment from (seed, episode, the segment's first true frame), on
//! their own streams; the flips above then apply to the moved answers. A segment moved
//! outside the episode is lost, as a VLM that never saw the event.
//!
//! # State
//! Stateless per frame, unless `shift_frames` or `stretch_frames` is set: the moved segments
//! need the truth of other frames, so the stage then holds each episode until it ends
//! ([`WholeEpisodes`]).

use std::sync::Arc;

use arrow::array::{AsArray, BooleanArray, RecordBatch};
use arrow::datatypes::{DataType, Field, SchemaRef};
use serde::{Deserialize, Serialize};

use super::{mix, uniform};
use crate::core::batch;
use crate::core::error::{Error, Result};
use crate::core::op::{BatchOp, EpisodeKernel, Stage, WholeEpisodes};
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
    /// Standard deviation, in frames, of each true "yes" segment's shift (module docs; 0:
    /// none, and left out of the recorded configuration).
    #[serde(skip_serializing_if = "is_zero")]
    pub shift_frames: f64,
    /// Most frames each true "yes" segment's end is stretched by (module docs; 0: none, and
    /// left out of the recorded configuration).
    #[serde(skip_serializing_if = "is_zero")]
    pub stretch_frames: usize,
}

fn independent(burst_frames: &usize) -> bool {
    *burst_frames == 1
}

fn is_zero<T: Default + PartialEq>(value: &T) -> bool {
    *value == T::default()
}

/// Stream tags of the segment draws, apart from the flips' (seed, episode, frame).
const SHIFT_STREAM: u64 = 0x0053_4849_4654;
const STRETCH_STREAM: u64 = 0x0053_5452_4554_4348;

impl Default for OracleLabelerConfig {
    fn default() -> Self {
        Self { false_positive_rate: 0.0, false_negative_rate: 0.0, sample_rate: 1, seed: 0, burst_frames: 1, shift_frames: 0.0, stretch_frames: 0 }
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
        if !(self.shift_frames.is_finite() && self.shift_frames >= 0.0) {
            return Err(Error::Config(format!("oracle labeler: shift_frames must be a standard deviation of at least 0 frames, got {}", self.shift_frames)));
        }
        Ok(())
    }

    /// Whether the answers move true segments, and so need whole episodes.
    pub fn moves_segments(&self) -> bool {
        self.shift_frames > 0.0 || self.stretch_frames > 0
    }

    /// The frames `[start, end)` a true "yes" segment `[start, end)` of `episode` is answered
    /// "yes" on, before flips (module docs).
    pub fn moved_segment(&self, episode: i64, start: i64, end: i64) -> (i64, i64) {
        let shift = if self.shift_frames > 0.0 {
            // Box-Muller from two counter-based uniforms.
            let stream = mix(self.seed, SHIFT_STREAM, 0);
            let (u1, u2) = (uniform(stream, episode as u64, 2 * start as u64), uniform(stream, episode as u64, 2 * start as u64 + 1));
            let normal = (-2.0 * (1.0 - u1).ln()).sqrt() * (std::f64::consts::TAU * u2).cos();
            (self.shift_frames * normal).round() as i64
        } else {
            0
        };
        let stretch = (uniform(mix(self.seed, STRETCH_STREAM, 0), episode as u64, start as u64) * (self.stretch_frames + 1) as f64) as i64;
        (start + shift, end + shift + stretch)
    }

    /// The answers to one episode's frames (`frames` in order, `truth` null where unknown):
    /// null on frames not sampled or without a truth, else the noisy answer.
    pub fn answer_episode(&self, episode: i64, frames: &[i64], truth: &[Option<bool>]) -> Vec<Option<bool>> {
        let mut said: Vec<Option<bool>> = truth.to_vec();
        if self.moves_segments() {
            let mut moved = Vec::new();
            let mut r = 0;
            while r < frames.len() {
                if truth[r] == Some(true) {
                    let start = r;
                    while r < frames.len() && truth[r] == Some(true) {
                        r += 1;
                    }
                    moved.push(self.moved_segment(episode, frames[start], frames[r - 1] + 1));
                } else {
                    r += 1;
                }
            }
            for (answer, &f) in said.iter_mut().zip(frames) {
                if answer.is_some() {
                    *answer = Some(moved.iter().any(|&(a, b)| a <= f && f < b));
                }
            }
        }
        frames.iter().zip(said).map(|(&f, truth)| truth.filter(|_| f.rem_euclid(self.sample_rate as i64) == 0).map(|t| self.answer(t, episode, f))).collect()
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
        let labeler = OracleLabeler { config: self.clone(), output };
        Ok(if self.moves_segments() { Box::new(WholeEpisodes::new(labeler, input)) } else { Box::new(labeler) })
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
        if frames.num_rows() == 0 {
            // No episode to name: an empty batch passes with an empty label column.
            return Ok(vec![self.with_labels(frames, BooleanArray::from(Vec::<Option<bool>>::new()))?]);
        }
        let episode = batch::episode_of(&frames)?;
        Ok(vec![self.label(frames, episode)?])
    }
}

impl OracleLabeler {
    /// One episode's frames (a part of it, unless segments move) with their answers.
    fn label(&self, frames: RecordBatch, episode: i64) -> Result<RecordBatch> {
        let indices: Vec<i64> = batch::i64_column(&frames, FRAME_INDEX)?.values().to_vec();
        let truth: Vec<Option<bool>> = frames
            .column_by_name(PRIVILEGED_EVENT)
            .map(|c| c.as_boolean().iter().collect())
            .ok_or_else(|| Error::Internal(format!("label (oracle): episode {episode}: {PRIVILEGED_EVENT} vanished after the plan validated it")))?;
        let labels: BooleanArray = self.config.answer_episode(episode, &indices, &truth).into_iter().collect();
        self.with_labels(frames, labels)
    }

    fn with_labels(&self, frames: RecordBatch, labels: BooleanArray) -> Result<RecordBatch> {
        let mut columns = frames.columns().to_vec();
        columns.push(Arc::new(labels));
        Ok(RecordBatch::try_new(self.output.clone(), columns)?)
    }
}

/// With moved segments: one whole episode at a time.
impl EpisodeKernel for OracleLabeler {
    fn name(&self) -> &'static str {
        "OracleLabeler"
    }
    fn output_schema(&self) -> SchemaRef {
        self.output.clone()
    }
    fn episode(&mut self, frames: RecordBatch, episode: i64) -> Result<RecordBatch> {
        self.label(frames, episode)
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

    /// The first run of "yes" answers: (start frame, length).
    fn first_run(answers: &[Option<bool>]) -> Option<(i64, i64)> {
        let start = answers.iter().position(|a| *a == Some(true))?;
        let length = answers[start..].iter().take_while(|a| **a == Some(true)).count();
        Some((start as i64, length as i64))
    }

    #[test]
    fn segments_shift_by_a_gaussian_and_stretch_by_a_uniform_number_of_frames() {
        let frames: Vec<i64> = (0..300).collect();
        let truth: Vec<Option<bool>> = frames.iter().map(|f| Some((100..120).contains(f))).collect();
        let shifted = OracleLabelerConfig { shift_frames: 4.0, seed: 3, ..Default::default() };
        let shifts: Vec<f64> = (0..4000)
            .map(|e| {
                let (start, length) = first_run(&shifted.answer_episode(e, &frames, &truth)).unwrap();
                assert_eq!(length, 20, "episode {e}: a shift keeps the segment's length");
                (start - 100) as f64
            })
            .collect();
        let mean = shifts.iter().sum::<f64>() / shifts.len() as f64;
        let sd = (shifts.iter().map(|d| (d - mean).powi(2)).sum::<f64>() / shifts.len() as f64).sqrt();
        assert!(mean.abs() < 0.2 && (sd - 4.0).abs() < 0.2, "shift mean {mean}, sd {sd}");
        let stretched = OracleLabelerConfig { stretch_frames: 10, seed: 3, ..Default::default() };
        let extra: Vec<i64> = (0..4000)
            .map(|e| {
                let (start, length) = first_run(&stretched.answer_episode(e, &frames, &truth)).unwrap();
                assert_eq!(start, 100, "episode {e}: a stretch keeps the onset");
                length - 20
            })
            .collect();
        let mean = extra.iter().sum::<i64>() as f64 / extra.len() as f64;
        assert!(*extra.iter().min().unwrap() == 0 && *extra.iter().max().unwrap() == 10 && (mean - 5.0).abs() < 0.2, "stretch mean {mean}");
        // Without moved segments the episode's answers are the per-frame ones, null where no truth.
        let mut unknown = truth.clone();
        unknown[7] = None;
        let flips = OracleLabelerConfig { false_positive_rate: 0.1, sample_rate: 2, seed: 3, ..Default::default() };
        let answers = flips.answer_episode(5, &frames, &unknown);
        for (f, a) in answers.iter().enumerate() {
            let expected = (f % 2 == 0 && f != 7).then(|| flips.answer(truth[f].unwrap(), 5, f as i64));
            assert_eq!(*a, expected, "frame {f}");
        }
        assert!(OracleLabelerConfig { shift_frames: -1.0, ..Default::default() }.validate().is_err());
        assert!(flips.config_json().unwrap()["oracle"].get("shift_frames").is_none());
        assert_eq!(shifted.config_json().unwrap()["oracle"]["shift_frames"], 4.0);
    }

    #[test]
    fn the_stage_holds_an_episode_whose_segments_move_until_it_ends() {
        use arrow::array::Int64Array;
        use arrow::datatypes::Schema;
        let input: SchemaRef = Arc::new(Schema::new(vec![
            Field::new(EPISODE_INDEX, DataType::Int64, false),
            Field::new(FRAME_INDEX, DataType::Int64, false),
            Field::new(PRIVILEGED_EVENT, DataType::Boolean, true),
        ]));
        let part = |frames: std::ops::Range<i64>| {
            let truth: BooleanArray = frames.clone().map(|f| Some((30..40).contains(&f))).collect();
            RecordBatch::try_new(
                input.clone(),
                vec![Arc::new(Int64Array::from(vec![2; frames.clone().count()])), Arc::new(Int64Array::from_iter_values(frames)), Arc::new(truth)],
            )
            .unwrap()
        };
        let config = OracleLabelerConfig { shift_frames: 6.0, stretch_frames: 3, seed: 1, ..Default::default() };
        let mut op = config.build(&input).unwrap();
        assert!(op.process(part(0..35)).unwrap().is_empty() && op.process(part(35..80)).unwrap().is_empty());
        let out = op.end_episode(2).unwrap();
        let labels: Vec<Option<bool>> = out[0].column_by_name(LABEL_EVENT).unwrap().as_boolean().iter().collect();
        let truth: Vec<Option<bool>> = (0..80).map(|f| Some((30..40).contains(&f))).collect();
        assert_eq!(labels, config.answer_episode(2, &(0..80).collect::<Vec<_>>(), &truth));
        let (start, end) = config.moved_segment(2, 30, 40);
        assert_eq!(first_run(&labels), Some((start.max(0), end.min(80) - start.max(0))));
        // Without moved segments, each batch is answered as it comes.
        assert_eq!(OracleLabelerConfig::default().build(&input).unwrap().process(part(0..35)).unwrap().len(), 1);
    }
}
