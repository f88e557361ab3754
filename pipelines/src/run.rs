//! Runs a [`PipelineConfig`] as one timely dataflow: source -> stages -> dataset writer.
//!
//! The output records its provenance (each stage's config and a fingerprint chained from the
//! input's), which makes reruns cheap: an output with the same fingerprint is up to date and
//! is left alone, and an interrupted run with the same fingerprint resumes from the data files
//! it had closed.
//!
//! # Growing an output
//! With `append`, an output made by the same pipeline (the same stages and configs, whatever
//! the episode counts) grows instead of being refused, through [`DatasetWriter::append`]: a
//! `collect` source records the episodes from the output's count up to its `episodes`; a
//! dataset source processes the input's episodes the output lacks. Each episode the output
//! already holds must still be the input's (the same length and the same statistics of every
//! column the two share), or the run is refused: an input episode that changed is never kept
//! stale. An output corrected in place by `wksp relabel` grows the same way and is up to date
//! the same way: its corrections stay, in its rows and in its provenance after the pipeline's
//! records, so a `--follow` run goes on after a relabel.

use std::collections::BTreeSet;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};

use arrow::array::RecordBatch;
use wksp_operators::core::cluster::Workers;
use wksp_operators::core::dataflow::{self, EpisodeSink, FrameSource, RunOptions};
use wksp_operators::core::error::Location;
use wksp_operators::core::op::{Stage, StageRef};
use wksp_operators::core::schema::LABEL_EVENT;
use wksp_operators::dataset::writer::DatasetMeta;
use wksp_operators::dataset::{Dataset, DatasetInfo, DatasetWriter, EpisodeRecord, INFO_PATH, StageRecord, WriterOptions, fingerprint};
use wksp_operators::stages::collect::CollectSource;
use wksp_operators::tasks::Task;
use wksp_operators::{Error, Result};

use crate::config::{CollectConfig, PipelineConfig, SourceConfig, StageConfig};
use crate::source::DatasetSource;
use crate::stream::StreamSource;

/// Called with (episodes written, episodes expected) as the writer progresses.
pub type Progress = Arc<dyn Fn(usize, usize) + Send + Sync>;

/// What a pipeline run did.
#[derive(Debug, Clone, PartialEq)]
pub struct RunSummary {
    /// The output dataset.
    pub output: PathBuf,
    /// The output already existed with the same fingerprint; nothing was run.
    pub up_to_date: bool,
    /// Episodes kept from an interrupted earlier run.
    pub resumed_episodes: usize,
    /// The output's `info.json` (None in processes other than 0, which do not write).
    pub info: Option<DatasetInfo>,
    /// Expert (successes, episodes) recorded by this run, for collection.
    pub expert_success: Option<(usize, usize)>,
    /// Appending: the episodes the output held before this run.
    pub grown_from: Option<usize>,
    /// A stream source: one line per stream that failed (its episode in progress dropped).
    pub failures: Vec<String>,
}

impl RunSummary {
    /// Nothing was run: `output` already holds this pipeline's output, `info`.
    fn up_to_date(output: PathBuf, info: DatasetInfo) -> Self {
        Self { output, up_to_date: true, resumed_episodes: 0, info: Some(info), expert_success: None, grown_from: None, failures: Vec::new() }
    }
}

/// The planned source: what it reads, before resuming decides which episodes to skip.
#[allow(clippy::large_enum_variant)] // one per run
enum Planned {
    Collect(Arc<dyn Task>, usize, u64),
    Read(Dataset),
    Stream(Arc<dyn Task>, Arc<StreamSource>),
}

impl Planned {
    fn source(self, skip: &[i64]) -> (Arc<dyn FrameSource>, Option<Arc<CollectSource>>) {
        match self {
            Self::Collect(task, episodes, seed) => {
                let source = Arc::new(CollectSource::shared(task, episodes, seed).skipping(skip.iter().copied()));
                (source.clone(), Some(source))
            }
            Self::Read(dataset) => (Arc::new(DatasetSource::new(dataset, skip.iter().copied())), None),
            Self::Stream(_, source) => {
                source.skipping(skip.iter().copied());
                (source, None)
            }
        }
    }
}

/// The source, the output's metadata (provenance chained through `stages`) and the number of
/// episodes expected.
fn plan(source: &SourceConfig, stages: &[StageRef]) -> Result<(Planned, DatasetMeta, usize)> {
    let (planned, mut meta, expected) = match source {
        SourceConfig::Collect(c) => {
            let task = c.task.build()?;
            let config_json = serde_json::json!({ "task": task.name(), "config": task.config_json(), "episodes": c.episodes, "seed": c.seed });
            let record = StageRecord { stage: "collect".into(), fingerprint: fingerprint(&["collect", &config_json.to_string()]), config: config_json };
            let meta = DatasetMeta { fps: task.fps(), robot_type: None, tasks: vec![task.description()], names: task.names(), stages: vec![record] };
            (Planned::Collect(task, c.episodes, c.seed), meta, c.episodes)
        }
        SourceConfig::Dataset { path } => {
            let dataset = Dataset::open(path)?;
            let info = dataset.info();
            let names = info.features.iter().filter_map(|(k, f)| f.names.clone().map(|n| (k.clone(), n))).collect();
            let meta =
                DatasetMeta { fps: info.fps, robot_type: info.robot_type.clone(), tasks: dataset.tasks().to_vec(), names, stages: info.wksp_stages.clone() };
            let expected = dataset.episodes().len();
            (Planned::Read(dataset), meta, expected)
        }
        SourceConfig::Stream(c) => {
            let task = c.task.build()?;
            let config_json = serde_json::json!({ "task": task.name(), "config": task.config_json(), "senders": c.senders });
            let record = StageRecord { stage: "stream".into(), fingerprint: fingerprint(&["stream", &config_json.to_string()]), config: config_json };
            let meta = DatasetMeta { fps: task.fps(), robot_type: None, tasks: vec![task.description()], names: task.names(), stages: vec![record] };
            let source = Arc::new(StreamSource::bind(&c.listen, task.schema(), c.senders)?.lane_window(c.lane_window));
            (Planned::Stream(task, source), meta, 0)
        }
    };
    let mut previous = match &planned {
        Planned::Read(d) => d.info().identity(),
        Planned::Collect(..) | Planned::Stream(..) => meta.stages.last().map(|s| s.fingerprint.clone()).unwrap_or_default(),
    };
    for s in stages {
        let config = s.config_json()?;
        let fp = fingerprint(&[&previous, s.name(), &config.to_string()]);
        meta.stages.push(StageRecord { stage: s.name().into(), config, fingerprint: fp.clone() });
        previous = fp;
    }
    Ok((planned, meta, expected))
}

struct WriterSink {
    writer: DatasetWriter,
    written: usize,
    expected: usize,
    progress: Option<Progress>,
    info: Arc<Mutex<Option<DatasetInfo>>>,
}

impl EpisodeSink for WriterSink {
    fn episode(&mut self, frames: RecordBatch) -> Result<()> {
        self.writer.write_episode(&frames)?;
        self.written += 1;
        if let Some(p) = &self.progress {
            p(self.written, self.expected.max(self.written));
        }
        Ok(())
    }
    fn finish(self: Box<Self>) -> Result<()> {
        let info = self.writer.finish()?;
        *self.info.lock().map_err(|_| Error::Internal("info slot poisoned".into()))? = Some(info);
        Ok(())
    }
}

/// Runs `config` on `workers` (a `timely::Config`, or [`Workers`] with a cluster's secret).
/// Only process 0 writes; the other processes return `info: None`.
pub fn run_pipeline(config: &PipelineConfig, workers: impl Into<Workers>, writer_options: WriterOptions, progress: Option<Progress>) -> Result<RunSummary> {
    let stages: Vec<StageRef> = config.stages.iter().map(|s| s.to_stage()).collect();
    run_stages(&config.source, stages, config.output.clone(), config.append, workers.into(), writer_options, progress)
}

/// A pipeline composed in Rust: a source, stages (the built-in configs, or any [`Stage`] of
/// the user's, whose `name` and `config_json` enter the output's provenance), and an output.
/// It runs through the same runner as a TOML pipeline: provenance, the up-to-date check,
/// resume of an interrupted run, and the dataset writer.
///
/// ```no_run
/// # use wksp_pipelines::run::Pipeline;
/// # use wksp_operators::stages::label::OracleLabelerConfig;
/// let summary = Pipeline::from_dataset("demos").stage(OracleLabelerConfig::default()).write("labels").run(2)?;
/// # Ok::<(), wksp_operators::Error>(())
/// ```
#[derive(Clone)]
pub struct Pipeline {
    source: SourceConfig,
    stages: Vec<StageRef>,
    output: Option<PathBuf>,
    append: bool,
}

impl Pipeline {
    /// Reads the dataset at `path`.
    pub fn from_dataset(path: impl Into<PathBuf>) -> Self {
        Self { source: SourceConfig::Dataset { path: path.into() }, stages: Vec::new(), output: None, append: false }
    }
    /// Records expert demonstrations.
    pub fn collect(config: CollectConfig) -> Self {
        Self { source: SourceConfig::Collect(config), stages: Vec::new(), output: None, append: false }
    }
    /// Appends a stage.
    pub fn stage(mut self, stage: impl Stage + 'static) -> Self {
        self.stages.push(Arc::new(stage));
        self
    }
    /// Appends a built-in stage given by its config (as in a TOML pipeline).
    pub fn stage_config(mut self, stage: &StageConfig) -> Self {
        self.stages.push(stage.to_stage());
        self
    }
    /// Sets the output dataset directory.
    pub fn write(mut self, output: impl Into<PathBuf>) -> Self {
        self.output = Some(output.into());
        self
    }
    /// Grows the output if it exists and was made by this pipeline (see the module docs).
    pub fn append(mut self) -> Self {
        self.append = true;
        self
    }
    /// Runs on `workers` threads of this process.
    pub fn run(&self, workers: usize) -> Result<RunSummary> {
        let timely = if workers > 1 { timely::Config::process(workers) } else { timely::Config::thread() };
        self.run_with(timely, WriterOptions::default(), None)
    }
    /// Runs on `workers` (a `timely::Config`, or [`Workers`] with a cluster's secret), with
    /// the writer's options and progress.
    pub fn run_with(&self, workers: impl Into<Workers>, writer_options: WriterOptions, progress: Option<Progress>) -> Result<RunSummary> {
        let output = self.output.clone().ok_or_else(|| Error::Config("a pipeline needs an output: call .write(DIR) before .run".into()))?;
        run_stages(&self.source, self.stages.clone(), output, self.append, workers.into(), writer_options, progress)
    }
}

fn run_stages(
    source: &SourceConfig,
    stages: Vec<StageRef>,
    output: PathBuf,
    append: bool,
    workers: Workers,
    writer_options: WriterOptions,
    progress: Option<Progress>,
) -> Result<RunSummary> {
    let (planned, mut meta, expected) = plan(source, &stages)?;
    let wanted = meta.stages.last().map(|s| s.fingerprint.clone()).unwrap_or_default();
    // Made by this pipeline, corrections in place aside (a pipeline of no stages over a
    // relabeled input ends in the input's relabel records itself).
    let made_here =
        |existing: &DatasetInfo| existing.fingerprint() == wanted || split_corrections(&existing.wksp_stages).0.last().is_some_and(|s| s.fingerprint == wanted);
    let info_path = output.join(INFO_PATH);
    let mut grown_from = None;
    if let Planned::Stream(..) = &planned {
        // What a stream holds depends on what is sent: an existing output is never up to date.
        if append {
            return Err(Error::Config("a stream source writes a new dataset: --append grows the outputs of collect and dataset sources".into()));
        }
        if info_path.exists() {
            return Err(Error::Config(format!("{}: a stream source writes a new dataset; remove it or choose another output", output.display())));
        }
        if matches!(workers.timely.communication, timely::CommunicationConfig::Cluster { .. }) {
            return Err(Error::Config("a stream source runs in one process (its worker threads: --workers): it listens on one address".into()));
        }
    }
    if info_path.exists() && append {
        let existing = DatasetInfo::load(&info_path)?;
        if made_here(&existing) {
            return Ok(RunSummary::up_to_date(output, existing));
        }
        let (own, corrections) = split_corrections(&existing.wksp_stages);
        if !same_pipeline(own, &meta.stages) {
            return Err(Error::Config(format!(
                "{}: cannot append: it was made by another pipeline (stages {}; this one runs {}); remove it or choose another output",
                output.display(),
                stage_names(&existing.wksp_stages),
                stage_names(&meta.stages)
            )));
        }
        if existing.total_episodes > expected {
            return Err(Error::Config(format!(
                "{}: cannot append: it holds {} episodes, more than the {expected} this pipeline makes",
                output.display(),
                existing.total_episodes
            )));
        }
        if let Planned::Read(input) = &planned {
            check_still_the_input(&Dataset::open(&output)?, input, &corrected_episodes(corrections))?;
        }
        // Corrections made in place stay: in the rows, which the append keeps, and in the
        // provenance, after the pipeline's records.
        meta.stages.extend_from_slice(corrections);
        grown_from = Some((existing.total_episodes, existing.identity()));
    } else if info_path.exists() {
        let existing = DatasetInfo::load(&info_path)?;
        // The same output stored otherwise (PNG frames or videos) is not up to date.
        let has_frames = existing.features.values().any(|f| f.is_frames());
        let same_storage = !has_frames || existing.video_keys().is_empty() != writer_options.video;
        if made_here(&existing) && same_storage {
            return Ok(RunSummary::up_to_date(output, existing));
        }
        if made_here(&existing) {
            let (has, asked) = if writer_options.video { ("PNG frames", "as video") } else { ("videos", "as PNG") };
            return Err(Error::Config(format!("{} already holds this pipeline's output with {has}; remove it to store its frames {asked}", output.display())));
        }
        return Err(Error::Config(format!(
            "{} already holds a dataset made by another pipeline (fingerprint {}, this one is {wanted}); remove it or choose another output",
            output.display(),
            existing.fingerprint()
        )));
    }
    let schema = dataflow::validate(&planned_schema(&planned), &stages)?;
    // What the writer resumes by: the provenance's last record.
    let key = meta.stages.last().map(|s| s.fingerprint.clone()).unwrap_or_default();
    let process_zero = workers.process() == 0;
    // Episodes an interrupted run already wrote: every process skips them alike.
    let (writer, committed) = if process_zero {
        let writer = if let Some((_, planned_from)) = &grown_from {
            let writer = DatasetWriter::append(&output, schema, meta, writer_options)?;
            // The writer holds the output's lock from here; it must still be the output planned
            // from (a relabel may have committed in between).
            if DatasetInfo::load(&info_path)?.identity() != *planned_from {
                return Err(Error::Config(format!("{}: another writer changed it during this run; run again", output.display())));
            }
            writer
        } else {
            DatasetWriter::create(&output, schema, meta, writer_options)?
        };
        let committed: Vec<i64> = writer.committed().iter().map(|e| e.episode_index).collect();
        (Some(writer), committed)
    } else if grown_from.is_some() {
        (None, DatasetWriter::committed_in_append(&output, &key, &writer_options)?)
    } else {
        (None, DatasetWriter::committed_in(&output, &key, &writer_options)?.iter().map(|e| e.episode_index).collect())
    };
    let stream = match &planned {
        Planned::Stream(_, source) => Some(source.clone()),
        _ => None,
    };
    let (source, collect) = planned.source(&committed);
    let info_slot = Arc::new(Mutex::new(None));
    let slot = info_slot.clone();
    let grown_from = grown_from.map(|(episodes, _)| episodes);
    let resumed = committed.len() - grown_from.unwrap_or(0).min(committed.len());
    let done = committed.len();
    let make_sink = move || -> Result<Box<dyn EpisodeSink>> {
        let writer = writer.ok_or_else(|| Error::Internal("process 0 has no writer".into()))?;
        Ok(Box::new(WriterSink { writer, written: done, expected, progress, info: slot }))
    };
    dataflow::run(workers, source, stages, make_sink, RunOptions::default())?;
    let info = info_slot.lock().map_err(|_| Error::Internal("info slot poisoned".into()))?.take();
    let failures = stream.map(|s| s.failures()).unwrap_or_default();
    Ok(RunSummary { output, up_to_date: false, resumed_episodes: resumed, info, expert_success: collect.map(|c| c.successes()), grown_from, failures })
}

/// An output's provenance split into the pipeline's own records and the in-place corrections
/// that `wksp relabel` recorded after them.
fn split_corrections(stages: &[StageRecord]) -> (&[StageRecord], &[StageRecord]) {
    let own = stages.iter().rposition(|r| r.stage != crate::relabel::RELABEL_STAGE).map_or(0, |i| i + 1);
    stages.split_at(own)
}

/// Whether two provenances describe the same pipeline: the same stages with the same configs,
/// episode counts of `collect` aside.
fn same_pipeline(a: &[StageRecord], b: &[StageRecord]) -> bool {
    let key = |r: &StageRecord| {
        let mut config = r.config.clone();
        if r.stage == "collect"
            && let Some(c) = config.as_object_mut()
        {
            c.remove("episodes");
        }
        (r.stage.clone(), config)
    };
    a.len() == b.len() && a.iter().zip(b).all(|(a, b)| key(a) == key(b))
}

fn stage_names(stages: &[StageRecord]) -> String {
    if stages.is_empty() { "none recorded".to_string() } else { stages.iter().map(|s| s.stage.as_str()).collect::<Vec<_>>().join(" -> ") }
}

/// The episodes that `relabel` records name in their corrections.
fn corrected_episodes(records: &[StageRecord]) -> BTreeSet<i64> {
    let corrections = records.iter().filter_map(|r| r.config["corrections"].as_array()).flatten();
    corrections.filter_map(|c| c.get(0).and_then(serde_json::Value::as_i64)).collect()
}

/// Refuses to grow `output` when an episode it holds is no longer `input`'s: missing there, of
/// another length, or with other statistics in a column both have. In the `corrected` episodes
/// `label.event` may differ: the output's answers were corrected in place.
fn check_still_the_input(output: &Dataset, input: &Dataset, corrected: &BTreeSet<i64>) -> Result<()> {
    let inputs: std::collections::HashMap<i64, EpisodeRecord> = input.episode_records()?.into_iter().map(|e| (e.episode_index, e)).collect();
    let refuse = |episode: i64, why: String| {
        Error::data(
            Location::file(input.root()).episode(episode),
            format!("{why} since {} was made from it; remove {} to recompute it", output.root().display(), output.root().display()),
        )
    };
    for record in output.episode_records()? {
        let e = record.episode_index;
        let Some(was) = inputs.get(&e) else { return Err(refuse(e, "the episode is no longer in the input".into())) };
        if was.length != record.length {
            return Err(refuse(e, format!("the episode has {} frames, not the {} it had", was.length, record.length)));
        }
        let compared = |column: &str| !(column == LABEL_EVENT && corrected.contains(&e));
        if let Some((column, _)) = record.stats.iter().find(|(column, s)| compared(column) && was.stats.get(*column).is_some_and(|now| !same_stats(now, s))) {
            return Err(refuse(e, format!("its column {column} changed (other statistics)")));
        }
    }
    Ok(())
}

/// Equal statistics: counts exactly, the rest up to float32 rounding (LeRobot computes a float32
/// column's mean in float32 and a timestamp's min from its float64 values, wksp both from the
/// stored float32 values in float64); a NaN equals a NaN (points behind the camera).
fn same_stats(a: &wksp_operators::dataset::FeatureStats, b: &wksp_operators::dataset::FeatureStats) -> bool {
    let close =
        |x: &[f64], y: &[f64]| x.len() == y.len() && x.iter().zip(y).all(|(x, y)| (x.is_nan() && y.is_nan()) || (x - y).abs() <= 1e-6 * (1.0 + x.abs()));
    close(&a.min, &b.min) && close(&a.max, &b.max) && close(&a.mean, &b.mean) && close(&a.std, &b.std) && a.count == b.count
}

fn planned_schema(planned: &Planned) -> arrow::datatypes::SchemaRef {
    match planned {
        Planned::Collect(task, ..) => task.schema(),
        Planned::Read(d) => d.schema().clone(),
        Planned::Stream(task, _) => task.schema(),
    }
}
