//! Event-time error of post-processed events against the privileged ground truth.
//!
//! Truth events are the middle frames of the runs of consecutive `privileged.event` frames
//! (for PointGoal: `t_s`), or their first frames ([`TruthPoint::Onset`], what a rising-edge
//! rule's jitter is measured against). Detected events are the `event.memory` of an episode's last frame.
//! The i-th truth event is paired with the i-th detected event, in time order: the pair's
//! error is their distance in frames; unpaired truths are misses, unpaired detections are
//! spurious. `penalized` also counts each miss as an error of the episode's length, so that a
//! rule cannot look good by detecting nothing.

use arrow::array::{Array, AsArray, RecordBatch};
use arrow::datatypes::Int64Type;

use crate::core::batch;
use crate::core::error::{Error, Location, Result};
use crate::core::schema::{EVENT_MEMORY, PRIVILEGED_EVENT};
use crate::dataset::Dataset;

use super::wksp::{WkspEventsConfig, wksp_events};

/// Totals over episodes.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EventReport {
    /// Episodes seen.
    pub episodes: usize,
    /// Truth events over all episodes.
    pub truth_events: usize,
    /// Detected events over all episodes.
    pub detected_events: usize,
    /// Truth events paired with a detection.
    pub paired: usize,
    /// Pairs at exactly the right frame.
    pub exact: usize,
    /// Sum of |truth - detected| over pairs.
    pub abs_error_sum: f64,
    /// The episode length, summed over missed truth events.
    pub miss_penalty_sum: f64,
    /// Sum of detected - truth over pairs (None in reports written before it).
    #[serde(default)]
    pub signed_error_sum: Option<f64>,
    /// Sum of (detected - truth)² over pairs (None in reports written before it).
    #[serde(default)]
    pub squared_error_sum: Option<f64>,
}

/// Which frame of a true event's run of `privileged.event` frames is its time.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TruthPoint {
    /// The middle frame (the median rule's target).
    Middle,
    /// The first frame (a rising edge's).
    Onset,
}

impl EventReport {
    /// Adds one episode.
    pub fn push(&mut self, truth: &[i64], detected: &[i64], length: usize) {
        self.episodes += 1;
        self.truth_events += truth.len();
        self.detected_events += detected.len();
        for (t, d) in truth.iter().zip(detected) {
            self.paired += 1;
            self.exact += usize::from(t == d);
            self.abs_error_sum += (t - d).abs() as f64;
            *self.signed_error_sum.get_or_insert(0.0) += (d - t) as f64;
            *self.squared_error_sum.get_or_insert(0.0) += ((d - t) as f64).powi(2);
        }
        self.miss_penalty_sum += truth.len().saturating_sub(detected.len()) as f64 * length as f64;
    }

    /// Truth events without a detection.
    pub fn missed(&self) -> usize {
        self.truth_events - self.paired
    }
    /// Detections without a truth event.
    pub fn spurious(&self) -> usize {
        self.detected_events - self.paired
    }
    /// Mean |truth - detected| over pairs.
    pub fn mean_abs_error(&self) -> f64 {
        if self.paired == 0 { f64::NAN } else { self.abs_error_sum / self.paired as f64 }
    }
    /// The jitter of the detections: the standard deviation of detected - truth over pairs,
    /// which a constant lag does not enter (NaN below two pairs, or for a report written
    /// before the sums were kept).
    pub fn error_sd(&self) -> f64 {
        let (Some(signed), Some(squared)) = (self.signed_error_sum, self.squared_error_sum) else { return f64::NAN };
        if self.paired < 2 {
            return f64::NAN;
        }
        let n = self.paired as f64;
        let mean = signed / n;
        ((squared - n * mean * mean) / (n - 1.0)).max(0.0).sqrt()
    }

    /// Mean error per truth event, misses counted as the episode length.
    pub fn mean_penalized_error(&self) -> f64 {
        if self.truth_events == 0 { f64::NAN } else { (self.abs_error_sum + self.miss_penalty_sum) / self.truth_events as f64 }
    }

    /// Adds the episodes of a batch stream with `privileged.event` and `event.memory`.
    pub fn push_episode_batch(&mut self, frames: &RecordBatch) -> Result<()> {
        self.push_episode_batch_against(frames, TruthPoint::Middle)
    }

    /// [`EventReport::push_episode_batch`] with the true events at `point` of their runs.
    pub fn push_episode_batch_against(&mut self, frames: &RecordBatch, point: TruthPoint) -> Result<()> {
        let episode = batch::episode_of(frames)?;
        let loc = Location::default().episode(episode);
        let truth_col = frames
            .column_by_name(PRIVILEGED_EVENT)
            .and_then(|c| c.as_boolean_opt())
            .ok_or_else(|| Error::schema(loc.clone().column(PRIVILEGED_EVENT), "needed as ground truth for the event-time error"))?;
        let memory = frames
            .column_by_name(EVENT_MEMORY)
            .and_then(|c| c.as_list_opt::<i32>())
            .ok_or_else(|| Error::schema(loc.column(EVENT_MEMORY), "missing: run `wksp events` first"))?;
        let indices = batch::frame_indices(frames)?;
        let truth_frames: Vec<i64> = (0..frames.num_rows()).filter(|&r| truth_col.is_valid(r) && truth_col.value(r)).map(|r| indices[r]).collect();
        let truth = match point {
            TruthPoint::Middle => wksp_events(&truth_frames, &WkspEventsConfig::paper(1, usize::MAX)),
            TruthPoint::Onset => truth_frames.iter().enumerate().filter(|&(i, &f)| i == 0 || truth_frames[i - 1] != f - 1).map(|(_, &f)| f).collect(),
        };
        let detected: Vec<i64> = match frames.num_rows() {
            0 => Vec::new(),
            n => memory.value(n - 1).as_primitive::<Int64Type>().values().to_vec(),
        };
        self.push(&truth, &detected, frames.num_rows());
        Ok(())
    }

    /// The report over every episode of a dataset.
    pub fn of_dataset(dataset: &Dataset) -> Result<Self> {
        Self::of_dataset_against(dataset, TruthPoint::Middle)
    }

    /// The report over every episode of a dataset, the true events at `point` of their runs.
    pub fn of_dataset_against(dataset: &Dataset, point: TruthPoint) -> Result<Self> {
        let mut report = Self::default();
        for frames in dataset.read_episodes() {
            report.push_episode_batch_against(&frames?, point)?;
        }
        Ok(report)
    }

    /// A short human-readable summary.
    pub fn render(&self) -> String {
        format!(
            "event-time error: {:.3} frames mean over {} paired events ({} exact); {} missed, {} spurious, of {} true events in {} episodes; with misses counted as the episode length: {:.3}",
            self.mean_abs_error(),
            self.paired,
            self.exact,
            self.missed(),
            self.spurious(),
            self.truth_events,
            self.episodes,
            self.mean_penalized_error()
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_jitter_is_the_spread_of_the_signed_errors() {
        let mut report = EventReport::default();
        report.push(&[10, 50], &[13, 49], 100);
        report.push(&[30], &[36], 100);
        report.push(&[40, 80], &[41], 100);
        // Brute force over the pairs' detected - truth: 3, -1, 6, 1.
        let errors = [3.0f64, -1.0, 6.0, 1.0];
        let mean = errors.iter().sum::<f64>() / 4.0;
        let sd = (errors.iter().map(|e| (e - mean).powi(2)).sum::<f64>() / 3.0).sqrt();
        assert!((report.error_sd() - sd).abs() < 1e-12, "{} vs {sd}", report.error_sd());
        assert_eq!((report.paired, report.missed(), report.mean_abs_error()), (4, 1, 11.0 / 4.0));
        // A constant lag does not enter it.
        let mut lagged = EventReport::default();
        lagged.push(&[10, 50, 90], &[15, 55, 95], 100);
        assert_eq!(lagged.error_sd(), 0.0);
        assert!(EventReport::default().error_sd().is_nan());
        // A report written before the sums were kept has no jitter to tell.
        let old: EventReport =
            serde_json::from_str(r#"{"episodes":1,"truth_events":2,"detected_events":2,"paired":2,"exact":0,"abs_error_sum":4.0,"miss_penalty_sum":0.0}"#)
                .unwrap();
        assert!(old.error_sd().is_nan());
    }
}
