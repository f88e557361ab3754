//! Per-feature statistics (`min`, `max`, `mean`, `std`, `count`) as LeRobot's `stats.json` holds
//! them: per component for vectors, over non-null values, population standard deviation.
//!
//! Episode statistics are computed from the episode's columns ([`FeatureStats::of_column`]);
//! dataset statistics are merged from episode statistics ([`FeatureStats::merge`]), so a
//! resumed writer never rereads data it has already written.

use arrow::array::{Array, ArrayRef, AsArray};
use arrow::datatypes::{DataType, Float32Type, Float64Type, Int32Type, Int64Type};
use serde::{Deserialize, Serialize};

/// Statistics of one feature. Read from LeRobot's files too, whose image statistics are nested
/// per channel (`[[[v]], [[v]], [[v]]]`), whose booleans are `true`/`false` and which add
/// quantiles (`q01` .. `q99`, not kept).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FeatureStats {
    /// Minimum per component.
    #[serde(deserialize_with = "flat_numbers")]
    pub min: Vec<f64>,
    /// Maximum per component.
    #[serde(deserialize_with = "flat_numbers")]
    pub max: Vec<f64>,
    /// Mean per component.
    #[serde(deserialize_with = "flat_numbers")]
    pub mean: Vec<f64>,
    /// Population standard deviation per component.
    #[serde(deserialize_with = "flat_numbers")]
    pub std: Vec<f64>,
    /// Number of non-null rows, as a one-element list (LeRobot's layout).
    pub count: Vec<u64>,
}

/// Numbers of a statistic, flattened from any nesting of lists; booleans as 0 and 1.
fn flat_numbers<'de, D: serde::Deserializer<'de>>(deserializer: D) -> Result<Vec<f64>, D::Error> {
    fn flatten(v: &serde_json::Value, out: &mut Vec<f64>) -> Result<(), String> {
        match v {
            serde_json::Value::Array(items) => items.iter().try_for_each(|i| flatten(i, out)),
            serde_json::Value::Number(n) => n.as_f64().map(|x| out.push(x)).ok_or_else(|| format!("{n} is not a finite number")),
            serde_json::Value::Bool(b) => {
                out.push(f64::from(u8::from(*b)));
                Ok(())
            }
            other => Err(format!("expected numbers, found {other}")),
        }
    }
    let value = serde_json::Value::deserialize(deserializer)?;
    let mut out = Vec::new();
    flatten(&value, &mut out).map_err(serde::de::Error::custom)?;
    Ok(out)
}

impl FeatureStats {
    /// Statistics of a column, or `None` for types without statistics (strings, lists).
    pub fn of_column(column: &ArrayRef) -> Option<Self> {
        let (values, dims) = numeric_values(column)?;
        let rows = values.len().checked_div(dims).unwrap_or(0);
        let mut acc = Accumulator::new(dims);
        for r in 0..rows {
            if column.is_valid(r) {
                acc.push(&values[r * dims..(r + 1) * dims]);
            }
        }
        Some(acc.finish())
    }

    /// Number of non-null rows.
    pub fn rows(&self) -> u64 {
        self.count.first().copied().unwrap_or(0)
    }

    /// Merges statistics of disjoint parts (means weighted by count, pooled variance).
    pub fn merge(parts: &[&FeatureStats]) -> Option<Self> {
        let dims = parts.first()?.mean.len();
        let total: u64 = parts.iter().map(|p| p.rows()).sum();
        let mut out = FeatureStats {
            min: vec![f64::INFINITY; dims],
            max: vec![f64::NEG_INFINITY; dims],
            mean: vec![0.0; dims],
            std: vec![0.0; dims],
            count: vec![total],
        };
        if total == 0 {
            out.min.fill(0.0);
            out.max.fill(0.0);
            return Some(out);
        }
        for d in 0..dims {
            let mut mean = 0.0;
            for p in parts.iter().filter(|p| p.rows() > 0) {
                mean += p.mean[d] * p.rows() as f64;
                out.min[d] = out.min[d].min(p.min[d]);
                out.max[d] = out.max[d].max(p.max[d]);
            }
            mean /= total as f64;
            let var: f64 = parts.iter().map(|p| p.rows() as f64 * (p.std[d].powi(2) + (p.mean[d] - mean).powi(2))).sum::<f64>() / total as f64;
            out.mean[d] = mean;
            out.std[d] = var.max(0.0).sqrt();
        }
        Some(out)
    }
}

/// Row-major f64 copies of a numeric column's values and the number of components per row.
fn numeric_values(column: &ArrayRef) -> Option<(Vec<f64>, usize)> {
    match column.data_type() {
        // Tensor columns (patch tokens) have no per-component stats: too many components to be useful.
        DataType::FixedSizeList(item, _) if matches!(item.data_type(), DataType::FixedSizeList(..)) => None,
        DataType::FixedSizeList(_, n) => {
            let list = column.as_fixed_size_list();
            let (values, _) = numeric_values(list.values())?;
            // Slices of a fixed-size list keep their parent's values; take this slice's window.
            let n = *n as usize;
            let start = list.offset() * n;
            Some((values[start..start + list.len() * n].to_vec(), n))
        }
        DataType::Float32 => Some((column.as_primitive::<Float32Type>().values().iter().map(|&v| f64::from(v)).collect(), 1)),
        DataType::Float64 => Some((column.as_primitive::<Float64Type>().values().to_vec(), 1)),
        DataType::Int64 => Some((column.as_primitive::<Int64Type>().values().iter().map(|&v| v as f64).collect(), 1)),
        DataType::Int32 => Some((column.as_primitive::<Int32Type>().values().iter().map(|&v| f64::from(v)).collect(), 1)),
        DataType::Boolean => Some((column.as_boolean().values().iter().map(|b| if b { 1.0 } else { 0.0 }).collect(), 1)),
        _ => None,
    }
}

/// Welford accumulation per component: `push` rows, then `finish`.
pub struct Accumulator {
    n: u64,
    min: Vec<f64>,
    max: Vec<f64>,
    mean: Vec<f64>,
    m2: Vec<f64>,
}

impl Accumulator {
    /// An empty accumulator for rows of `dims` components.
    pub fn new(dims: usize) -> Self {
        Self { n: 0, min: vec![f64::INFINITY; dims], max: vec![f64::NEG_INFINITY; dims], mean: vec![0.0; dims], m2: vec![0.0; dims] }
    }
    /// Adds one row of `dims` components.
    pub fn push(&mut self, row: &[f64]) {
        self.n += 1;
        for (d, &v) in row.iter().enumerate() {
            self.min[d] = self.min[d].min(v);
            self.max[d] = self.max[d].max(v);
            let delta = v - self.mean[d];
            self.mean[d] += delta / self.n as f64;
            self.m2[d] += delta * (v - self.mean[d]);
        }
    }
    /// The statistics of the rows pushed (min and max 0 for none).
    pub fn finish(mut self) -> FeatureStats {
        if self.n == 0 {
            self.min.fill(0.0);
            self.max.fill(0.0);
        }
        let n = self.n.max(1) as f64;
        FeatureStats { std: self.m2.iter().map(|m| (m / n).sqrt()).collect(), min: self.min, max: self.max, mean: self.mean, count: vec![self.n] }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use arrow::array::{BooleanArray, Float32Array};
    use std::sync::Arc;

    #[test]
    fn lerobot_stats_with_nested_image_channels_booleans_and_quantiles_are_read() {
        // As LeRobot 0.4.4 wrote them (tests/interop/lerobot_roundtrip.py).
        let image: FeatureStats = serde_json::from_str(r#"{"min": [[[0.0]], [[0.1]], [[0.2]]], "max": [[[1.0]], [[1.0]], [[0.9]]], "mean": [[[0.5]], [[0.4]], [[0.3]]], "std": [[[0.1]], [[0.1]], [[0.1]]], "count": [36], "q01": [[[0.0]], [[0.0]], [[0.0]]]}"#).unwrap();
        assert_eq!((&image.min, image.rows()), (&vec![0.0, 0.1, 0.2], 36));
        let flag: FeatureStats = serde_json::from_str(r#"{"min": [false], "max": [true], "mean": [0.25], "std": [0.4], "count": [4]}"#).unwrap();
        assert_eq!((flag.min, flag.max), (vec![0.0], vec![1.0]));
        let err = serde_json::from_str::<FeatureStats>(r#"{"min": [null], "max": [1], "mean": [0], "std": [0], "count": [1]}"#).unwrap_err().to_string();
        assert!(err.contains("expected numbers, found null"), "{err}");
    }

    fn brute(values: &[f64]) -> (f64, f64) {
        let n = values.len() as f64;
        let mean = values.iter().sum::<f64>() / n;
        let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
        (mean, var.sqrt())
    }

    #[test]
    fn merged_episode_stats_equal_whole_column_stats() {
        let all: Vec<f32> = (0..50).map(|i| ((i * 37) % 11) as f32 * 0.5 - 2.0).collect();
        let whole = FeatureStats::of_column(&(Arc::new(Float32Array::from(all.clone())) as ArrayRef)).unwrap();
        let parts: Vec<FeatureStats> = [&all[..7], &all[7..30], &all[30..]]
            .iter()
            .map(|p| FeatureStats::of_column(&(Arc::new(Float32Array::from(p.to_vec())) as ArrayRef)).unwrap())
            .collect();
        let merged = FeatureStats::merge(&parts.iter().collect::<Vec<_>>()).unwrap();
        let (mean, std) = brute(&all.iter().map(|&v| f64::from(v)).collect::<Vec<_>>());
        for s in [&whole, &merged] {
            assert!((s.mean[0] - mean).abs() < 1e-12 && (s.std[0] - std).abs() < 1e-12);
            assert_eq!((s.min[0], s.max[0], s.count[0]), (-2.0, 3.0, 50));
        }
    }

    #[test]
    fn nulls_are_not_counted() {
        let col: ArrayRef = Arc::new(BooleanArray::from(vec![Some(true), None, Some(false), Some(true)]));
        let s = FeatureStats::of_column(&col).unwrap();
        assert_eq!(s.count, vec![3]);
        assert!((s.mean[0] - 2.0 / 3.0).abs() < 1e-12);
    }
}
