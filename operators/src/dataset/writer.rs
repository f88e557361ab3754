//! Writes a dataset, one episode at a time, atomically and resumably.
//!
//! # Schema
//! In: one-episode batches, all of the writer's schema, episodes in increasing order. The
//! `index` column is (re)assigned here: the global frame index in dataset order.
//! Out: the LeRobot v3 layout of [`crate::dataset`].
//!
//! # Atomicity and resume
//! The writer holds the lock `DIR.lock` ([`crate::core::lock`]) while it writes; a second
//! writer of the same output fails at once. Everything is written under `DIR.partial/`. A data file is written as `*.parquet.tmp` and
//! renamed when closed; then `progress.json` (rewritten atomically) records it with its
//! episodes. [`DatasetWriter::finish`] closes the last file, writes the metadata and renames
//! `DIR.partial` to `DIR` (a kill before that rename writes the last file's episodes again).
//! A writer created again with the same fingerprint keeps the closed files and reports their
//! episodes in [`DatasetWriter::committed`], so the caller skips them; with another
//! fingerprint the stale staging directory is discarded.
//!
//! # Appending
//! [`DatasetWriter::append`] grows a complete dataset (one wksp or LeRobot wrote) with new
//! episodes: the old files are hard-linked into the staging directory, the new episodes are
//! written beside them, and [`DatasetWriter::finish`] writes the metadata of the whole and swaps
//! the grown dataset in atomically ([`super::append`]). A reader sees the old dataset or the
//! grown one, never a mix; a killed append leaves the old one and resumes like a write. The
//! old dataset's last data file, if a writer of the whole would still have added episodes to
//! it, is written again with the new ones, so that growing a wksp dataset gives the files a
//! single writer of all its episodes gives; its complete row groups are copied as bytes and
//! only the rows of its last row group are encoded again ([`super::data_file`]), so an append
//! costs what it adds, not the size of the last file.
//!
//! [`DatasetWriter::replace`] writes every episode anew and swaps the result in the same way,
//! for rewrites of rows in place.
//!
//! # Videos
//! With [`WriterOptions::video`], every image column is stored as a `dtype: video` feature
//! instead of PNG bytes in the data files: each episode's frames of each camera become one MP4
//! ([`super::video::encode_mp4`]) at `videos/<camera>/chunk-XXX/file-XXX.mp4`, file k for the
//! k-th episode written, and the episodes table gives its span. A video is written (to a
//! temporary name, then renamed) as its episode is; resuming keeps those of committed
//! episodes only.
//!
//! # Content hashes
//! Each data file's SHA-256 is computed from the bytes as they are written (so it costs no
//! second read; videos, which FFmpeg writes, are read once more at finish) and recorded in
//! `info.json` as `wksp_data_sha256`, by relative path: `sha256sum`
//! checks it, and a downstream stage's fingerprint covers it ([`DatasetInfo::identity`]), so a
//! rebuilt input with other numbers is a new input, not an up-to-date one.

use std::collections::{BTreeSet, HashMap, HashSet};
use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow::array::{
    Array, ArrayRef, ArrowPrimitiveType, Float64Array, Int64Array, ListArray, ListBuilder, PrimitiveArray, RecordBatch, StringArray, StringBuilder,
};
use arrow::buffer::{NullBuffer, OffsetBuffer};
use arrow::datatypes::{DataType, Field, Float64Type, Schema, SchemaRef, UInt64Type};
use indexmap::IndexMap;
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use super::data_file::{DataFileWriter, ROW_GROUP_ROWS, complete_row_groups, read_metadata};
use super::info::{DatasetInfo, EpisodeRecord, StageRecord, VideoSpan, feature_of};
use super::stats::FeatureStats;
use super::{CODEBASE_VERSION, DATA_PATH_TEMPLATE, EPISODES_PATH, INFO_PATH, PARTIAL_SUFFIX, STATS_PATH, TASKS_PATH, data_file_path};
use crate::core::batch;
use crate::core::error::{Error, Location, Result};
use crate::core::lock::DirLock;
use crate::core::schema::{EPISODE_INDEX, INDEX};

/// Size bounds of the files a writer produces.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct WriterOptions {
    /// A data file is closed once it holds at least this many bytes (checked between episodes,
    /// so an episode never spans two files).
    pub data_file_bytes: u64,
    /// Data files per chunk directory.
    pub chunks_size: usize,
    /// Store image columns as MP4 videos (see the module docs).
    #[serde(default)]
    pub video: bool,
}

impl Default for WriterOptions {
    fn default() -> Self {
        Self { data_file_bytes: super::DEFAULT_DATA_FILE_SIZE_MB * 1024 * 1024, chunks_size: super::DEFAULT_CHUNKS_SIZE, video: false }
    }
}

/// Dataset-level facts the writer records beside the frames.
#[derive(Debug, Clone, PartialEq)]
pub struct DatasetMeta {
    /// Frames per second.
    pub fps: u32,
    /// Robot name.
    pub robot_type: Option<String>,
    /// Task texts; `task_index` points into this list.
    pub tasks: Vec<String>,
    /// Component names of vector features, by column.
    pub names: HashMap<String, Vec<String>>,
    /// The stages that produced the data, oldest first; the last one's fingerprint identifies
    /// the output for resuming.
    pub stages: Vec<StageRecord>,
}

impl DatasetMeta {
    fn fingerprint(&self) -> String {
        self.stages.last().map(|s| s.fingerprint.clone()).unwrap_or_default()
    }
}

#[derive(Debug, Default, Serialize, Deserialize)]
struct Progress {
    fingerprint: String,
    /// Closed data files, as (chunk, file).
    files: Vec<(usize, usize)>,
    /// The SHA-256 (hex) of each closed file, as `files` (empty in progress files of writers
    /// older than content hashes: such files are hashed by reading them at finish).
    #[serde(default)]
    hashes: Vec<String>,
    /// Episodes in the closed files, in order.
    episodes: Vec<EpisodeRecord>,
}

struct OpenFile {
    chunk: usize,
    file: usize,
    tmp: PathBuf,
    writer: DataFileWriter<HashingFile>,
    episodes: Vec<EpisodeRecord>,
}

/// Writes one dataset; see the module docs.
pub struct DatasetWriter {
    root: PathBuf,
    staging: PathBuf,
    schema: SchemaRef,
    /// `schema` as the data files store it (`stored`: the forms LeRobot's loader accepts),
    /// without the columns stored as videos.
    stored: SchemaRef,
    /// The columns of `schema` the data files hold (all but the videos), by position.
    stored_columns: Vec<usize>,
    /// The image columns stored as videos, with their `[height, width, 3]`.
    videos: Vec<(String, [usize; 3])>,
    meta: DatasetMeta,
    options: WriterOptions,
    progress: Progress,
    open: Option<OpenFile>,
    /// Appending: [`Self::finish`] replaces the complete dataset at `root` instead of creating it.
    replaces: bool,
    /// Appending to a dataset of another column order: where each of its columns is in the
    /// episodes given.
    reorder: Option<Vec<usize>>,
    /// Held while writing: a second writer of the same output fails at once.
    _lock: DirLock,
}

impl DatasetWriter {
    /// Starts (or resumes) writing the dataset `root` with frames of `schema`.
    pub fn create(root: &Path, schema: SchemaRef, meta: DatasetMeta, options: WriterOptions) -> Result<Self> {
        let lock = DirLock::acquire(root, "output")?;
        if root.join(INFO_PATH).exists() {
            return Err(Error::Config(format!("{} already holds a dataset; remove it or choose another output", root.display())));
        }
        let key = resume_key(&meta.fingerprint(), &options);
        Self::start(root, schema, meta, options, key, false, lock)
    }

    /// Starts (or resumes) writing a dataset that replaces the complete one at `root` when
    /// [`Self::finish`] commits it (atomically, as an append does): every episode is written
    /// anew, so it serves rewrites of a dataset's rows in place (`wksp relabel`). The old
    /// dataset stays readable until the commit.
    pub fn replace(root: &Path, schema: SchemaRef, meta: DatasetMeta, options: WriterOptions) -> Result<Self> {
        let lock = DirLock::acquire(root, "output")?;
        let base = DatasetInfo::load(&root.join(INFO_PATH))?;
        let key = format!("{}+replace:{}", resume_key(&meta.fingerprint(), &options), base.identity());
        Self::start(root, schema, meta, options, key, true, lock)
    }

    fn start(root: &Path, schema: SchemaRef, meta: DatasetMeta, options: WriterOptions, fingerprint: String, replaces: bool, lock: DirLock) -> Result<Self> {
        for key in crate::core::schema::FRAME_KEY_COLUMNS {
            if schema.column_with_name(key).is_none() {
                return Err(Error::schema(Location::default().column(key), "the dataset writer needs every key column"));
            }
        }
        // Every column must have a LeRobot feature: fail now, not after the data is written.
        for f in schema.fields() {
            feature_of(f, None)?;
            super::stored::check_columns(f)?;
        }
        let (stored_columns, stored, videos) = stored_layout(&schema, &options)?;
        let staging = partial_dir(root);
        let progress = staged_progress(&staging, fingerprint, |_, fingerprint| Ok(Progress { fingerprint, ..Progress::default() }))?;
        Ok(Self {
            root: root.to_path_buf(),
            staging,
            schema,
            stored,
            stored_columns,
            videos,
            meta,
            options,
            progress,
            open: None,
            replaces,
            reorder: None,
            _lock: lock,
        })
    }

    /// Starts (or resumes) appending episodes of `schema` to the complete dataset at `root`;
    /// see the module docs. Its episodes are [`Self::committed`]; new episodes must come after
    /// them. `meta` describes the grown dataset (its `stages`, the provenance of the whole; the
    /// dataset's tasks first); names and robot type missing from it are kept from the dataset.
    /// The chunk size is the dataset's.
    pub fn append(root: &Path, schema: SchemaRef, mut meta: DatasetMeta, mut options: WriterOptions) -> Result<Self> {
        let lock = DirLock::acquire(root, "output")?;
        let base = super::Dataset::open(root)?;
        // New episodes are written in the dataset's column order.
        let order = super::append::check_appendable(&base, &schema, meta.fps, &meta.tasks, options.video)?;
        let reorder = (!order.iter().copied().eq(0..order.len())).then(|| order.clone());
        let schema = match &reorder {
            Some(order) => Arc::new(schema.project(order)?),
            None => schema,
        };
        options.chunks_size = base.info().chunks_size.max(1);
        meta.robot_type = meta.robot_type.or_else(|| base.info().robot_type.clone());
        for (name, feature) in &base.info().features {
            if let Some(names) = &feature.names {
                meta.names.entry(name.clone()).or_insert_with(|| names.clone());
            }
        }
        let (stored_columns, stored, videos) = stored_layout(&schema, &options)?;
        let records = super::append::full_episode_records(&base)?;
        let files: Vec<(usize, usize)> = records.iter().map(|r| (r.data_chunk_index, r.data_file_index)).fold(Vec::new(), |mut files, f| {
            if files.last() != Some(&f) {
                files.push(f);
            }
            files
        });
        // The last file is written again where it is wksp's own layout and stored form, as a
        // writer of the whole would have gone on filling it (one that was full closes again
        // after the same episode: the size checks are the same).
        let rewrite = files.last().copied().filter(|&(chunk, file)| {
            let position = files.len() - 1;
            base.info().wksp_version.is_some()
                && (chunk, file) == (position / options.chunks_size, position % options.chunks_size)
                && parquet_schema(&root.join(data_file_path(chunk, file))).is_some_and(|s| s.fields() == stored.fields())
        });
        let staging = partial_dir(root);
        let key = format!("{}+append:{}", resume_key(&meta.fingerprint(), &options), base.info().identity());
        // A fresh staging directory starts with the old files linked in, as closed files.
        let progress = staged_progress(&staging, key, |staging, fingerprint| {
            let kept: Vec<(usize, usize)> = files.iter().copied().filter(|f| Some(*f) != rewrite).collect();
            let episodes: Vec<EpisodeRecord> = records.iter().filter(|r| Some((r.data_chunk_index, r.data_file_index)) != rewrite).cloned().collect();
            let known = base.info().wksp_data_sha256.clone().unwrap_or_default();
            let mut hashes: Vec<String> = kept.iter().filter_map(|&(c, f)| known.get(&data_file_path(c, f)).cloned()).collect();
            if hashes.len() != kept.len() {
                hashes.clear(); // hashed by reading them at finish
            }
            for &(chunk, file) in &kept {
                let relative = data_file_path(chunk, file);
                super::append::link_or_copy(&root.join(&relative), &staging.join(&relative))?;
            }
            for record in &episodes {
                link_videos(root, staging, record)?;
            }
            Ok(Progress { fingerprint, files: kept, hashes, episodes })
        })?;
        let mut writer = Self {
            root: root.to_path_buf(),
            staging,
            schema,
            stored,
            stored_columns,
            videos,
            meta,
            options,
            progress,
            open: None,
            replaces: true,
            reorder,
            _lock: lock,
        };
        if let Some(file) = rewrite {
            let episodes: Vec<EpisodeRecord> = records.into_iter().filter(|r| (r.data_chunk_index, r.data_file_index) == file).collect();
            // A resumed append may have rolled its first episodes over into closed files already.
            let committed: HashSet<i64> = writer.progress.episodes.iter().map(|e| e.episode_index).collect();
            let done = episodes.iter().take_while(|e| committed.contains(&e.episode_index)).count();
            if done < episodes.len() {
                writer.write_again(root, file, episodes, done, base.info().data_files_size_in_mb)?;
            }
        }
        Ok(writer)
    }

    /// Writes the episodes of the old dataset's data file `file` (at `root`) again, as a writer
    /// of the whole would have written them: its complete row groups are copied as they are
    /// ([`super::data_file`]), the rows after them encoded again, one write per episode (or
    /// episode part), with the same size checks. The copy needs a file bound no smaller than
    /// the one the dataset was written with (`old_bound_mb`, as `info.json` rounds it up): a
    /// smaller one may close the file after an earlier episode, so then every row is written
    /// again, and the old episodes roll over into new files. The first `done` episodes were
    /// rolled over into closed files by an interrupted append: it goes on after them.
    fn write_again(&mut self, root: &Path, (chunk, file): (usize, usize), episodes: Vec<EpisodeRecord>, done: usize, old_bound_mb: u64) -> Result<()> {
        let path = root.join(data_file_path(chunk, file));
        let source = File::open(&path).map_err(|e| Error::io(&path, e))?;
        let metadata = read_metadata(&source).map_err(|e| Error::parquet(&path, e))?;
        let copy = done == 0 && self.options.data_file_bytes >= old_bound_mb * 1024 * 1024;
        let copied_groups = if copy { complete_row_groups(&metadata) } else { 0 };
        let copied = copied_groups * ROW_GROUP_ROWS;
        let rows = super::reader::read_row_groups(&path, copied_groups..metadata.num_row_groups())?;
        if copied_groups > 0 {
            let open = self.open.insert(self.open_file()?);
            // It reads the old file and writes the new one: the error names both.
            let into = |e| Error::parquet(&path, parquet::errors::ParquetError::General(format!("copying its row groups into {}: {e}", open.tmp.display())));
            open.writer.copy_row_groups(&source, &metadata, 0..copied_groups).map_err(into)?;
        }
        let start = episodes.first().map_or(0, |e| e.dataset_from_index);
        let last = episodes.len().saturating_sub(1);
        for (k, record) in episodes.into_iter().enumerate().skip(done) {
            link_videos(root, &self.staging, &record)?;
            let from = (record.dataset_from_index - start) as usize;
            let to = from + record.length;
            if self.open.is_none() {
                self.open = Some(self.open_file()?);
            }
            let open = self.open.as_mut().ok_or_else(|| Error::Internal("no open data file".into()))?;
            if to > copied {
                let from = from.max(copied);
                let frames = rows.slice(from - copied, to - from);
                let frames = RecordBatch::try_new(self.stored.clone(), frames.columns().to_vec())?;
                open.writer.write(&frames).map_err(|e| Error::parquet(&open.tmp, e))?;
            }
            open.episodes.push(EpisodeRecord { data_chunk_index: open.chunk, data_file_index: open.file, ..record });
            // An episode inside the copied row groups did not close the file (it went on); the
            // last one may have.
            let checked = to > copied || k == last;
            if checked && open.writer.bytes_written() as u64 + open.writer.in_progress_size() as u64 >= self.options.data_file_bytes {
                self.close_file()?;
            }
        }
        Ok(())
    }

    /// Episodes a writer of `root` with `fingerprint` would resume from, read without touching
    /// anything (for processes that do not write).
    pub fn committed_in(root: &Path, fingerprint: &str, options: &WriterOptions) -> Result<Vec<EpisodeRecord>> {
        let key = resume_key(fingerprint, options);
        Ok(read_progress(&partial_dir(root))?.filter(|p| p.fingerprint == key).map(|p| p.episodes).unwrap_or_default())
    }

    /// The episodes an appending writer of `root` with `fingerprint` would start from (the
    /// dataset's and those of an interrupted append), read without touching anything.
    pub fn committed_in_append(root: &Path, fingerprint: &str, options: &WriterOptions) -> Result<Vec<i64>> {
        let base = super::Dataset::open(root)?;
        let options = WriterOptions { chunks_size: base.info().chunks_size.max(1), ..*options };
        let key = format!("{}+append:{}", resume_key(fingerprint, &options), base.info().identity());
        let mut episodes: Vec<i64> = base.episodes().iter().map(|e| e.episode_index).collect();
        if let Some(p) = read_progress(&partial_dir(root))?.filter(|p| p.fingerprint == key) {
            let last = episodes.last().copied();
            episodes.extend(p.episodes.iter().map(|e| e.episode_index).filter(|e| last.is_none_or(|l| *e > l)));
        }
        Ok(episodes)
    }

    /// Episodes already written: by an earlier, interrupted writer of the same output, and,
    /// when appending, the dataset's own.
    pub fn committed(&self) -> Vec<&EpisodeRecord> {
        self.progress.episodes.iter().chain(self.open.iter().flat_map(|o| &o.episodes)).collect()
    }

    /// The schema of the frames.
    pub fn schema(&self) -> &SchemaRef {
        &self.schema
    }

    fn last_episode(&self) -> Option<&EpisodeRecord> {
        self.open.as_ref().and_then(|o| o.episodes.last()).or(self.progress.episodes.last())
    }

    /// Appends one episode's frames.
    pub fn write_episode(&mut self, frames: &RecordBatch) -> Result<()> {
        let reordered;
        let frames = match &self.reorder {
            Some(order) => {
                reordered = frames.project(order)?;
                &reordered
            }
            None => frames,
        };
        if frames.schema().fields() != self.schema.fields() {
            return Err(Error::Internal(format!("episode batch schema {:?} differs from the writer's {:?}", frames.schema(), self.schema)));
        }
        let episode = batch::episode_of(frames)?;
        let (from, last) = match self.last_episode() {
            Some(r) => (r.dataset_to_index, Some(r.episode_index)),
            None => (0, None),
        };
        if last.is_some_and(|l| episode <= l) {
            return Err(Error::data(
                Location::default().column(EPISODE_INDEX).episode(episode),
                format!("episodes must be written in increasing order; {} came before", last.unwrap_or(0)),
            ));
        }
        let n = frames.num_rows();
        let frames = with_index(frames, from)?;
        let stats = frames
            .schema()
            .fields()
            .iter()
            .zip(frames.columns())
            .filter_map(|(f, c)| FeatureStats::of_column(c).map(|s| (f.name().clone(), s)))
            .collect::<IndexMap<_, _>>();
        let tasks = self.episode_tasks(&frames, episode)?;
        let videos = self.write_videos(&frames, episode)?;
        if self.open.is_none() {
            self.open = Some(self.open_file()?);
        }
        let open = self.open.as_mut().ok_or_else(|| Error::Internal("no open data file".into()))?;
        let stored = super::stored::to_stored(&frames.project(&self.stored_columns)?, &self.stored)?;
        open.writer.write(&stored).map_err(|e| Error::parquet(&open.tmp, e))?;
        open.episodes.push(EpisodeRecord {
            episode_index: episode,
            tasks,
            length: n,
            data_chunk_index: open.chunk,
            data_file_index: open.file,
            dataset_from_index: from,
            dataset_to_index: from + n as i64,
            stats,
            videos,
        });
        if open.writer.bytes_written() as u64 + open.writer.in_progress_size() as u64 >= self.options.data_file_bytes {
            self.close_file()?;
        }
        Ok(())
    }

    /// Encodes each video column of one episode's `frames` as the MP4 of the next episode
    /// position; returns their spans.
    fn write_videos(&self, frames: &RecordBatch, episode: i64) -> Result<IndexMap<String, VideoSpan>> {
        // One file per episode and camera, after every file the dataset has (a dataset LeRobot
        // wrote may hold several episodes per file).
        let written = self.progress.episodes.iter().chain(self.open.iter().flat_map(|o| &o.episodes));
        let position = written.flat_map(|e| e.videos.values()).map(|s| s.chunk_index * self.options.chunks_size + s.file_index + 1).max().unwrap_or(0);
        let (chunk, file) = (position / self.options.chunks_size, position % self.options.chunks_size);
        let mut spans = IndexMap::new();
        for (name, [height, width, _]) in &self.videos {
            let at = |frame: usize| Location::default().column(name).episode(episode).frame(frame as i64);
            let images = batch::png_rows(frames, name)?
                .iter()
                .enumerate()
                .map(|(t, png)| {
                    let png = png.ok_or_else(|| Error::data(at(t), batch::NO_IMAGE_BYTES))?;
                    crate::vision::RgbImage::from_png(png, &at(t).to_string())
                })
                .collect::<Result<Vec<_>>>()?;
            // The declared size is what readers check the decoded frames against.
            if let Some(t) = images.iter().position(|im| (im.height, im.width) != (*height, *width)) {
                let found = &images[t];
                return Err(Error::data(at(t), format!("a {}x{} frame in a column of {height}x{width} frames", found.height, found.width)));
            }
            let relative = video_file_path(name, chunk, file);
            let path = self.staging.join(&relative);
            let dir = path.parent().ok_or_else(|| Error::Internal("video path has no parent".into()))?;
            std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
            let tmp = path.with_extension("mp4.tmp");
            super::video::encode_mp4(&tmp, &images, self.meta.fps, &Location::default().column(name).episode(episode))?;
            std::fs::rename(&tmp, &path).map_err(|e| Error::io(&path, e))?;
            let to = frames.num_rows() as f64 / f64::from(self.meta.fps.max(1));
            spans.insert(name.clone(), VideoSpan { chunk_index: chunk, file_index: file, from_timestamp: 0.0, to_timestamp: to });
        }
        Ok(spans)
    }

    fn episode_tasks(&self, frames: &RecordBatch, episode: i64) -> Result<Vec<String>> {
        let indices: BTreeSet<i64> = batch::i64_column(frames, crate::core::schema::TASK_INDEX)?.values().iter().copied().collect();
        indices
            .into_iter()
            .map(|i| {
                self.meta.tasks.get(i as usize).cloned().ok_or_else(|| {
                    Error::data(
                        Location::default().column(crate::core::schema::TASK_INDEX).episode(episode),
                        format!("task_index {i} but only {} tasks are known", self.meta.tasks.len()),
                    )
                })
            })
            .collect()
    }

    fn open_file(&self) -> Result<OpenFile> {
        let n = self.progress.files.iter().map(|&(c, f)| c * self.options.chunks_size + f + 1).max().unwrap_or(0);
        let (chunk, file) = (n / self.options.chunks_size, n % self.options.chunks_size);
        let path = self.staging.join(data_file_path(chunk, file));
        let dir = path.parent().ok_or_else(|| Error::Internal("data path has no parent".into()))?;
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        let tmp = path.with_extension("parquet.tmp");
        let f = HashingFile { file: File::create(&tmp).map_err(|e| Error::io(&tmp, e))?, hash: Sha256::new() };
        let props = WriterProperties::builder().set_compression(Compression::SNAPPY).build();
        let writer = DataFileWriter::try_new(f, self.stored.clone(), props).map_err(|e| Error::parquet(&tmp, e))?;
        Ok(OpenFile { chunk, file, tmp, writer, episodes: Vec::new() })
    }

    /// Closes the open data file and records it in `progress.json`.
    fn close_file(&mut self) -> Result<()> {
        if self.close_open()? { write_progress(&self.staging, &self.progress) } else { Ok(()) }
    }

    /// Closes the open data file, if any, and adds it to the progress in memory only.
    fn close_open(&mut self) -> Result<bool> {
        let Some(open) = self.open.take() else { return Ok(false) };
        let HashingFile { file, hash } = open.writer.into_inner().map_err(|e| Error::parquet(&open.tmp, e))?;
        file.sync_all().map_err(|e| Error::io(&open.tmp, e))?;
        let path = self.staging.join(data_file_path(open.chunk, open.file));
        std::fs::rename(&open.tmp, &path).map_err(|e| Error::io(&path, e))?;
        if self.progress.hashes.len() == self.progress.files.len() {
            self.progress.hashes.push(super::hex(&hash.finalize()));
        }
        self.progress.files.push((open.chunk, open.file));
        self.progress.episodes.extend(open.episodes);
        Ok(true)
    }

    /// Closes the last data file, writes the metadata and moves the dataset into place.
    pub fn finish(mut self) -> Result<DatasetInfo> {
        // The commit follows: recording the last file first would cost a write of every
        // episode's record, and a kill before the commit only has its episodes written again.
        self.close_open()?;
        let episodes = &self.progress.episodes;
        let total_frames = episodes.last().map_or(0, |e| e.dataset_to_index) as usize;
        let mut data_sha256 = IndexMap::new();
        for (k, &(chunk, file)) in self.progress.files.iter().enumerate() {
            let relative = data_file_path(chunk, file);
            let hash = match self.progress.hashes.get(k) {
                Some(h) if self.progress.hashes.len() == self.progress.files.len() => h.clone(),
                _ => super::sha256_of_file(&self.staging.join(&relative))?,
            };
            data_sha256.insert(relative, hash);
        }
        for e in episodes {
            for (name, span) in &e.videos {
                let relative = video_file_path(name, span.chunk_index, span.file_index);
                data_sha256.insert(relative.clone(), super::sha256_of_file(&self.staging.join(&relative))?);
            }
        }
        // Features describe the stored columns, the form LeRobot's loader reads, and the
        // videos, in the frames' column order.
        let mut stored = self.stored.fields().iter();
        let features = self
            .schema
            .fields()
            .iter()
            .map(|f| {
                if let Some((_, shape)) = self.videos.iter().find(|(v, _)| v == f.name()) {
                    return Ok((f.name().clone(), video_feature(*shape, self.meta.fps)));
                }
                let f = stored.next().ok_or_else(|| Error::Internal("fewer stored columns than frame columns".into()))?;
                Ok((f.name().clone(), feature_of(f, self.meta.names.get(f.name()).cloned())?))
            })
            .collect::<Result<IndexMap<_, _>>>()?;
        let info = DatasetInfo {
            codebase_version: CODEBASE_VERSION.into(),
            robot_type: self.meta.robot_type.clone(),
            total_episodes: episodes.len(),
            total_frames,
            total_tasks: self.meta.tasks.len(),
            chunks_size: self.options.chunks_size,
            data_files_size_in_mb: self.options.data_file_bytes.div_ceil(1024 * 1024),
            video_files_size_in_mb: super::DEFAULT_VIDEO_FILE_SIZE_MB,
            fps: self.meta.fps,
            splits: [("train".to_string(), format!("0:{}", episodes.len()))].into(),
            data_path: DATA_PATH_TEMPLATE.into(),
            video_path: (!self.videos.is_empty()).then(|| super::VIDEO_PATH_TEMPLATE.to_string()),
            features,
            wksp_stages: self.meta.stages.clone(),
            wksp_version: Some(env!("CARGO_PKG_VERSION").to_string()),
            wksp_data_sha256: Some(data_sha256),
        };
        write_parquet(&self.staging.join(TASKS_PATH), &tasks_batch(&self.meta.tasks)?)?;
        write_parquet(&self.staging.join(EPISODES_PATH), &episodes_batch(episodes)?)?;
        let mut stats = IndexMap::new();
        for name in info.features.keys() {
            let parts: Vec<&FeatureStats> = episodes.iter().filter_map(|e| e.stats.get(name)).collect();
            if let Some(s) = FeatureStats::merge(&parts) {
                stats.insert(name.clone(), s);
            }
        }
        write_json(&self.staging.join(STATS_PATH), &stats)?;
        write_json(&self.staging.join(INFO_PATH), &info)?;
        let progress = self.staging.join("progress.json");
        std::fs::remove_file(&progress).map_err(|e| Error::io(&progress, e))?;
        if self.replaces {
            super::append::replace_dir(&self.staging, &self.root)?;
        } else {
            std::fs::rename(&self.staging, &self.root).map_err(|e| Error::io(&self.root, e))?;
        }
        Ok(info)
    }
}

/// A data file being written, hashed as its bytes go by.
struct HashingFile {
    file: File,
    hash: Sha256,
}

impl Write for HashingFile {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let n = self.file.write(buf)?;
        self.hash.update(&buf[..n]);
        Ok(n)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.file.flush()
    }
}

/// Which columns the data files hold, in their stored form, and which are stored as videos.
#[allow(clippy::type_complexity)]
fn stored_layout(schema: &SchemaRef, options: &WriterOptions) -> Result<(Vec<usize>, SchemaRef, Vec<(String, [usize; 3])>)> {
    let videos: Vec<(String, [usize; 3])> = match options.video {
        true => schema.fields().iter().filter_map(|f| Some((f.name().clone(), crate::core::schema::image_shape(f)?))).collect(),
        false => Vec::new(),
    };
    if let Some((name, [h, w, _])) = videos.iter().find(|(_, [h, w, _])| h % 2 == 1 || w % 2 == 1) {
        return Err(Error::schema(Location::default().column(name), format!("{h}x{w} frames cannot be stored as video: H.264 in yuv420p needs even sides")));
    }
    let stored_columns: Vec<usize> = (0..schema.fields().len()).filter(|&i| !videos.iter().any(|(v, _)| v == schema.field(i).name())).collect();
    let stored = super::stored::stored_schema(&schema.project(&stored_columns)?);
    Ok((stored_columns, stored, videos))
}

/// The Arrow schema a Parquet file's footer gives, if it can be read.
fn parquet_schema(path: &Path) -> Option<SchemaRef> {
    let file = File::open(path).ok()?;
    parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file).ok().map(|b| b.schema().clone())
}

/// The progress of the staging directory `staging`: an interrupted writer's when its key is
/// `fingerprint` (its uncommitted files discarded), else that of a fresh staging directory,
/// which `fresh` fills before its progress is recorded.
fn staged_progress(staging: &Path, fingerprint: String, fresh: impl FnOnce(&Path, String) -> Result<Progress>) -> Result<Progress> {
    if let Some(p) = read_progress(staging)?.filter(|p| p.fingerprint == fingerprint) {
        discard_uncommitted(staging, &p)?;
        return Ok(p);
    }
    if staging.exists() {
        std::fs::remove_dir_all(staging).map_err(|e| Error::io(staging, e))?;
    }
    std::fs::create_dir_all(staging.join("meta")).map_err(|e| Error::io(staging, e))?;
    let p = fresh(staging, fingerprint)?;
    write_progress(staging, &p)?;
    Ok(p)
}

/// Links an old episode's videos (at `root`) into `staging`.
fn link_videos(root: &Path, staging: &Path, record: &EpisodeRecord) -> Result<()> {
    for (name, span) in &record.videos {
        let relative = video_file_path(name, span.chunk_index, span.file_index);
        super::append::link_or_copy(&root.join(&relative), &staging.join(&relative))?;
    }
    Ok(())
}

/// The staging directory of a dataset being written at `root`.
pub fn partial_dir(root: &Path) -> PathBuf {
    let mut name = root.file_name().map(|n| n.to_os_string()).unwrap_or_default();
    name.push(PARTIAL_SUFFIX);
    root.with_file_name(name)
}

fn with_index(frames: &RecordBatch, from: i64) -> Result<RecordBatch> {
    let (i, _) = frames.schema().column_with_name(INDEX).ok_or_else(|| Error::Internal("no index column".into()))?;
    let mut columns = frames.columns().to_vec();
    columns[i] = Arc::new(Int64Array::from_iter_values(from..from + frames.num_rows() as i64));
    Ok(RecordBatch::try_new(frames.schema(), columns)?)
}

fn read_progress(staging: &Path) -> Result<Option<Progress>> {
    let path = staging.join("progress.json");
    match std::fs::read_to_string(&path) {
        Ok(text) => Ok(serde_json::from_str(&text).ok()),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(Error::io(path, e)),
    }
}

/// `progress.json`, compact: it is rewritten as files close and holds every episode's record.
fn write_progress(staging: &Path, progress: &Progress) -> Result<()> {
    let path = staging.join("progress.json");
    let bytes = serde_json::to_vec(progress).map_err(|e| Error::Json { path: path.clone(), source: e })?;
    write_atomic(&path, &bytes)
}

/// What an interrupted write must match to be resumed: the output's fingerprint, and how its
/// frames are stored (a write with videos does not resume one without).
fn resume_key(fingerprint: &str, options: &WriterOptions) -> String {
    if options.video { format!("{fingerprint}+video") } else { fingerprint.to_string() }
}

/// The relative path of the video of camera `key` in file `file_index` of chunk `chunk_index`.
fn video_file_path(key: &str, chunk_index: usize, file_index: usize) -> String {
    format!("videos/{key}/chunk-{chunk_index:03}/file-{file_index:03}.mp4")
}

/// The `info.json` feature of a video camera of `[height, width, 3]` frames at `fps`, with
/// the `info` keys LeRobot writes.
fn video_feature([height, width, channels]: [usize; 3], fps: u32) -> super::Feature {
    let info = serde_json::json!({
        "video.height": height, "video.width": width, "video.codec": super::video::CODEC,
        "video.pix_fmt": super::video::PIXEL_FORMAT, "video.is_depth_map": false, "video.fps": fps,
        "video.channels": channels, "has_audio": false,
    });
    let info = info.as_object().map(|o| o.iter().map(|(k, v)| (k.clone(), v.clone())).collect());
    super::Feature {
        dtype: "video".into(),
        shape: vec![height as i64, width as i64, channels as i64],
        names: Some(vec!["height".into(), "width".into(), "channels".into()]),
        info,
    }
}

/// Removes data files that `progress` does not list (a half-written file of a killed writer),
/// and videos of episodes it does not list.
fn discard_uncommitted(staging: &Path, progress: &Progress) -> Result<()> {
    let videos: BTreeSet<PathBuf> =
        progress.episodes.iter().flat_map(|e| e.videos.iter().map(|(k, s)| staging.join(video_file_path(k, s.chunk_index, s.file_index)))).collect();
    remove_files_except(&staging.join("videos"), &videos)?;
    let data: BTreeSet<PathBuf> = progress.files.iter().map(|&(c, f)| staging.join(data_file_path(c, f))).collect();
    remove_files_except(&staging.join("data"), &data)
}

/// Removes every file under `dir` (recursively) but those in `keep`.
fn remove_files_except(dir: &Path, keep: &BTreeSet<PathBuf>) -> Result<()> {
    let Ok(entries) = std::fs::read_dir(dir) else { return Ok(()) };
    for entry in entries.flatten() {
        let path = entry.path();
        if path.is_dir() {
            remove_files_except(&path, keep)?;
        } else if !keep.contains(&path) {
            std::fs::remove_file(&path).map_err(|e| Error::io(&path, e))?;
        }
    }
    Ok(())
}

/// Writes `value` as pretty JSON atomically (temp file, then rename).
pub fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<()> {
    let text = serde_json::to_string_pretty(value).map_err(|e| Error::Json { path: path.to_path_buf(), source: e })?;
    write_atomic(path, text.as_bytes())
}

/// Writes `bytes` to `path` atomically (temp file in the same directory, fsync, rename).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    }
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, bytes).map_err(|e| Error::io(&tmp, e))?;
    File::open(&tmp).and_then(|f| f.sync_all()).map_err(|e| Error::io(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))
}

/// Writes one batch as a Parquet file, atomically.
pub fn write_parquet(path: &Path, batch: &RecordBatch) -> Result<()> {
    let mut bytes = Vec::new();
    let mut writer = ArrowWriter::try_new(&mut bytes, batch.schema(), None).map_err(|e| Error::parquet(path, e))?;
    writer.write(batch).map_err(|e| Error::parquet(path, e))?;
    writer.close().map_err(|e| Error::parquet(path, e))?;
    write_atomic(path, &bytes)
}

/// `meta/tasks.parquet`: `task_index`, and `task` marked as the pandas index, as LeRobot reads it.
fn tasks_batch(tasks: &[String]) -> Result<RecordBatch> {
    let pandas = serde_json::json!({
        "index_columns": ["task"],
        "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode", "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": null},
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": null}
        ],
        "creator": {"library": "wksp", "version": env!("CARGO_PKG_VERSION")},
        "pandas_version": "2.2.3"
    });
    let schema = Schema::new(vec![Field::new("task_index", DataType::Int64, false), Field::new("task", DataType::Utf8, false)])
        .with_metadata(HashMap::from([("pandas".to_string(), pandas.to_string())]));
    Ok(RecordBatch::try_new(
        Arc::new(schema),
        vec![Arc::new(Int64Array::from_iter_values(0..tasks.len() as i64)), Arc::new(StringArray::from_iter_values(tasks))],
    )?)
}

/// A list column of one list of numbers per episode (`row`), null where it gives none; built
/// from flat buffers, as the list builders would build it value by value.
fn list_column<T: ArrowPrimitiveType>(episodes: &[EpisodeRecord], row: impl Fn(&EpisodeRecord) -> Option<&[T::Native]>) -> Result<ArrayRef> {
    let mut values: Vec<T::Native> = Vec::new();
    let mut lengths = Vec::with_capacity(episodes.len());
    let mut valid = Vec::with_capacity(episodes.len());
    for e in episodes {
        let list = row(e);
        values.extend_from_slice(list.unwrap_or_default());
        lengths.push(list.map_or(0, <[T::Native]>::len));
        valid.push(list.is_some());
    }
    let nulls = valid.contains(&false).then(|| NullBuffer::from(valid));
    let field = Arc::new(Field::new_list_field(T::DATA_TYPE, true));
    Ok(Arc::new(ListArray::try_new(field, OffsetBuffer::from_lengths(lengths), Arc::new(PrimitiveArray::<T>::from_iter_values(values)), nulls)?))
}

/// The episodes table: LeRobot's columns, with `stats/<feature>/<stat>` as lists.
fn episodes_batch(episodes: &[EpisodeRecord]) -> Result<RecordBatch> {
    let mut fields = Vec::new();
    let mut columns: Vec<ArrayRef> = Vec::new();
    let mut int = |name: &str, f: &dyn Fn(&EpisodeRecord) -> i64, fields: &mut Vec<Field>| {
        fields.push(Field::new(name, DataType::Int64, false));
        columns.push(Arc::new(Int64Array::from_iter_values(episodes.iter().map(f))));
    };
    int("episode_index", &|e| e.episode_index, &mut fields);
    int("length", &|e| e.length as i64, &mut fields);
    int("data/chunk_index", &|e| e.data_chunk_index as i64, &mut fields);
    int("data/file_index", &|e| e.data_file_index as i64, &mut fields);
    int("dataset_from_index", &|e| e.dataset_from_index, &mut fields);
    int("dataset_to_index", &|e| e.dataset_to_index, &mut fields);
    int("meta/episodes/chunk_index", &|_| 0, &mut fields);
    int("meta/episodes/file_index", &|_| 0, &mut fields);
    let mut tasks = ListBuilder::new(StringBuilder::new());
    for e in episodes {
        tasks.append_value(e.tasks.iter().map(Some));
    }
    let tasks = tasks.finish();
    fields.insert(1, Field::new("tasks", tasks.data_type().clone(), true));
    columns.insert(1, Arc::new(tasks));

    let videos: Vec<String> = episodes.first().map(|e| e.videos.keys().cloned().collect()).unwrap_or_default();
    for key in &videos {
        let span = |e: &EpisodeRecord| e.videos.get(key).cloned();
        for (what, value) in [("chunk_index", (|s: VideoSpan| s.chunk_index as i64) as fn(VideoSpan) -> i64), ("file_index", |s| s.file_index as i64)] {
            fields.push(Field::new(format!("videos/{key}/{what}"), DataType::Int64, true));
            columns.push(Arc::new(Int64Array::from_iter(episodes.iter().map(|e| span(e).map(value)))));
        }
        for (what, value) in [("from_timestamp", (|s: VideoSpan| s.from_timestamp) as fn(VideoSpan) -> f64), ("to_timestamp", |s| s.to_timestamp)] {
            fields.push(Field::new(format!("videos/{key}/{what}"), DataType::Float64, true));
            columns.push(Arc::new(Float64Array::from_iter(episodes.iter().map(|e| span(e).map(value)))));
        }
    }
    let features: Vec<String> = episodes.first().map(|e| e.stats.keys().cloned().collect()).unwrap_or_default();
    for feature in features {
        for stat in ["min", "max", "mean", "std"] {
            let a = list_column::<Float64Type>(episodes, |e| {
                e.stats.get(&feature).map(|s| match stat {
                    "min" => s.min.as_slice(),
                    "max" => s.max.as_slice(),
                    "mean" => s.mean.as_slice(),
                    _ => s.std.as_slice(),
                })
            })?;
            fields.push(Field::new(format!("stats/{feature}/{stat}"), a.data_type().clone(), true));
            columns.push(a);
        }
        let a = list_column::<UInt64Type>(episodes, |e| e.stats.get(&feature).map(|s| s.count.as_slice()))?;
        fields.push(Field::new(format!("stats/{feature}/count"), a.data_type().clone(), true));
        columns.push(a);
    }
    Ok(RecordBatch::try_new(Arc::new(Schema::new(fields)), columns)?)
}

/// Episode rows of an episodes table written by [`DatasetWriter`] (stats are not read back).
pub fn read_episode_rows(batch: &RecordBatch, path: &Path) -> Result<Vec<EpisodeRecord>> {
    let col =
        |name: &str| batch::i64_column(batch, name).map_err(|_| Error::schema(Location::file(path).column(name), "missing or not int64 in the episodes table"));
    let (ep, len, chunk, file, from, to) =
        (col("episode_index")?, col("length")?, col("data/chunk_index")?, col("data/file_index")?, col("dataset_from_index")?, col("dataset_to_index")?);
    (0..batch.num_rows())
        .map(|r| {
            let episode = ep.value(r);
            // Counts and positions are never negative; `as usize` would wrap them.
            let count = |name: &str, v: i64| {
                usize::try_from(v).map_err(|_| Error::data(Location::file(path).column(name).episode(episode), format!("{v} is negative")))
            };
            let (from, to) = (from.value(r), to.value(r));
            let length = count("length", len.value(r))?;
            if from < 0 || to - from != length as i64 {
                return Err(Error::data(
                    Location::file(path).column("dataset_from_index").episode(episode),
                    format!("frames {from}..{to} do not hold the episode's {length} frames"),
                ));
            }
            Ok(EpisodeRecord {
                episode_index: episode,
                tasks: Vec::new(),
                length,
                data_chunk_index: count("data/chunk_index", chunk.value(r))?,
                data_file_index: count("data/file_index", file.value(r))?,
                dataset_from_index: from,
                dataset_to_index: to,
                stats: IndexMap::new(),
                videos: IndexMap::new(),
            })
        })
        .collect()
}
