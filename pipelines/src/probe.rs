//! The memory probe: how well a feature column tells an episode's hidden variable at each time
//! offset from the episode's first event. A workspace model that remembers keeps the accuracy
//! high after the event; the camera's tokens show the variable only while it is in view.
//!
//! # In
//! A dataset with
//! - one or more feature columns: float vectors or tensors (`workspace.token`,
//!   `tokens.global`, `observation.state`), each probed on its own, flattened per frame; or
//!   `pooled:RUN`, what the baseline policy run RUN's image pooler makes of each frame's tokens
//!   (its view of the camera: can a Keyframe policy read the variable from its keyframe?);
//! - the target: a scalar column constant within each episode, each distinct value a class
//!   (BalanceBar's `privileged.com_offset`, DrawerRecall's drawer);
//! - the anchor: a bool column whose first true frame is offset 0 (`privileged.event`).
//!   Episodes without a true frame are left out and counted.
//!
//! # Out
//! [`ProbeReport`]: per feature column and offset, the held-out accuracy of a ridge classifier
//! (one-hot targets, features standardized on the training folds, folds by episode, so no
//! episode is seen in training and test) and the chance rate (the most frequent class).

use std::collections::BTreeMap;
use std::path::Path;

use arrow::array::{Array, AsArray, RecordBatch};
use arrow::datatypes::{DataType, Float32Type, Float64Type, Int64Type};
use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};
use wksp_operators::core::error::Location;
use wksp_operators::dataset::Dataset;
use wksp_operators::learn::policy::train::TrainedPolicy;
use wksp_operators::{Error, Result};

/// A feature `pooled:RUN`: the policy run RUN's pooled view of each frame (module docs).
pub const POOLED: &str = "pooled:";

/// Probe parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ProbeConfig {
    /// Feature columns, each probed on its own.
    pub features: Vec<String>,
    /// The hidden variable: a scalar column, constant within an episode.
    pub target: String,
    /// Offset 0 is this bool column's first true frame.
    pub anchor: String,
    /// Offsets from the anchor, in frames: `from`, `from + step`, ... up to `to`.
    pub from: i64,
    /// Last offset (inclusive).
    pub to: i64,
    /// Offset step.
    pub step: usize,
    /// Folds by episode (episode `i` of the probe is in fold `i % folds`).
    pub folds: usize,
    /// Ridge penalty on the kernel `X X^T / d` of standardized features.
    pub ridge: f64,
}

impl Default for ProbeConfig {
    fn default() -> Self {
        Self {
            features: vec!["workspace.token".into()],
            target: "privileged.com_offset".into(),
            anchor: "privileged.event".into(),
            from: -20,
            to: 100,
            step: 10,
            folds: 5,
            ridge: 1.0,
        }
    }
}

/// The probe at one offset.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ProbePoint {
    /// Frames after the anchor.
    pub offset: i64,
    /// Episodes long enough to have this frame.
    pub episodes: usize,
    /// Held-out accuracy per feature column, in [`ProbeConfig::features`] order (None with
    /// fewer than two episodes per fold).
    pub accuracy: Vec<Option<f64>>,
    /// The most frequent class's share of those episodes.
    pub chance: f64,
}

/// The probe's result.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ProbeReport {
    /// The dataset probed.
    pub dataset: String,
    /// The parameters.
    pub config: ProbeConfig,
    /// Classes (the target's distinct values) with their episode counts.
    pub classes: BTreeMap<String, usize>,
    /// Episodes left out: no anchor frame.
    pub without_anchor: usize,
    /// One row per offset.
    pub points: Vec<ProbePoint>,
}

/// One episode's rows at the probed offsets.
struct EpisodeRows {
    class: usize,
    /// Per offset, per feature: the frame's flattened features (None past the episode's ends).
    rows: Vec<Option<Vec<Vec<f32>>>>,
}

/// Runs the probe on the dataset at `root`.
pub fn probe(root: &Path, config: &ProbeConfig) -> Result<ProbeReport> {
    if config.features.is_empty() || config.step == 0 || config.folds < 2 || config.to < config.from || !(config.ridge > 0.0 && config.ridge.is_finite()) {
        return Err(Error::Config(format!(
            "probe: needs at least one feature column, step >= 1, folds >= 2, to >= from and a positive finite ridge; got {config:?}"
        )));
    }
    let dataset = Dataset::open(root)?;
    // The policies of `pooled:RUN` features, loaded once.
    let pooled: Vec<Option<TrainedPolicy>> = config
        .features
        .iter()
        .map(|f| {
            let load = |run: &str| {
                let policy = TrainedPolicy::load(Path::new(run))?;
                if policy.pooler.is_none() {
                    return Err(Error::Config(format!(
                        "probe feature {f}: the policy has no image pooler to pool frames with (trained without --image-pooler)"
                    )));
                }
                Ok(policy)
            };
            f.strip_prefix(POOLED).map(load).transpose()
        })
        .collect::<Result<_>>()?;
    let offsets: Vec<i64> = (config.from..=config.to).step_by(config.step).collect();
    let mut class_names: Vec<String> = Vec::new();
    let mut episodes = Vec::new();
    let mut without_anchor = 0;
    for batch in dataset.read_episodes() {
        let batch = batch?;
        let episode = wksp_operators::core::batch::episode_of(&batch)?;
        let loc = Location::file(root).episode(episode);
        let Some(anchor) = first_true(&batch, &config.anchor, &loc)? else {
            without_anchor += 1;
            continue;
        };
        let class = episode_class(&batch, &config.target, &loc)?;
        let class = class_names.iter().position(|c| *c == class).unwrap_or_else(|| {
            class_names.push(class);
            class_names.len() - 1
        });
        let features: Vec<(Vec<f32>, usize)> =
            config.features.iter().zip(&pooled).map(|(f, policy)| feature_rows(&batch, f, policy.as_ref(), &loc)).collect::<Result<_>>()?;
        let rows = offsets
            .iter()
            .map(|&o| {
                let frame = anchor as i64 + o;
                (0..batch.num_rows() as i64)
                    .contains(&frame)
                    .then(|| features.iter().map(|(values, width)| values[frame as usize * width..(frame as usize + 1) * width].to_vec()).collect())
            })
            .collect();
        episodes.push(EpisodeRows { class, rows });
    }
    if class_names.len() < 2 {
        return Err(Error::data(
            Location::file(root).column(&config.target),
            format!("the probe needs at least two classes among the episodes with an anchor frame, found {}", class_names.len()),
        ));
    }
    let mut classes = BTreeMap::new();
    for e in &episodes {
        *classes.entry(class_names[e.class].clone()).or_insert(0) += 1;
    }
    let points = offsets
        .iter()
        .enumerate()
        .map(|(k, &offset)| {
            let present: Vec<&EpisodeRows> = episodes.iter().filter(|e| e.rows[k].is_some()).collect();
            let labels: Vec<usize> = present.iter().map(|e| e.class).collect();
            let accuracy = (0..config.features.len())
                .map(|f| {
                    let rows: Vec<&[f32]> = present.iter().filter_map(|e| e.rows[k].as_ref().map(|r| r[f].as_slice())).collect();
                    held_out_accuracy(&rows, &labels, class_names.len(), config.folds, config.ridge)
                })
                .collect();
            ProbePoint { offset, episodes: present.len(), accuracy, chance: chance(&labels, class_names.len()) }
        })
        .collect();
    Ok(ProbeReport { dataset: root.display().to_string(), config: config.clone(), classes, without_anchor, points })
}

/// One episode's rows of the feature `name`, flattened per frame, and their width: the
/// column's values, or with `policy` (a `pooled:RUN` feature) its pooled view of each frame.
pub fn feature_rows(batch: &RecordBatch, name: &str, policy: Option<&TrainedPolicy>, loc: &Location) -> Result<(Vec<f32>, usize)> {
    match policy {
        Some(policy) => policy.pooled_observations(batch),
        None => float_rows(batch, name, loc),
    }
}

/// The most frequent class's share (0 for no samples).
fn chance(labels: &[usize], classes: usize) -> f64 {
    let mut counts = vec![0usize; classes];
    for &l in labels {
        counts[l] += 1;
    }
    counts.iter().max().map_or(0.0, |&m| m as f64 / labels.len().max(1) as f64)
}

/// Accuracy of a kernel ridge classifier over folds by sample position (None with fewer than
/// two samples per fold).
pub fn held_out_accuracy(rows: &[&[f32]], labels: &[usize], classes: usize, folds: usize, ridge: f64) -> Option<f64> {
    let n = rows.len();
    if n < 2 * folds {
        return None;
    }
    let mut correct = 0;
    for fold in 0..folds {
        let train: Vec<usize> = (0..n).filter(|i| i % folds != fold).collect();
        let test: Vec<usize> = (0..n).filter(|i| i % folds == fold).collect();
        let predicted = ridge_classify(
            &train.iter().map(|&i| rows[i]).collect::<Vec<_>>(),
            &train.iter().map(|&i| labels[i]).collect::<Vec<_>>(),
            classes,
            &test.iter().map(|&i| rows[i]).collect::<Vec<_>>(),
            ridge,
        );
        correct += test.iter().zip(predicted).filter(|(i, p)| labels[**i] == *p).count();
    }
    Some(correct as f64 / n as f64)
}

/// Trains a ridge classifier on `train` (features standardized by the training rows; the
/// dual form, since there are far fewer episodes than features) and predicts `test`.
fn ridge_classify(train: &[&[f32]], labels: &[usize], classes: usize, test: &[&[f32]], ridge: f64) -> Vec<usize> {
    let (n, d) = (train.len(), train[0].len());
    let mut mean = vec![0.0f64; d];
    let mut var = vec![0.0f64; d];
    for r in train {
        for (m, &x) in mean.iter_mut().zip(*r) {
            *m += x as f64 / n as f64;
        }
    }
    for r in train {
        for ((v, &x), m) in var.iter_mut().zip(*r).zip(&mean) {
            *v += (x as f64 - m).powi(2) / n as f64;
        }
    }
    // A constant feature carries nothing; scaling it by 1 keeps it at zero.
    let scale: Vec<f64> = var.iter().map(|v| if *v > 1e-12 { 1.0 / v.sqrt() } else { 1.0 }).collect();
    let standardize = |r: &[f32]| DVector::from_iterator(d, r.iter().zip(&mean).zip(&scale).map(|((&x, m), s)| (x as f64 - m) * s));
    let x = DMatrix::from_columns(&train.iter().map(|r| standardize(r)).collect::<Vec<_>>()); // d x n
    let mut kernel = x.transpose() * &x / d as f64;
    for i in 0..n {
        kernel[(i, i)] += ridge;
    }
    let prior = 1.0 / classes as f64;
    let y = DMatrix::from_fn(n, classes, |i, c| if labels[i] == c { 1.0 - prior } else { -prior });
    // The kernel plus a positive ridge is positive definite.
    let Some(alpha) = kernel.cholesky().map(|c| c.solve(&y)) else {
        return vec![0; test.len()];
    };
    test.iter()
        .map(|r| {
            let k = x.transpose() * standardize(r) / d as f64; // n
            let scores = alpha.transpose() * k;
            scores.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1)).map_or(0, |(c, _)| c)
        })
        .collect()
}

/// The first frame where the bool column `name` is true.
fn first_true(batch: &RecordBatch, name: &str, loc: &Location) -> Result<Option<usize>> {
    let column = batch.column_by_name(name).ok_or_else(|| Error::schema(loc.clone().column(name), "no such column (the probe's anchor)"))?;
    let flags = column
        .as_boolean_opt()
        .ok_or_else(|| Error::schema(loc.clone().column(name), format!("the anchor must be a bool column, is {}", column.data_type())))?;
    Ok((0..flags.len()).find(|&i| flags.is_valid(i) && flags.value(i)))
}

/// The episode's value of the scalar column `name`, as text; an error when it changes within
/// the episode.
fn episode_class(batch: &RecordBatch, name: &str, loc: &Location) -> Result<String> {
    let loc = loc.clone().column(name);
    let column = batch.column_by_name(name).ok_or_else(|| Error::schema(loc.clone(), "no such column (the probe's target)"))?;
    let value = |i: usize| -> Result<String> {
        if column.is_null(i) {
            return Err(Error::data(loc.clone().frame(i as i64), "the probe's target is null"));
        }
        Ok(match column.data_type() {
            DataType::Float32 => column.as_primitive::<Float32Type>().value(i).to_string(),
            DataType::Float64 => column.as_primitive::<Float64Type>().value(i).to_string(),
            DataType::Int64 => column.as_primitive::<Int64Type>().value(i).to_string(),
            DataType::Boolean => column.as_boolean().value(i).to_string(),
            DataType::Utf8 => column.as_string::<i32>().value(i).to_string(),
            other => return Err(Error::schema(loc.clone(), format!("the probe's target must be a scalar (float, int, bool or string) column, is {other}"))),
        })
    };
    let first = value(0)?;
    for i in 1..batch.num_rows() {
        if value(i)? != first {
            return Err(Error::data(
                loc.clone().frame(i as i64),
                format!("the probe's target must be constant within an episode: {} after {first}", value(i)?),
            ));
        }
    }
    Ok(first)
}

/// A float vector or tensor column (nested fixed-size lists of float32) flattened per frame,
/// with its row width.
fn float_rows(batch: &RecordBatch, name: &str, loc: &Location) -> Result<(Vec<f32>, usize)> {
    let loc = loc.clone().column(name);
    let mut array: arrow::array::ArrayRef = batch.column_by_name(name).ok_or_else(|| Error::schema(loc.clone(), "no such column (a probed feature)"))?.clone();
    let mut width = 1;
    while let Some(list) = array.as_fixed_size_list_opt() {
        if list.null_count() > 0 {
            return Err(Error::data(loc.clone(), "a probed feature has null rows"));
        }
        width *= list.value_length() as usize;
        let (offset, len) = (list.offset() * list.value_length() as usize, list.len() * list.value_length() as usize);
        array = list.values().slice(offset, len);
    }
    let values = array
        .as_primitive_opt::<Float32Type>()
        .ok_or_else(|| Error::schema(loc.clone(), format!("a probed feature must be a float32 vector or tensor column, holds {}", array.data_type())))?;
    Ok((values.values().to_vec(), width))
}

impl ProbeReport {
    /// The accuracy table, one row per offset, as Markdown.
    pub fn to_markdown(&self) -> String {
        let mut s = format!(
            "# Memory probe: `{}` from each feature, by frames after the first `{}`\n\n{}: classes {:?}; {} episodes without an anchor frame left out. Held-out accuracy of a ridge classifier ({} folds by episode, ridge {}).\n\n| offset | episodes | chance |",
            self.config.target, self.config.anchor, self.dataset, self.classes, self.without_anchor, self.config.folds, self.config.ridge
        );
        for f in &self.config.features {
            s.push_str(&format!(" {f} |"));
        }
        s.push_str("\n|---|---|---|");
        s.push_str(&"---|".repeat(self.config.features.len()));
        s.push('\n');
        for p in &self.points {
            s.push_str(&format!("| {} | {} | {:.2} |", p.offset, p.episodes, p.chance));
            for a in &p.accuracy {
                s.push_str(&a.map_or(" - |".to_string(), |a| format!(" {a:.2} |")));
            }
            s.push('\n');
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two classes that differ in 10 of 50 noisy features: the probe finds them; with the
    /// informative features removed it is near chance.
    #[test]
    fn the_ridge_classifier_finds_a_separable_class_and_not_noise() {
        let mut state = 7u64;
        let mut noise = || {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (state >> 40) as f32 / (1u64 << 24) as f32 - 0.5
        };
        let labels: Vec<usize> = (0..40).map(|i| i % 2).collect();
        let rows: Vec<Vec<f32>> = labels.iter().map(|&l| (0..50).map(|j| if j < 10 { l as f32 * 2.0 - 1.0 + noise() } else { noise() }).collect()).collect();
        let refs: Vec<&[f32]> = rows.iter().map(|r| r.as_slice()).collect();
        assert!(held_out_accuracy(&refs, &labels, 2, 5, 1.0).unwrap() >= 0.95);
        assert_eq!(held_out_accuracy(&refs[..9], &labels[..9], 2, 5, 1.0), None, "fewer than two samples per fold");
        let blind: Vec<Vec<f32>> = rows.iter().map(|r| r[10..].to_vec()).collect();
        let refs: Vec<&[f32]> = blind.iter().map(|r| r.as_slice()).collect();
        let accuracy = held_out_accuracy(&refs, &labels, 2, 5, 1.0).unwrap();
        assert!(accuracy < 0.8, "noise alone should not separate the classes: {accuracy}");
    }
}
