//! `meta/info.json` and the rows of the episodes table, with the mapping between Arrow types
//! and LeRobot feature descriptors.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use std::sync::Arc;

use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use indexmap::IndexMap;
use serde::{Deserialize, Serialize};

use super::stats::FeatureStats;
use crate::core::error::{Error, Location, Result};
use crate::core::schema;

/// One feature (column) of `info.json`: `dtype`, `shape`, `names`.
///
/// Scalars have shape `[1]`, fixed-length vectors `[n]`, variable-length lists `[-1]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Feature {
    /// `float32`, `float64`, `int64`, `int32`, `int8`, `bool` or `string`.
    pub dtype: String,
    /// Shape of one row's value.
    pub shape: Vec<i64>,
    /// Names of the vector's components, or null.
    #[serde(default)]
    pub names: Option<Vec<String>>,
    /// wksp's field metadata (`wksp.*` keys other than the image shape, e.g. a token column's
    /// patch grid), as JSON values; absent when there is none.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub info: Option<BTreeMap<String, serde_json::Value>>,
}

impl Feature {
    /// Camera frames: `image` (PNG bytes in the data files) or `video` (MP4 files beside them,
    /// see [`super::video`]); either reads as an image column.
    pub fn is_frames(&self) -> bool {
        self.dtype == "image" || self.dtype == "video"
    }
}

/// What produced a dataset: one record per stage, oldest first.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StageRecord {
    /// Stage name (`collect`, `label`, `events`, ...).
    pub stage: String,
    /// The stage's resolved configuration.
    pub config: serde_json::Value,
    /// Fingerprint of this stage's output: its config and its input's fingerprint.
    pub fingerprint: String,
}

/// `meta/info.json`, as LeRobot v3 writes it, plus wksp's provenance under `wksp_stages`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetInfo {
    /// LeRobot format version, `v3.0`.
    pub codebase_version: String,
    /// Robot name, or null.
    pub robot_type: Option<String>,
    /// Number of episodes.
    pub total_episodes: usize,
    /// Number of frames over all episodes.
    pub total_frames: usize,
    /// Rows of `meta/tasks.parquet`.
    pub total_tasks: usize,
    /// Files per chunk directory.
    pub chunks_size: usize,
    /// Bound on a data file's size in MB.
    pub data_files_size_in_mb: u64,
    /// Bound on a video file's size in MB (no videos are written).
    pub video_files_size_in_mb: u64,
    /// Frames per second.
    pub fps: u32,
    /// Named episode ranges, `{"train": "0:N"}`.
    pub splits: BTreeMap<String, String>,
    /// Template of data file paths.
    pub data_path: String,
    /// Template of video paths (null: images are stored in the frame files).
    pub video_path: Option<String>,
    /// Every column of the frame files, in column order.
    pub features: IndexMap<String, Feature>,
    /// The stages that produced this dataset, oldest first.
    #[serde(default)]
    pub wksp_stages: Vec<StageRecord>,
    /// The wksp version that wrote it (provenance; not part of the fingerprint, so a newer
    /// binary still finds an identical pipeline's output up to date).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub wksp_version: Option<String>,
    /// The SHA-256 of each data file and video, by relative path, computed as wksp wrote them
    /// (absent in datasets that wksp did not write, or wrote before content hashes).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub wksp_data_sha256: Option<IndexMap<String, String>>,
}

impl DatasetInfo {
    /// Reads and parses `info.json` at `path`.
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        serde_json::from_str(&text).map_err(|e| Error::Json { path: path.to_path_buf(), source: e })
    }

    /// The fingerprint of the dataset: its last stage's, or a hash of the info text.
    pub fn fingerprint(&self) -> String {
        match self.wksp_stages.last() {
            Some(s) => s.fingerprint.clone(),
            // Which version wrote it is provenance, not identity.
            None => super::fingerprint(&[&serde_json::to_string(&Self { wksp_version: None, ..self.clone() }).unwrap_or_default()]),
        }
    }

    /// What a downstream stage's fingerprint chains on: [`Self::fingerprint`] (how the data
    /// was made) together with the data files' content hashes where they are recorded, so
    /// that the same pipeline over other numbers is another input.
    pub fn identity(&self) -> String {
        match &self.wksp_data_sha256 {
            Some(hashes) if self.wksp_stages.last().is_some() => {
                let content: Vec<String> = hashes.iter().map(|(path, hash)| format!("{path}={hash}")).collect();
                super::fingerprint(&[&self.fingerprint(), &content.join("\n")])
            }
            // Without stages the fingerprint hashes the whole info text, hashes included.
            _ => self.fingerprint(),
        }
    }

    /// The features stored as videos, in column order.
    pub fn video_keys(&self) -> Vec<String> {
        self.features.iter().filter(|(_, f)| f.dtype == "video").map(|(k, _)| k.clone()).collect()
    }

    /// The relative path of a video file: `video_path` with the camera, chunk and file filled
    /// in (LeRobot's template `videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4`).
    pub fn video_file_path(&self, key: &str, chunk: usize, file: usize) -> Option<String> {
        let template = self.video_path.as_deref()?;
        let path = template
            .replace("{video_key}", key)
            .replace("{chunk_index:03d}", &format!("{chunk:03}"))
            .replace("{file_index:03d}", &format!("{file:03}"))
            .replace("{chunk_index}", &chunk.to_string())
            .replace("{file_index}", &file.to_string());
        (!path.contains('{')).then_some(path)
    }

    /// The Arrow schema the features describe.
    pub fn arrow_schema(&self, path: &Path) -> Result<SchemaRef> {
        let fields = self
            .features
            .iter()
            .map(|(name, f)| {
                let ty = feature_type(f).ok_or_else(|| {
                    Error::schema(Location::file(path).column(name), format!("unsupported feature dtype '{}' with shape {:?}", f.dtype, f.shape))
                })?;
                // The in-memory forms of the stored ones (`stored`): one-element vectors, lists of vectors.
                let ty = if f.shape == [1] && super::stored::is_vector_feature(name) { super::stored::unit_list(&ty) } else { ty };
                let key = schema::FRAME_KEY_COLUMNS.contains(&name.as_str());
                if f.is_frames() {
                    return Ok(schema::image_field(name, f.shape[0] as usize, f.shape[1] as usize).with_nullable(true));
                }
                let metadata: HashMap<String, String> =
                    f.info.iter().flatten().map(|(k, v)| (k.clone(), v.as_str().map_or_else(|| v.to_string(), String::from))).collect();
                Ok(super::stored::memory_field(Field::new(name, ty, !key).with_metadata(metadata)))
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Arc::new(Schema::new(fields)))
    }
}

/// The feature descriptor of an Arrow field, with component names where known.
pub fn feature_of(field: &Field, names: Option<Vec<String>>) -> Result<Feature> {
    let unsupported = || Error::schema(Location::default().column(field.name()), format!("type {} has no LeRobot feature", field.data_type()));
    if let Some([h, w, c]) = schema::image_shape(field) {
        let names = Some(vec!["height".to_string(), "width".to_string(), "channels".to_string()]);
        return Ok(Feature { dtype: "image".to_string(), shape: vec![h as i64, w as i64, c as i64], names, info: None });
    }
    let info: BTreeMap<String, serde_json::Value> = field
        .metadata()
        .iter()
        .filter(|(k, _)| k.starts_with("wksp.") && k.as_str() != schema::IMAGE_SHAPE_METADATA)
        .map(|(k, v)| (k.clone(), serde_json::from_str(v).unwrap_or_else(|_| serde_json::Value::String(v.clone()))))
        .collect();
    let info = (!info.is_empty()).then_some(info);
    let (dtype, shape) = match field.data_type() {
        DataType::FixedSizeList(outer, rows) if matches!(outer.data_type(), DataType::FixedSizeList(..)) => {
            let DataType::FixedSizeList(item, cols) = outer.data_type() else { unreachable!("matched above") };
            (scalar_dtype(item.data_type()).ok_or_else(unsupported)?, vec![i64::from(*rows), i64::from(*cols)])
        }
        DataType::FixedSizeList(item, n) => (scalar_dtype(item.data_type()).ok_or_else(unsupported)?, vec![i64::from(*n)]),
        // A variable number of fixed-size vectors (labeled points): shape [-1, n].
        DataType::List(item) if matches!(item.data_type(), DataType::FixedSizeList(..)) => {
            let DataType::FixedSizeList(inner, n) = item.data_type() else { unreachable!("matched above") };
            (scalar_dtype(inner.data_type()).ok_or_else(unsupported)?, vec![-1, i64::from(*n)])
        }
        DataType::List(item) => (scalar_dtype(item.data_type()).ok_or_else(unsupported)?, vec![-1]),
        other => (scalar_dtype(other).ok_or_else(unsupported)?, vec![1]),
    };
    Ok(Feature { dtype: dtype.to_string(), shape, names, info })
}

fn scalar_dtype(ty: &DataType) -> Option<&'static str> {
    Some(match ty {
        DataType::Float32 => "float32",
        DataType::Float64 => "float64",
        DataType::Int64 => "int64",
        DataType::Int32 => "int32",
        DataType::Int8 => "int8",
        DataType::Boolean => "bool",
        DataType::Utf8 => "string",
        _ => return None,
    })
}

fn feature_type(f: &Feature) -> Option<DataType> {
    if f.is_frames() {
        let side = 1..=schema::MAX_IMAGE_SIDE as i64;
        return matches!(f.shape.as_slice(), [h, w, 3] if side.contains(h) && side.contains(w)).then(schema::image_type);
    }
    let scalar = match f.dtype.as_str() {
        "float32" => DataType::Float32,
        "float64" => DataType::Float64,
        "int64" => DataType::Int64,
        "int32" => DataType::Int32,
        "int8" => DataType::Int8,
        "bool" => DataType::Boolean,
        "string" => DataType::Utf8,
        _ => return None,
    };
    // Arrow's list widths are i32: a larger declared width is unsupported, never wrapped.
    let width = |n: &i64| i32::try_from(*n).ok().filter(|&n| n > 0);
    match f.shape.as_slice() {
        [1] => Some(scalar),
        [-1] => Some(DataType::List(Arc::new(Field::new_list_field(scalar, true)))),
        [n] => Some(DataType::FixedSizeList(Arc::new(Field::new_list_field(scalar, true)), width(n)?)),
        [-1, n] => {
            let row = DataType::FixedSizeList(Arc::new(Field::new_list_field(scalar, true)), width(n)?);
            Some(DataType::List(Arc::new(Field::new_list_field(row, true))))
        }
        [rows, cols] => {
            let row = DataType::FixedSizeList(Arc::new(Field::new_list_field(scalar, true)), width(cols)?);
            Some(DataType::FixedSizeList(Arc::new(Field::new_list_field(row, true)), width(rows)?))
        }
        _ => None,
    }
}

/// One row of the episodes table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    /// Episode index.
    pub episode_index: i64,
    /// Task texts of the episode.
    pub tasks: Vec<String>,
    /// Number of frames.
    pub length: usize,
    /// Chunk of the data file holding the episode.
    pub data_chunk_index: usize,
    /// Index of that data file within its chunk.
    pub data_file_index: usize,
    /// Global index of the episode's first frame.
    pub dataset_from_index: i64,
    /// Global index one past the episode's last frame.
    pub dataset_to_index: i64,
    /// Per-feature statistics of the episode (numeric and boolean features).
    pub stats: IndexMap<String, FeatureStats>,
    /// Where each video feature's frames of the episode are, by feature.
    #[serde(default, skip_serializing_if = "IndexMap::is_empty")]
    pub videos: IndexMap<String, VideoSpan>,
}

/// Where one episode's frames of one video feature are: file `file_index` of chunk
/// `chunk_index`, from `from_timestamp` to `to_timestamp` seconds into it (the episodes
/// table's `videos/<camera>/...` columns).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VideoSpan {
    /// Chunk of the video file.
    pub chunk_index: usize,
    /// Index of the file within its chunk.
    pub file_index: usize,
    /// Time of the episode's first frame in the file, s.
    pub from_timestamp: f64,
    /// Time one frame past the episode's last, s.
    pub to_timestamp: f64,
}
