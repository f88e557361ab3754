//! Opens a dataset, validates it against its metadata, and reads it one episode at a time.
//!
//! # Schema
//! Out: one batch per episode, in the schema `meta/info.json` describes (types as wksp writes
//! them: files whose lists came back as variable lists from DuckDB or pyarrow are cast).
//!
//! # Validation
//! [`Dataset::open`] reads only metadata and Parquet footers: every data file must hold every
//! feature of `info.json` with a compatible type and no column `info.json` does not declare,
//! and the totals of `info.json`, the episodes table and the files must agree. Reading casts
//! strictly (a vector of another length is an error, not a null), then rejects nulls and
//! non-finite values in `action`, `observation.state` and `workspace.token`, naming the episode
//! and frame.
//!
//! # Video features
//! A `dtype: video` feature has no column in the data files: its frames are decoded from the
//! episode's MP4 span ([`super::video`]) as the episode is assembled, once per episode and in
//! order, and enter the batch as an image column of PNG frames, as `dtype: image` ones do, so
//! every stage reads both alike. [`Dataset::open`] checks that every episode's video files exist.

use std::collections::HashSet;
use std::fs::File;
use std::path::{Path, PathBuf};

use arrow::array::{Array, AsArray, RecordBatch};
use std::sync::Arc;

use arrow::datatypes::{DataType, Field, Float32Type, Schema, SchemaRef};
use parquet::arrow::arrow_reader::{ParquetRecordBatchReader, ParquetRecordBatchReaderBuilder};

use super::info::{DatasetInfo, EpisodeRecord, VideoSpan};
use super::stored;
use super::writer::{partial_dir, read_episode_rows};
use super::{EPISODES_PATH, FeatureStats, INFO_PATH, STATS_PATH, TASKS_PATH, data_file_path};
use crate::core::batch;
use crate::core::error::{Error, Location, Result};
use crate::core::schema::{self, ACTION, EPISODE_INDEX, FRAME_INDEX, OBSERVATION_STATE, TIMESTAMP, WORKSPACE_TOKEN};

/// An opened, validated dataset.
#[derive(Debug, Clone)]
pub struct Dataset {
    root: PathBuf,
    info: DatasetInfo,
    schema: SchemaRef,
    /// `schema` without the video features: what the data files hold.
    file_schema: SchemaRef,
    tasks: Vec<String>,
    episodes: Vec<EpisodeRecord>,
    files: Vec<PathBuf>,
}

impl Dataset {
    /// Opens the dataset at `root` and validates its metadata against the files' footers.
    pub fn open(root: &Path) -> Result<Self> {
        let info_path = root.join(INFO_PATH);
        if !info_path.exists() {
            let why = if partial_dir(root).exists() {
                format!(
                    "incomplete: it is being written, or its writer was interrupted ({} exists); rerun the command that writes it to resume",
                    partial_dir(root).display()
                )
            } else {
                "not a dataset: meta/info.json is missing".to_string()
            };
            return Err(Error::data(Location::file(root), why));
        }
        let info = DatasetInfo::load(&info_path)?;
        let schema = info.arrow_schema(&info_path)?;
        let tasks = read_tasks(&root.join(TASKS_PATH))?;
        let (table, episodes_path) = read_episodes_table(root)?;
        let mut episodes = read_episode_rows(&table, &episodes_path)?;
        check_totals(&info, &info_path, &episodes, &episodes_path)?;
        let videos = info.video_keys();
        read_video_spans(&table, &episodes_path, &videos, &mut episodes)?;
        for key in &videos {
            check_video_files(root, &info, key, &episodes, &episodes_path)?;
        }
        let mut files: Vec<PathBuf> = Vec::new();
        for e in &episodes {
            let relative = data_file_path(e.data_chunk_index, e.data_file_index);
            let f = root.join(&relative);
            if files.last() != Some(&f) {
                if !f.is_file() {
                    return Err(Error::data(
                        Location::file(&episodes_path).episode(e.episode_index),
                        format!("its data file {relative} (data/chunk_index {}, data/file_index {}) does not exist", e.data_chunk_index, e.data_file_index),
                    ));
                }
                if files.contains(&f) {
                    return Err(Error::data(Location::file(&episodes_path).episode(e.episode_index), "episodes of one data file are not contiguous"));
                }
                files.push(f);
            }
        }
        let file_schema = Arc::new(Schema::new(schema.fields().iter().filter(|f| !videos.contains(f.name())).cloned().collect::<Vec<_>>()));
        let mut rows = 0;
        let mut nulls_allowed: HashSet<String> = HashSet::new();
        for f in &files {
            let (n, nullable) = check_file_schema(f, &file_schema)?;
            rows += n;
            nulls_allowed.extend(nullable);
        }
        // info.json cannot say which columns hold no nulls; the data files' schemas can. A
        // column that every file declares non-nullable is read so, as it was written (so that
        // writing it back gives the same files).
        let exact = |field: &Arc<Field>| {
            let declared = files.is_empty() || nulls_allowed.contains(field.name()) || videos.contains(field.name()) || schema::image_shape(field).is_some();
            Arc::new(field.as_ref().clone().with_nullable(field.is_nullable() && declared))
        };
        let schema = Arc::new(Schema::new_with_metadata(schema.fields().iter().map(exact).collect::<Vec<_>>(), schema.metadata().clone()));
        let file_schema = Arc::new(Schema::new(file_schema.fields().iter().map(exact).collect::<Vec<_>>()));
        if rows != info.total_frames {
            return Err(Error::data(Location::file(&info_path), format!("total_frames is {} but the data files hold {rows} rows", info.total_frames)));
        }
        Ok(Self { root: root.to_path_buf(), info, schema, file_schema, tasks, episodes, files })
    }

    /// The episode rows with their tasks and statistics (which [`Self::episodes`] leaves out),
    /// read from the episodes table again.
    pub fn episode_records(&self) -> Result<Vec<EpisodeRecord>> {
        super::append::full_episode_records(self)
    }

    /// The dataset's directory.
    pub fn root(&self) -> &Path {
        &self.root
    }
    /// `meta/info.json`.
    pub fn info(&self) -> &DatasetInfo {
        &self.info
    }
    /// The frame schema.
    pub fn schema(&self) -> &SchemaRef {
        &self.schema
    }
    /// Task texts by `task_index`.
    pub fn tasks(&self) -> &[String] {
        &self.tasks
    }
    /// Episode rows, in order.
    pub fn episodes(&self) -> &[EpisodeRecord] {
        &self.episodes
    }

    /// `meta/stats.json`: statistics per feature.
    pub fn stats(&self) -> Result<std::collections::BTreeMap<String, FeatureStats>> {
        let path = self.root.join(STATS_PATH);
        let text = std::fs::read_to_string(&path).map_err(|e| Error::io(&path, e))?;
        serde_json::from_str(&text).map_err(|e| Error::Json { path, source: e })
    }

    /// Statistics of the given features (one read of `stats.json`), each checked against the
    /// feature's width in info.json, or an error naming the stats file, the feature and what
    /// is missing or of the wrong length.
    pub fn feature_stats(&self, features: &[&str]) -> Result<Vec<FeatureStats>> {
        let mut stats = self.stats()?;
        let at = |f: &str| Location::file(self.root.join(STATS_PATH)).column(f);
        features
            .iter()
            .map(|&f| {
                let s = stats.remove(f).ok_or_else(|| Error::data(at(f), "no statistics for this feature"))?;
                // Variable-length features (a -1 in the shape) have no fixed width to check.
                let fixed = |d: &&crate::dataset::Feature| !d.is_frames() && d.shape.iter().all(|&n| n > 0);
                let width: Option<usize> = self.info.features.get(f).filter(fixed).map(|d| d.shape.iter().map(|&n| n as usize).product());
                if let Some(width) = width {
                    for (key, values) in [("min", &s.min), ("max", &s.max), ("mean", &s.mean), ("std", &s.std)] {
                        if values.len() != width {
                            return Err(Error::data(at(f), format!("'{key}' has {} values but the feature has {width} components", values.len())));
                        }
                    }
                }
                Ok(s)
            })
            .collect()
    }

    /// Reads the episodes one batch each, in order, validating as it goes.
    pub fn read_episodes(&self) -> EpisodeReader<'_> {
        self.read_episodes_where(|_| true)
    }

    /// Reads the episodes `keep` accepts (by `episode_index`), in order. Every episode's rows
    /// are still read and validated, but only kept ones have their videos decoded, so readers
    /// that split a video dataset's episodes between them split the decoding too.
    pub fn read_episodes_where<'a>(&'a self, keep: impl Fn(i64) -> bool + 'a) -> EpisodeReader<'a> {
        EpisodeReader {
            dataset: self,
            keep: Box::new(keep),
            file: 0,
            reader: None,
            pending: Vec::new(),
            pending_episode: None,
            ready: Default::default(),
            next_episode: 0,
            failed: false,
        }
    }
}

/// Iterator over the episodes of a [`Dataset`]; see [`Dataset::read_episodes`].
pub struct EpisodeReader<'a> {
    dataset: &'a Dataset,
    /// Which episodes are returned (the others are read, checked and dropped).
    keep: Box<dyn Fn(i64) -> bool + 'a>,
    file: usize,
    reader: Option<ParquetRecordBatchReader>,
    /// Slices of the episode being assembled.
    pending: Vec<RecordBatch>,
    /// Episode of the slices in `pending`.
    pending_episode: Option<i64>,
    /// Complete episodes not yet returned.
    ready: std::collections::VecDeque<RecordBatch>,
    /// Position in the episodes table of the next episode to emit.
    next_episode: usize,
    /// Set after an error: the iterator then ends.
    failed: bool,
}

impl EpisodeReader<'_> {
    fn path(&self) -> &Path {
        &self.dataset.files[self.file.min(self.dataset.files.len().saturating_sub(1))]
    }

    /// Emits the assembled episode after checking it against its episode row: `None` for an
    /// episode `keep` drops.
    fn emit(&mut self) -> Result<Option<RecordBatch>> {
        let frames = batch::concat(&self.dataset.file_schema, &std::mem::take(&mut self.pending))?;
        self.pending_episode = None;
        let episode = batch::episode_of(&frames)?;
        let path = self.path().to_path_buf();
        let loc = Location::file(&path).episode(episode);
        let expected = self.dataset.episodes.get(self.next_episode).ok_or_else(|| Error::data(loc.clone(), "episode is not in the episodes table"))?;
        if expected.episode_index != episode || expected.length != frames.num_rows() {
            return Err(Error::data(
                loc,
                format!(
                    "expected episode {} with {} frames (meta/episodes), found episode {episode} with {} frames",
                    expected.episode_index,
                    expected.length,
                    frames.num_rows()
                ),
            ));
        }
        for (f, &frame) in batch::frame_indices(&frames)?.iter().enumerate() {
            if frame != f as i64 {
                return Err(Error::data(loc.column(FRAME_INDEX).frame(frame), format!("frame_index should be {f}: frames must be stored in order from 0")));
            }
        }
        self.next_episode += 1;
        if !(self.keep)(episode) {
            return Ok(None);
        }
        self.with_videos(frames, expected).map(Some)
    }

    /// `frames` (the data file's columns) with each video feature's frames decoded from its
    /// span, in the dataset's column order.
    fn with_videos(&self, frames: RecordBatch, record: &EpisodeRecord) -> Result<RecordBatch> {
        if record.videos.is_empty() {
            return Ok(frames);
        }
        let dataset = self.dataset;
        let times = frames.column_by_name(TIMESTAMP).and_then(|c| arrow::compute::cast(c, &DataType::Float64).ok()).ok_or_else(|| {
            Error::schema(Location::file(self.path()).column(TIMESTAMP).episode(record.episode_index), "video frames need the timestamp column")
        })?;
        let times = times.as_primitive::<arrow::datatypes::Float64Type>();
        let mut columns = Vec::with_capacity(dataset.schema.fields().len());
        for field in dataset.schema.fields() {
            let Some(span) = record.videos.get(field.name()) else {
                let column = frames.column_by_name(field.name()).ok_or_else(|| Error::Internal(format!("episode batch without {}", field.name())))?;
                columns.push(column.clone());
                continue;
            };
            let relative = dataset.info.video_file_path(field.name(), span.chunk_index, span.file_index).unwrap_or_default();
            let at = Location::default().column(field.name()).episode(record.episode_index);
            let wanted: Vec<f64> = times.values().iter().map(|t| span.from_timestamp + t).collect();
            // One frame before `to_timestamp` at the latest: a file may hold the next episode
            // right after it, whose first frame would otherwise match.
            let tolerance = super::video::TIMESTAMP_TOLERANCE_S;
            if let Some(f) = wanted.iter().position(|&t| t >= span.to_timestamp - tolerance) {
                return Err(Error::data(
                    at.frame(f as i64),
                    format!(
                        "{relative}: frame time {:.6} s lies past the episode's video span, {} s to {} s",
                        wanted[f], span.from_timestamp, span.to_timestamp
                    ),
                ));
            }
            let images = super::video::decode_frames(&dataset.root.join(&relative), &wanted, &at)?;
            if let Some([h, w, _]) = schema::image_shape(field)
                && let Some(i) = images.iter().position(|im| (im.height, im.width) != (h, w))
            {
                let found = &images[i];
                return Err(Error::data(at.frame(i as i64), format!("{relative}: frames are {}x{}, info.json declares {h}x{w}", found.height, found.width)));
            }
            let pngs: Vec<Vec<u8>> = images.iter().map(|im| crate::sim::camera::encode_png(&im.pixels, im.width, im.height)).collect();
            columns.push(schema::image_array(&pngs)?);
        }
        Ok(RecordBatch::try_new(dataset.schema.clone(), columns)?)
    }

    fn next_slice(&mut self) -> Result<Option<RecordBatch>> {
        loop {
            if self.reader.is_none() {
                if self.file >= self.dataset.files.len() {
                    return Ok(None);
                }
                let path = &self.dataset.files[self.file];
                let file = File::open(path).map_err(|e| Error::io(path, e))?;
                let reader = ParquetRecordBatchReaderBuilder::try_new(file).and_then(|b| b.build()).map_err(|e| Error::parquet(path, e))?;
                self.reader = Some(reader);
            }
            let path = self.dataset.files[self.file].clone();
            match self.reader.as_mut().and_then(|r| r.next()) {
                Some(Ok(raw)) => return conform(raw, &self.dataset.file_schema, &path).map(Some),
                Some(Err(e)) => return Err(Error::Parquet { path, source: e.into() }),
                None => {
                    self.reader = None;
                    self.file += 1;
                }
            }
        }
    }
}

impl EpisodeReader<'_> {
    /// Reads slices until an episode is complete (the next slice starts another episode or the
    /// files end).
    fn next_episode(&mut self) -> Result<Option<RecordBatch>> {
        loop {
            if let Some(done) = self.ready.pop_front() {
                return Ok(Some(done));
            }
            let Some(slice) = self.next_slice()? else {
                if self.pending.is_empty() {
                    return Ok(None);
                }
                match self.emit()? {
                    Some(done) => return Ok(Some(done)),
                    None => continue,
                }
            };
            for (episode, run) in batch::split_by_episode(&slice)? {
                if self.pending_episode.is_some_and(|p| p != episode)
                    && let Some(done) = self.emit()?
                {
                    self.ready.push_back(done);
                }
                self.pending_episode = Some(episode);
                self.pending.push(run);
            }
        }
    }
}

impl Iterator for EpisodeReader<'_> {
    type Item = Result<RecordBatch>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.failed {
            return None;
        }
        let next = self.next_episode().transpose();
        self.failed = matches!(next, Some(Err(_)));
        next
    }
}

/// Reads a whole small Parquet file into one batch.
pub fn read_whole(path: &Path) -> Result<RecordBatch> {
    read_parquet(path, None)
}

/// Row groups `groups` of the Parquet file at `path`, as one batch.
pub fn read_row_groups(path: &Path, groups: std::ops::Range<usize>) -> Result<RecordBatch> {
    read_parquet(path, Some(groups.collect()))
}

fn read_parquet(path: &Path, groups: Option<Vec<usize>>) -> Result<RecordBatch> {
    let file = File::open(path).map_err(|e| Error::io(path, e))?;
    let mut builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(|e| Error::parquet(path, e))?;
    // The builder's schema keeps the file's metadata (pandas' index columns); the reader's does not.
    let schema = builder.schema().clone();
    if let Some(groups) = groups {
        builder = builder.with_row_groups(groups);
    }
    let reader = builder.build().map_err(|e| Error::parquet(path, e))?;
    let batches = reader.collect::<std::result::Result<Vec<_>, _>>().map_err(|e| Error::Parquet { path: path.to_path_buf(), source: e.into() })?;
    batch::concat(&schema, &batches)
}

/// The episodes table: every `meta/episodes/chunk-XXX/file-YYY.parquet` in order, one batch (a
/// LeRobot recorder that resumes a dataset adds a file for the episodes it records), and the
/// path its errors name (the one file, or the `meta/episodes` directory of several).
pub(crate) fn read_episodes_table(root: &Path) -> Result<(RecordBatch, PathBuf)> {
    let dir = root.join(EPISODES_PATH).parent().and_then(Path::parent).map(Path::to_path_buf).ok_or_else(|| Error::Internal("episodes path".into()))?;
    let numbered = |path: &Path, prefix: &str| -> Option<usize> { path.file_stem()?.to_str()?.strip_prefix(prefix)?.parse().ok() };
    let mut files: Vec<(usize, usize, PathBuf)> = Vec::new();
    if let Ok(chunks) = std::fs::read_dir(&dir) {
        for chunk in chunks.flatten().map(|e| e.path()) {
            let Some(c) = numbered(&chunk, "chunk-") else { continue };
            for file in std::fs::read_dir(&chunk).map_err(|e| Error::io(&chunk, e))?.flatten().map(|e| e.path()) {
                if file.extension().is_some_and(|x| x == "parquet")
                    && let Some(f) = numbered(&file, "file-")
                {
                    files.push((c, f, file));
                }
            }
        }
    }
    files.sort();
    match files.as_slice() {
        [] => Err(Error::data(Location::file(root.join(EPISODES_PATH)), "the episodes table is missing")),
        [(_, _, only)] => Ok((read_whole(only)?, only.clone())),
        [(_, _, first), rest @ ..] => {
            let head = read_whole(first)?;
            let schema = head.schema();
            let mut parts = vec![head];
            for (_, _, path) in rest {
                let part = read_whole(path)?;
                // Columns by name, in the first file's order and types.
                let columns = schema
                    .fields()
                    .iter()
                    .map(|f| {
                        let column = part
                            .column_by_name(f.name())
                            .ok_or_else(|| Error::schema(Location::file(path).column(f.name()), format!("missing (it is in {})", first.display())))?;
                        Ok(arrow::compute::cast(column, f.data_type())?)
                    })
                    .collect::<Result<Vec<_>>>()?;
                parts.push(RecordBatch::try_new(schema.clone(), columns).map_err(|e| Error::schema(Location::file(path), e.to_string()))?);
            }
            Ok((batch::concat(&schema, &parts)?, dir))
        }
    }
}

/// The task texts by `task_index`. wksp writes them as a `task` column; LeRobot (through pandas)
/// as the frame's index, an unnamed `__index_level_0__` column named in the `pandas` schema
/// metadata, as large strings.
fn read_tasks(path: &Path) -> Result<Vec<String>> {
    let tasks = read_whole(path)?;
    let index = batch::i64_column(&tasks, "task_index").map_err(|_| Error::schema(Location::file(path).column("task_index"), "missing or not int64"))?;
    let pandas_index = || -> Option<String> {
        let meta: serde_json::Value = serde_json::from_str(tasks.schema().metadata().get("pandas")?).ok()?;
        meta.get("index_columns")?.get(0)?.as_str().map(String::from)
    };
    let name = if tasks.column_by_name("task").is_some() { Some("task".to_string()) } else { pandas_index() };
    let text = name
        .as_deref()
        .and_then(|n| tasks.column_by_name(n))
        .and_then(|c| arrow::compute::cast(c, &DataType::Utf8).ok())
        .ok_or_else(|| Error::schema(Location::file(path).column("task"), "missing or not a string column (nor a string pandas index)"))?;
    let text = text.as_string::<i32>();
    let mut out = vec![String::new(); tasks.num_rows()];
    for r in 0..tasks.num_rows() {
        let i = index.value(r) as usize;
        let slot = out.get_mut(i).ok_or_else(|| Error::data(Location::file(path).column("task_index"), format!("task_index {i} out of range")))?;
        *slot = text.value(r).to_string();
    }
    Ok(out)
}

/// Each video feature's span per episode, from the episodes table's `videos/<key>/chunk_index`,
/// `file_index`, `from_timestamp` and `to_timestamp` columns.
fn read_video_spans(table: &RecordBatch, path: &Path, keys: &[String], episodes: &mut [EpisodeRecord]) -> Result<()> {
    for key in keys {
        let column = |what: &str, ty: &DataType| -> Result<arrow::array::ArrayRef> {
            let name = format!("videos/{key}/{what}");
            let loc = Location::file(path).column(&name);
            let c = table
                .column_by_name(&name)
                .ok_or_else(|| Error::schema(loc.clone(), format!("missing: the episodes table must say where {key}'s frames are")))?;
            let c = arrow::compute::cast(c, ty).map_err(|e| Error::schema(loc.clone(), format!("not a number column: {e}")))?;
            if let Some(row) = (0..c.len()).find(|&r| c.is_null(r)) {
                return Err(Error::data(loc.episode(episodes.get(row).map_or(0, |e| e.episode_index)), "null"));
            }
            Ok(c)
        };
        let (chunk, file) = (column("chunk_index", &DataType::Int64)?, column("file_index", &DataType::Int64)?);
        let (from, to) = (column("from_timestamp", &DataType::Float64)?, column("to_timestamp", &DataType::Float64)?);
        let (chunk, file) = (chunk.as_primitive::<arrow::datatypes::Int64Type>(), file.as_primitive::<arrow::datatypes::Int64Type>());
        let (from, to) = (from.as_primitive::<arrow::datatypes::Float64Type>(), to.as_primitive::<arrow::datatypes::Float64Type>());
        for (r, episode) in episodes.iter_mut().enumerate() {
            let at = |what: &str| Location::file(path).column(format!("videos/{key}/{what}")).episode(episode.episode_index);
            let index = |what: &str, v: i64| usize::try_from(v).map_err(|_| Error::data(at(what), format!("{v} is negative")));
            let (from, to) = (from.value(r), to.value(r));
            if !(from.is_finite() && to.is_finite() && 0.0 <= from && from <= to) {
                return Err(Error::data(at("from_timestamp"), format!("the span {from} s to {to} s is not a time range")));
            }
            let span = VideoSpan {
                chunk_index: index("chunk_index", chunk.value(r))?,
                file_index: index("file_index", file.value(r))?,
                from_timestamp: from,
                to_timestamp: to,
            };
            episode.videos.insert(key.clone(), span);
        }
    }
    Ok(())
}

/// Every episode's video file of `key` exists.
fn check_video_files(root: &Path, info: &DatasetInfo, key: &str, episodes: &[EpisodeRecord], episodes_path: &Path) -> Result<()> {
    let mut seen = std::collections::BTreeSet::new();
    for e in episodes {
        let Some(span) = e.videos.get(key) else { continue };
        if !seen.insert((span.chunk_index, span.file_index)) {
            continue;
        }
        let at = Location::file(episodes_path).column(key).episode(e.episode_index);
        let relative = info
            .video_file_path(key, span.chunk_index, span.file_index)
            .ok_or_else(|| Error::data(at.clone(), format!("meta/info.json's video_path {:?} is not a template wksp can fill", info.video_path)))?;
        if !root.join(&relative).is_file() {
            return Err(Error::data(at, format!("its video file {relative} does not exist")));
        }
    }
    Ok(())
}

fn check_totals(info: &DatasetInfo, info_path: &Path, episodes: &[EpisodeRecord], episodes_path: &Path) -> Result<()> {
    if episodes.len() != info.total_episodes {
        return Err(Error::data(
            Location::file(info_path),
            format!("total_episodes is {} but {} lists {} episodes", info.total_episodes, episodes_path.display(), episodes.len()),
        ));
    }
    let frames: usize = episodes.iter().map(|e| e.length).sum();
    if frames != info.total_frames {
        return Err(Error::data(
            Location::file(info_path),
            format!("total_frames is {} but the episode lengths in {} add up to {frames}", info.total_frames, episodes_path.display()),
        ));
    }
    Ok(())
}

/// Checks a data file's columns against the dataset's; gives its row count and the columns it
/// declares nullable.
fn check_file_schema(path: &Path, expected: &SchemaRef) -> Result<(usize, Vec<String>)> {
    let file = File::open(path).map_err(|e| Error::io(path, e))?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(|e| Error::parquet(path, e))?;
    let found = builder.schema();
    for field in expected.fields() {
        let loc = Location::file(path).column(field.name());
        let Ok(f) = found.field_with_name(field.name()) else {
            return Err(Error::schema(loc, "declared in meta/info.json but missing from the data file"));
        };
        if !schema::types_compatible(field.data_type(), f.data_type()) && !stored::is_stored_form(field.data_type(), f.data_type()) {
            return Err(Error::schema(loc, format!("meta/info.json declares {}, the file holds {}", field.data_type(), f.data_type())));
        }
    }
    if let Some(extra) = found.fields().iter().find(|f| expected.field_with_name(f.name()).is_err()) {
        return Err(Error::schema(Location::file(path).column(extra.name()), "in the data file but not declared in meta/info.json features"));
    }
    let nullable = found.fields().iter().filter(|f| f.is_nullable()).map(|f| f.name().clone()).collect();
    Ok((builder.metadata().file_metadata().num_rows() as usize, nullable))
}

/// Reorders and casts a file's batch to the dataset schema, then rejects nulls in key columns
/// and NaN in `action` and `observation.state`.
fn conform(raw: RecordBatch, schema: &SchemaRef, path: &Path) -> Result<RecordBatch> {
    let mut columns = Vec::with_capacity(schema.fields().len());
    for field in schema.fields() {
        let loc = Location::file(path).column(field.name());
        let col = raw.column_by_name(field.name()).ok_or_else(|| Error::schema(loc.clone(), "missing from the data file"))?;
        let col = stored::to_memory(col, field.data_type(), field.name())
            .map_err(|e| Error::schema(loc.clone(), format!("cannot read {} as {}: {e}", col.data_type(), field.data_type())))?;
        let col = if col.data_type() == field.data_type() {
            col.clone()
        } else {
            // Not safe: a value that does not fit (a vector of another length) is an error, never a null.
            let strict = arrow::compute::CastOptions { safe: false, ..Default::default() };
            arrow::compute::cast_with_options(&col, field.data_type(), &strict).map_err(|e| {
                let at = wrong_length_row(&col, field.data_type()).map_or_else(|| loc.clone(), |r| at_row(&raw, r, loc.clone()));
                Error::schema(at, format!("cannot read {} as {}: {e}", col.data_type(), field.data_type()))
            })?
        };
        if !field.is_nullable() && col.null_count() > 0 {
            let row = (0..col.len()).find(|&r| col.is_null(r)).unwrap_or(0);
            return Err(Error::data(at_row(&raw, row, loc), "null in a key column"));
        }
        columns.push(col);
    }
    let out = RecordBatch::try_new(schema.clone(), columns)?;
    // The vectors models read: every row present and every component finite.
    for name in [ACTION, OBSERVATION_STATE, WORKSPACE_TOKEN] {
        let Some(col) = out.column_by_name(name) else { continue };
        let DataType::FixedSizeList(_, n) = col.data_type() else { continue };
        let list = col.as_fixed_size_list();
        let Some(values) = list.values().as_primitive_opt::<Float32Type>() else { continue };
        let n = *n as usize;
        let start = list.offset() * n;
        let values = values.slice(start, list.len() * n);
        if let Some(r) = (0..list.len()).find(|&r| list.is_null(r)) {
            return Err(Error::data(at_row(&out, r, Location::file(path).column(name)), "null: every frame needs this vector"));
        }
        if let Some(i) = (0..values.len()).find(|&i| values.is_null(i) || !values.value(i).is_finite()) {
            let what = if values.is_null(i) { "null".to_string() } else { values.value(i).to_string() };
            let loc = at_row(&out, i / n, Location::file(path).column(name));
            return Err(Error::data(loc, format!("{what} in component {}", i % n)));
        }
    }
    Ok(out)
}

/// The first row of a variable list whose length is not the fixed length of `expected`.
fn wrong_length_row(column: &arrow::array::ArrayRef, expected: &DataType) -> Option<usize> {
    let DataType::FixedSizeList(_, n) = expected else { return None };
    let lengths: Vec<usize> = match column.data_type() {
        DataType::List(_) => column.as_list::<i32>().value_offsets().windows(2).map(|w| (w[1] - w[0]) as usize).collect(),
        DataType::LargeList(_) => column.as_list::<i64>().value_offsets().windows(2).map(|w| (w[1] - w[0]) as usize).collect(),
        _ => return None,
    };
    (0..column.len()).find(|&r| column.is_valid(r) && lengths[r] != *n as usize)
}

fn at_row(batch: &RecordBatch, row: usize, loc: Location) -> Location {
    let get = |name: &str| batch::i64_column(batch, name).ok().filter(|c| c.is_valid(row)).map(|c| c.value(row));
    let loc = match get(EPISODE_INDEX) {
        Some(e) => loc.episode(e),
        None => loc,
    };
    match get(FRAME_INDEX) {
        Some(f) => loc.frame(f),
        None => loc,
    }
}
