//! Datasets in the LeRobot v3 layout: metadata, statistics, a writer and a reader.
//!
//! ```text
//! DIR/
//!   meta/info.json                          fps, features, totals, path templates, provenance
//!   meta/stats.json                         per feature: min, max, mean, std, count
//!   meta/tasks.parquet                      task_index -> task text
//!   meta/episodes/chunk-000/file-000.parquet  one row per episode
//!   data/chunk-000/file-000.parquet         frames, many episodes per file, bounded size
//!   videos/<camera>/chunk-000/file-000.mp4  a camera stored as video (`dtype: video`), if any
//! ```
//!
//! A dataset is complete exactly when `DIR/meta/info.json` exists: the writer builds everything
//! under `DIR.partial/` and renames it into place last, so a killed writer never leaves a
//! dataset that reads as complete, and a rerun resumes from the files it had closed.

mod append;
pub mod data_file;
pub mod info;
pub mod reader;
pub mod stats;
pub mod stored;
pub mod video;
pub mod writer;

pub use info::{DatasetInfo, EpisodeRecord, Feature, StageRecord, VideoSpan};
pub use reader::Dataset;
pub use stats::FeatureStats;
pub use writer::{DatasetWriter, WriterOptions};

use crate::core::error::{Error, Result};

/// `meta/info.json`.
pub const INFO_PATH: &str = "meta/info.json";
/// `meta/stats.json`.
pub const STATS_PATH: &str = "meta/stats.json";
/// `meta/tasks.parquet`.
pub const TASKS_PATH: &str = "meta/tasks.parquet";
/// The episodes table (one file: episode rows are small).
pub const EPISODES_PATH: &str = "meta/episodes/chunk-000/file-000.parquet";
/// Template of data file paths, as LeRobot writes it into `info.json`.
pub const DATA_PATH_TEMPLATE: &str = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";
/// Template of video paths, as LeRobot writes it into `info.json`.
pub const VIDEO_PATH_TEMPLATE: &str = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4";
/// LeRobot dataset format version.
pub const CODEBASE_VERSION: &str = "v3.0";
/// Files per chunk directory (LeRobot's default).
pub const DEFAULT_CHUNKS_SIZE: usize = 1000;
/// Data file size bound in MB (LeRobot's default).
pub const DEFAULT_DATA_FILE_SIZE_MB: u64 = 100;
/// Video file size bound in MB (LeRobot's default; wksp writes one video per episode and camera).
pub const DEFAULT_VIDEO_FILE_SIZE_MB: u64 = 200;
/// Suffix of the staging directory of a dataset being written.
pub const PARTIAL_SUFFIX: &str = ".partial";

/// The relative path of data file `file_index` in chunk `chunk_index`.
pub fn data_file_path(chunk_index: usize, file_index: usize) -> String {
    format!("data/chunk-{chunk_index:03}/file-{file_index:03}.parquet")
}

/// A stable 64-bit FNV-1a hash as hex: an identity for configs and inputs, not a security
/// measure.
pub fn fingerprint(parts: &[&str]) -> String {
    let parts: Vec<&[u8]> = parts.iter().map(|p| p.as_bytes()).collect();
    fingerprint_bytes(&parts)
}

/// [`fingerprint`] of byte strings (file contents).
pub fn fingerprint_bytes(parts: &[&[u8]]) -> String {
    let mut h = ContentHash::default();
    for part in parts {
        h.update(part);
    }
    h.hex()
}

/// Bytes as lowercase hex.
pub fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// The SHA-256 (hex, as `sha256sum` prints it) of a file, read in pieces so that a large
/// weights file is never held whole.
pub fn sha256_of_file(path: &std::path::Path) -> Result<String> {
    use sha2::{Digest, Sha256};
    let mut file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let mut hash = Sha256::new();
    let mut buf = vec![0u8; 1 << 16];
    loop {
        let n = std::io::Read::read(&mut file, &mut buf).map_err(|e| Error::io(path, e))?;
        if n == 0 {
            return Ok(hex(&hash.finalize()));
        }
        hash.update(&buf[..n]);
    }
}

/// [`fingerprint_bytes`] fed part by part: what a trainer hashes of its episodes' numbers, so
/// that relabeled data of the same lengths is a new run, not a resume.
#[derive(Debug, Clone, Copy)]
pub struct ContentHash(u64);

impl Default for ContentHash {
    fn default() -> Self {
        Self(0xcbf2_9ce4_8422_2325)
    }
}

impl ContentHash {
    /// Folds in one part (parts are separated, so `ab` then `c` differs from `a` then `bc`).
    pub fn update(&mut self, part: &[u8]) {
        for &b in part.iter().chain(&[0xff]) {
            self.0 ^= u64::from(b);
            self.0 = self.0.wrapping_mul(0x0100_0000_01b3);
        }
    }
    /// Folds in numbers, by their bytes.
    pub fn floats(&mut self, values: &[f32]) {
        let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.update(&bytes);
    }
    /// The hash as 16 hex digits.
    pub fn hex(&self) -> String {
        format!("{:016x}", self.0)
    }
}
