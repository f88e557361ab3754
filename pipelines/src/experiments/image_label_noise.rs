//! CubeDrop under noisy oracle labels, with the paper's CubeDrop labeling parameters (appendix
//! C): the event-time error of the Wksp and Keyframe rules, and the recall of the salient sets
//! each rule's events give against the sets of clean labels and exact points.
//!
//! ```text
//! collect (64x64) -> tokenize (built-in) -> label (FP = FN = rate) -> events (rule) -> point (jitter, drops) -> salient
//! ```
//! Point noise grows with the label noise: pixel jitter `2 * rate / 0.1`, drop rate `rate`.
//!
//! # Output
//! ```text
//! DIR/demos/, DIR/truth/, DIR/noise-{rate}-{rule}/   datasets (LeRobot v3)
//! DIR/report.json, DIR/report.md
//! ```

use std::path::{Path, PathBuf};

use arrow::array::{AsArray, RecordBatch};
use arrow::datatypes::{Int8Type, Int32Type};
use serde::{Deserialize, Serialize};
use wksp_operators::dataset::Dataset;
use wksp_operators::stages::events::report::EventReport;
use wksp_operators::stages::label::{OracleLabelerConfig, OraclePointerConfig, PointConfig, PointerConfig};
use wksp_operators::stages::salient::{SALIENT_KIND, SALIENT_PATCH, SalientSetsConfig};
use wksp_operators::stages::tokenize::TokenizeConfig;
use wksp_operators::tasks::cube_drop::{CubeDropConfig, LABELING};
use wksp_operators::{Error, Location, Result};

use super::{Log, check_rates, pipeline, write_report};
use crate::config::{CollectConfig, EventsConfig, LabelConfig, SourceConfig, StageConfig, TaskConfig};

/// The experiment's parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImageLabelNoiseConfig {
    /// Expert demos.
    pub episodes: usize,
    /// Cubes each demo puts in the bowl (the paper: 5).
    pub target: usize,
    /// Camera image side in pixels.
    pub image_size: usize,
    /// Label noise rates (false positive = false negative).
    pub noise_rates: Vec<f64>,
    /// Most members of a salient set.
    pub salient_max_size: usize,
    /// Worker threads of each pipeline.
    pub workers: usize,
}

impl Default for ImageLabelNoiseConfig {
    fn default() -> Self {
        Self { episodes: 20, target: 5, image_size: 64, noise_rates: vec![0.0, 0.05, 0.1, 0.2], salient_max_size: 8, workers: 2 }
    }
}

/// One (noise rate, rule) result.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ImageLabelNoiseRow {
    /// False positive = false negative rate of the labels (and the points' drop rate).
    pub noise_rate: f64,
    /// Pixel jitter of the points.
    pub jitter_px: f64,
    /// The event rule.
    pub rule: String,
    /// The rule's events against the truth.
    pub events: EventReport,
    /// Micro-averaged recall of the salient members against the clean sets ([`salient_recall`]);
    /// None when the clean sets are empty.
    pub salient_recall: Option<f64>,
}

/// The experiment's report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ImageLabelNoiseReport {
    /// The configuration.
    pub config: ImageLabelNoiseConfig,
    /// One row per noise rate and rule.
    pub rows: Vec<ImageLabelNoiseRow>,
}

/// Runs the experiment into `out` and writes its report there.
pub fn run_image_label_noise(config: &ImageLabelNoiseConfig, out: &Path, log: Log) -> Result<ImageLabelNoiseReport> {
    check_rates("image-label-noise", &config.noise_rates)?;
    let mut task = CubeDropConfig { target: config.target, ..Default::default() };
    task.station.image_size = config.image_size;
    let collect = SourceConfig::Collect(CollectConfig { task: TaskConfig::CubeDrop(task), episodes: config.episodes, seed: 1 });
    let demos = pipeline(config.workers, collect, vec![StageConfig::Tokenize(TokenizeConfig::default())], out.join("demos"))?;
    log(&format!("collected and tokenized {} CubeDrop demos at {}x{}", config.episodes, config.image_size, config.image_size));
    let rules = [("wksp", EventsConfig::Wksp(LABELING.wksp)), ("keyframe", EventsConfig::Keyframe(LABELING.keyframe))];
    let run_cell = |name: &str, rate: f64, rule: &EventsConfig, jitter_px: f64| -> Result<PathBuf> {
        let label = OracleLabelerConfig {
            false_positive_rate: rate,
            false_negative_rate: rate,
            sample_rate: LABELING.sample_rate,
            seed: 7,
            burst_frames: 1,
            ..Default::default()
        };
        let point = PointConfig {
            pointer: PointerConfig::Oracle(OraclePointerConfig { jitter_px, drop_rate: rate, seed: 7 }),
            tracking_interval: LABELING.tracking_interval,
            ..Default::default()
        };
        let salient = SalientSetsConfig { max_size: config.salient_max_size, ..Default::default() };
        let stages =
            vec![StageConfig::Label(LabelConfig::Oracle(label)), StageConfig::Events(rule.clone()), StageConfig::Point(point), StageConfig::Salient(salient)];
        pipeline(config.workers, SourceConfig::Dataset { path: demos.clone() }, stages, out.join(name))
    };
    let truth = Dataset::open(&run_cell("truth", 0.0, &rules[0].1, 0.0)?)?;
    let mut rows = Vec::new();
    for &rate in &config.noise_rates {
        for (rule, events) in &rules {
            let jitter_px = 2.0 * rate / 0.1;
            let found = Dataset::open(&run_cell(&format!("noise-{rate}-{rule}"), rate, events, jitter_px)?)?;
            let row = ImageLabelNoiseRow {
                noise_rate: rate,
                jitter_px,
                rule: rule.to_string(),
                events: EventReport::of_dataset(&found)?,
                salient_recall: salient_recall(&found, &truth)?,
            };
            log(&format!(
                "noise {rate}, {rule}: {:.2} frames mean event-time error, salient recall {}",
                row.events.mean_abs_error(),
                recall_text(row.salient_recall)
            ));
            rows.push(row);
        }
    }
    let report = ImageLabelNoiseReport { config: config.clone(), rows };
    write_report(out, &report, &report.to_markdown())?;
    Ok(report)
}

/// Micro-averaged recall of `found`'s salient members against `truth`'s: the share of the
/// truth sets' members (kind, patch) that the same frame's set in `found` holds, matched as
/// multisets, over all frames of all episodes (None when the truth has no members).
pub fn salient_recall(found: &Dataset, truth: &Dataset) -> Result<Option<f64>> {
    if found.episodes().len() != truth.episodes().len() {
        return Err(Error::data(
            Location::file(found.root()),
            format!("{} episodes, the truth {}: compare datasets of the same demos", found.episodes().len(), truth.episodes().len()),
        ));
    }
    let (mut hit, mut total) = (0usize, 0usize);
    for (f, t) in found.read_episodes().zip(truth.read_episodes()) {
        let (f, t) = (salient_members(&f?, found.root())?, salient_members(&t?, truth.root())?);
        for (mut have, want) in f.into_iter().zip(t) {
            total += want.len();
            for m in want {
                if let Some(i) = have.iter().position(|h| *h == m) {
                    have.swap_remove(i);
                    hit += 1;
                }
            }
        }
    }
    Ok((total > 0).then(|| hit as f64 / total as f64))
}

/// Each frame's salient members as (kind, patch).
fn salient_members(frames: &RecordBatch, root: &Path) -> Result<Vec<Vec<(i8, i32)>>> {
    let list = |name: &str| {
        frames
            .column_by_name(name)
            .and_then(|c| c.as_list_opt::<i32>())
            .ok_or_else(|| Error::schema(Location::file(root).column(name), "missing: run `wksp salient` first"))
    };
    let (kinds, patches) = (list(SALIENT_KIND)?, list(SALIENT_PATCH)?);
    (0..frames.num_rows())
        .map(|r| {
            let (k, p) = (kinds.value(r), patches.value(r));
            let (k, p) = (k.as_primitive_opt::<Int8Type>(), p.as_primitive_opt::<Int32Type>());
            match (k, p) {
                (Some(k), Some(p)) => Ok(k.values().iter().copied().zip(p.values().iter().copied()).collect()),
                _ => Err(Error::schema(Location::file(root).column(SALIENT_PATCH), "salient.kind must hold int8 and salient.patch int32")),
            }
        })
        .collect()
}

fn recall_text(recall: Option<f64>) -> String {
    recall.map_or_else(|| "-".to_string(), |r| format!("{r:.3}"))
}

impl ImageLabelNoiseReport {
    /// The table of the README's image-label-noise section.
    pub fn to_markdown(&self) -> String {
        let c = &self.config;
        let mut s = format!(
            "# Event rules and salient sets under label noise (CubeDrop)\n\n{} expert demos ({} cubes) at {}x{}, built-in backbone tokens, oracle labels (sample rate {}), points on the patch grid; the paper's CubeDrop parameters.\n\n",
            c.episodes, c.target, c.image_size, c.image_size, LABELING.sample_rate
        );
        s.push_str("| FP = FN rate | point jitter (px), drop rate | rule | mean event-time error (frames) | missed | spurious | error, misses = episode length | salient-set recall |\n|---|---|---|---|---|---|---|---|\n");
        for r in &self.rows {
            let e = &r.events;
            s.push_str(&format!(
                "| {} | {:.0}, {} | {} | {:.2} | {} | {} | {:.2} | {} |\n",
                r.noise_rate,
                r.jitter_px,
                r.noise_rate,
                r.rule,
                e.mean_abs_error(),
                e.missed(),
                e.spurious(),
                e.mean_penalized_error(),
                recall_text(r.salient_recall)
            ));
        }
        if let Some(first) = self.rows.first() {
            s.push_str(&format!(
                "\nTruth events: the middle frames of the runs of privileged.event ({} in {} episodes). Recall: the share of the clean sets' members (kind, patch) that each frame's set holds, over all frames.\n",
                first.events.truth_events, first.events.episodes
            ));
        }
        s
    }
}
