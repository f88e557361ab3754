//! `wksp relabel`: corrected event answers applied to a dataset in place, and what depends on
//! them recomputed for the episodes they touch.
//!
//! # Schema
//! In: a dataset with `label.event`, made by a pipeline whose stages after `label` are among
//! `events` (either rule), `point` (with the oracle pointer) and `salient`; corrections, rows of
//! `episode_index`, `frame_index`, `answer` ([`read_corrections`]).
//! Out: the same dataset, `label.event` holding the corrected answers and the later stages'
//! columns recomputed in the episodes whose answers changed, every other episode as it was. Its
//! provenance gains a `relabel` record with the corrections, so whatever was made from the
//! dataset sees a new input.
//!
//! # How
//! The labeled answers of every episode (its positives alone, unless the rule votes over
//! neighbours) are loaded into the Wksp rule's differential dataflow ([`update_events`]) and
//! the corrections applied as one update (the old answer retracted, the new one inserted): the
//! episodes it recomputes are those whose answers the rule reads changed, whatever the
//! dataset's size. Those episodes go through the
//! recorded later stages again (for the Wksp rule, the stage's events are checked against the
//! dataflow's); the dataset is written again around them by [`DatasetWriter::replace`] and
//! swapped in atomically, so a reader never meets a half-relabeled dataset and a killed relabel
//! resumes. Datasets with video cameras are refused: rewriting them would re-encode the videos.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow::array::{Array, AsArray, BooleanArray, RecordBatch};
use arrow::datatypes::{DataType, SchemaRef};
use wksp_operators::core::batch;
use wksp_operators::core::error::Location;
use wksp_operators::core::op::{StageRef, plan_chain, run_episodes};
use wksp_operators::core::schema::{EPISODE_INDEX, EVENT_INDEX, FRAME_INDEX, LABEL_EVENT};
use wksp_operators::dataset::writer::DatasetMeta;
use wksp_operators::dataset::{Dataset, DatasetInfo, DatasetWriter, StageRecord, WriterOptions, fingerprint};
use wksp_operators::stages::events::incremental::{Answer, update_events};
use wksp_operators::stages::events::{KeyframeConfig, WkspEventsConfig};
use wksp_operators::stages::label::{PointConfig, PointerConfig};
use wksp_operators::stages::salient::SalientSetsConfig;
use wksp_operators::{Error, Result};

/// The provenance record of a relabel (`stage` of its [`StageRecord`]).
pub const RELABEL_STAGE: &str = "relabel";

/// One corrected answer to the event prompt.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub struct Correction {
    /// `episode_index`.
    pub episode: i64,
    /// `frame_index` within the episode.
    pub frame: i64,
    /// The answer: did the event happen at this frame?
    pub answer: bool,
}

/// What a relabel did.
#[derive(Debug, Clone, PartialEq)]
pub struct RelabelSummary {
    /// Corrections given (after removing exact repeats).
    pub corrections: usize,
    /// Frames whose `label.event` changed.
    pub changed_frames: usize,
    /// Episodes recomputed: with the Wksp rule, those its differential dataflow recomputed
    /// (the answers it reads changed); otherwise those with a changed frame.
    pub recomputed: Vec<i64>,
    /// Episodes written again (a changed frame), in order.
    pub rewritten: Vec<i64>,
    /// Of those, the episodes whose events changed.
    pub events_changed: usize,
    /// The later stages run again, in order.
    pub stages: Vec<String>,
    /// The dataset's new `info.json` (None: no answer changed and nothing was written).
    pub info: Option<DatasetInfo>,
}

/// Reads corrections from a Parquet file (`episode_index`, `frame_index` as integers, `answer`
/// as Boolean or `yes`/`no` text) or a CSV file with a header naming the same three columns.
pub fn read_corrections(path: &Path) -> Result<Vec<Correction>> {
    let is_csv = path.extension().is_some_and(|e| e.eq_ignore_ascii_case("csv"));
    if is_csv { read_csv(path) } else { read_parquet(path) }
}

fn read_parquet(path: &Path) -> Result<Vec<Correction>> {
    let rows = wksp_operators::dataset::reader::read_whole(path)?;
    let int = |name: &str| -> Result<Vec<i64>> {
        let column = rows
            .column_by_name(name)
            .ok_or_else(|| Error::schema(Location::file(path).column(name), "missing column (corrections need episode_index, frame_index, answer)"))?;
        let column = arrow::compute::cast(column, &DataType::Int64)
            .map_err(|_| Error::schema(Location::file(path).column(name), format!("expected integers, found {}", column.data_type())))?;
        let column = column.as_primitive::<arrow::datatypes::Int64Type>();
        (0..column.len())
            .map(|r| if column.is_valid(r) { Ok(column.value(r)) } else { Err(Error::data(Location::file(path).column(name), format!("row {r} is null"))) })
            .collect()
    };
    let (episodes, frames) = (int(EPISODE_INDEX)?, int(FRAME_INDEX)?);
    let at = |r: usize| Location::file(path).column("answer").episode(episodes[r]).frame(frames[r]);
    let answers = rows
        .column_by_name("answer")
        .ok_or_else(|| Error::schema(Location::file(path).column("answer"), "missing column (corrections need episode_index, frame_index, answer)"))?;
    let answers: Vec<bool> = match answers.data_type() {
        DataType::Boolean => {
            let a = answers.as_boolean();
            (0..a.len()).map(|r| if a.is_valid(r) { Ok(a.value(r)) } else { Err(Error::data(at(r), "null answer")) }).collect::<Result<_>>()?
        }
        DataType::Utf8 | DataType::LargeUtf8 | DataType::Utf8View => {
            let text = arrow::compute::cast(answers, &DataType::Utf8)?;
            let text = text.as_string::<i32>();
            (0..text.len())
                .map(|r| parse_answer(if text.is_valid(r) { text.value(r) } else { "" }).ok_or_else(|| Error::data(at(r), "answer must be yes or no")))
                .collect::<Result<_>>()?
        }
        other => return Err(Error::schema(Location::file(path).column("answer"), format!("expected Boolean or yes/no text, found {other}"))),
    };
    Ok((0..rows.num_rows()).map(|r| Correction { episode: episodes[r], frame: frames[r], answer: answers[r] }).collect())
}

/// A CSV of plain fields (no quoting): a header naming the three columns in any order.
fn read_csv(path: &Path) -> Result<Vec<Correction>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    let mut lines = text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty());
    let (_, header) = lines.next().ok_or_else(|| Error::data(Location::file(path), "empty file: expected a header episode_index,frame_index,answer"))?;
    let names: Vec<&str> = header.split(',').map(str::trim).collect();
    let position = |name: &str| {
        names.iter().position(|n| *n == name).ok_or_else(|| Error::schema(Location::file(path).column(name), format!("missing from the header `{header}`")))
    };
    let (e, f, a) = (position(EPISODE_INDEX)?, position(FRAME_INDEX)?, position("answer")?);
    lines
        .map(|(n, line)| {
            let fields: Vec<&str> = line.split(',').map(str::trim).collect();
            let line_no = n + 1;
            if fields.len() != names.len() {
                return Err(Error::data(Location::file(path), format!("line {line_no}: {} fields, the header has {}", fields.len(), names.len())));
            }
            let int = |i: usize, name: &str| {
                fields[i]
                    .parse::<i64>()
                    .map_err(|_| Error::data(Location::file(path).column(name), format!("line {line_no}: `{}` is not an integer", fields[i])))
            };
            let (episode, frame) = (int(e, EPISODE_INDEX)?, int(f, FRAME_INDEX)?);
            let answer = parse_answer(fields[a]).ok_or_else(|| {
                Error::data(Location::file(path).column("answer").episode(episode).frame(frame), format!("line {line_no}: `{}` is not yes or no", fields[a]))
            })?;
            Ok(Correction { episode, frame, answer })
        })
        .collect()
}

/// `yes`/`no` (also `true`/`false`, `1`/`0`), any case.
pub fn parse_answer(text: &str) -> Option<bool> {
    match text.trim().to_ascii_lowercase().as_str() {
        "yes" | "true" | "1" => Some(true),
        "no" | "false" | "0" => Some(false),
        _ => None,
    }
}

/// Applies `corrections` to the dataset at `dir` in place; `origin` names where they came from
/// (a file, or the flags), for errors and the provenance. See the module docs.
pub fn relabel(dir: &Path, corrections: &[Correction], origin: &str) -> Result<RelabelSummary> {
    let dataset = Dataset::open(dir)?;
    let info = dataset.info().clone();
    if !info.video_keys().is_empty() {
        return Err(Error::Config(format!(
            "{}: relabel rewrites the data files, and its cameras are stored as video ({}), which would be encoded again; relabel a copy stored as PNG (`--video` off)",
            dir.display(),
            info.video_keys().join(", ")
        )));
    }
    let schema = dataset.schema().clone();
    wksp_operators::core::schema::require(&schema, LABEL_EVENT, "relabel", "Boolean event labels", |t| t == &DataType::Boolean)?;
    let later = later_stages(dir, &info.wksp_stages)?;
    let stages: Vec<StageRef> = later.iter().map(|(_, s)| s.clone()).collect();
    let (input, planned) = input_schema(dir, &schema, &stages, &later)?;
    let corrections = checked(&dataset, corrections, origin)?;

    // Pass 1: every episode's answers, and the corrected episodes as they are.
    let wanted: BTreeMap<i64, Vec<Correction>> = corrections.iter().fold(BTreeMap::new(), |mut m, c| {
        m.entry(c.episode).or_insert_with(Vec::new).push(*c);
        m
    });
    let mut answers_before = Vec::new();
    let mut changes = Vec::new();
    let mut relabeled: BTreeMap<i64, RecordBatch> = BTreeMap::new();
    let mut originals: BTreeMap<i64, RecordBatch> = BTreeMap::new();
    let mut changed_frames = 0;
    for frames in dataset.read_episodes() {
        let frames = frames?;
        let episode = batch::episode_of(&frames)?;
        let labels = labels_of(&frames)?;
        let indices = batch::frame_indices(&frames)?;
        answers_before.extend(wksp_operators::stages::events::answers(&frames)?.into_iter().map(|answer| (episode, answer)));
        let Some(fixes) = wanted.get(&episode) else { continue };
        let mut answers: Vec<Option<bool>> = (0..frames.num_rows()).map(|r| labels.is_valid(r).then(|| labels.value(r))).collect();
        let mut changed = false;
        for c in fixes {
            let row = indices.iter().position(|&f| f == c.frame).ok_or_else(|| Error::Internal(format!("checked frame {} vanished", c.frame)))?;
            let was = answers[row];
            if was != Some(c.answer) {
                changed = true;
                changed_frames += 1;
                if let Some(was) = was {
                    changes.push(((episode, (c.frame, was)), -1));
                }
                changes.push(((episode, (c.frame, c.answer)), 1));
                answers[row] = Some(c.answer);
            }
        }
        if changed {
            relabeled.insert(episode, with_labels(&frames, &input, answers)?);
            originals.insert(episode, frames);
        }
    }
    let stage_names: Vec<String> = later.iter().map(|(r, _)| r.stage.clone()).collect();
    if relabeled.is_empty() {
        return Ok(RelabelSummary {
            corrections: corrections.len(),
            changed_frames: 0,
            recomputed: Vec::new(),
            rewritten: Vec::new(),
            events_changed: 0,
            stages: stage_names,
            info: None,
        });
    }

    // The update, through the differential rule where the dataset's rule is the Wksp one.
    let rule = later
        .iter()
        .find_map(|(r, _)| (r.stage == "events" && r.config["rule"] == "wksp").then(|| serde_json::from_value::<WkspEventsConfig>(r.config["wksp"].clone())));
    let differential = match rule {
        Some(config) => {
            let config = config.map_err(|e| Error::Config(format!("{}: its events stage's config: {e}", dir.display())))?;
            // Without the vote the rule reads the positives alone: the "no" answers stay out,
            // so a correction between "no" and unlabeled recomputes nothing.
            let read = |answer: bool| answer || config.vote_radius > 0;
            let answers: Vec<Answer> = answers_before.into_iter().filter(|(_, (_, a))| read(*a)).collect();
            let changes: Vec<(Answer, isize)> = changes.into_iter().filter(|((_, (_, a)), _)| read(*a)).collect();
            Some(update_events(answers, changes, config))
        }
        None => None,
    };
    let recomputed: Vec<i64> = match &differential {
        Some(update) => update.recomputed.iter().copied().collect(),
        None => relabeled.keys().copied().collect(),
    };

    // The corrected episodes through the later stages.
    let outputs = run_episodes(&stages, &input, relabeled.values().cloned().map(Ok))?;
    let mut recomputed_batches = BTreeMap::new();
    let mut events_changed = 0;
    for output in outputs {
        let episode = batch::episode_of(&output)?;

        let (before, after) = (event_frames(&originals[&episode])?, event_frames(&output)?);
        if let Some(update) = differential.as_ref().filter(|u| u.recomputed.contains(&episode)) {
            let expected = update.changed.get(&episode).unwrap_or(&before);
            if *expected != after {
                return Err(Error::Internal(format!("episode {episode}: the events stage gave {after:?}, the differential rule {expected:?}")));
            }
        }
        if before != after {
            events_changed += 1;
        }
        recomputed_batches.insert(episode, output);
    }

    // Pass 2: the dataset written again around the recomputed episodes, then swapped in.
    let config = serde_json::json!({
        "from": origin,
        "corrections": corrections.iter().map(|c| (c.episode, c.frame, if c.answer { "yes" } else { "no" })).collect::<Vec<_>>(),
        "recomputed_stages": stage_names,
    });
    let record = StageRecord { stage: RELABEL_STAGE.into(), fingerprint: fingerprint(&[&info.identity(), "relabel", &config.to_string()]), config };
    let names = info.features.iter().filter_map(|(k, f)| f.names.clone().map(|n| (k.clone(), n))).collect();
    let stages_after = info.wksp_stages.iter().cloned().chain([record]).collect();
    let meta = DatasetMeta { fps: info.fps, robot_type: info.robot_type.clone(), tasks: dataset.tasks().to_vec(), names, stages: stages_after };
    let options = WriterOptions { data_file_bytes: info.data_files_size_in_mb * 1024 * 1024, chunks_size: info.chunks_size.max(1), video: false };
    // The schema the stages plan over the dataset's, which is the batch run's.
    let mut writer = DatasetWriter::replace(dir, planned.clone(), meta, options)?;
    // The writer holds the dataset's lock from here on; it must still be the dataset read above.
    if DatasetInfo::load(&dir.join(wksp_operators::dataset::INFO_PATH))?.identity() != info.identity() {
        return Err(Error::Config(format!("{}: another writer changed it during the relabel; run the relabel again", dir.display())));
    }
    let committed: BTreeSet<i64> = writer.committed().iter().map(|e| e.episode_index).collect();
    for frames in dataset.read_episodes_where(|e| !committed.contains(&e)) {
        let frames = frames?;
        let episode = batch::episode_of(&frames)?;
        match recomputed_batches.get(&episode) {
            Some(recomputed) => writer.write_episode(recomputed)?,
            None => writer.write_episode(&RecordBatch::try_new(planned.clone(), frames.columns().to_vec())?)?,
        }
    }
    let info = writer.finish()?;
    Ok(RelabelSummary {
        corrections: corrections.len(),
        changed_frames,
        recomputed,
        rewritten: recomputed_batches.keys().copied().collect(),
        events_changed,
        stages: stage_names,
        info: Some(info),
    })
}

/// The stages after the dataset's last `label` stage, rebuilt from their recorded configs.
fn later_stages(dir: &Path, records: &[StageRecord]) -> Result<Vec<(StageRecord, StageRef)>> {
    let names = || records.iter().map(|s| s.stage.as_str()).collect::<Vec<_>>().join(" -> ");
    let label = records.iter().rposition(|r| r.stage == "label").ok_or_else(|| {
        Error::Config(format!("{}: no label stage in its provenance (stages: {}); relabel corrects what a label stage answered", dir.display(), names()))
    })?;
    records[label + 1..]
        .iter()
        .filter(|r| r.stage != RELABEL_STAGE)
        .map(|r| {
            let parse_err = |e: serde_json::Error| Error::Config(format!("{}: the recorded config of its {} stage: {e}", dir.display(), r.stage));
            let stage: StageRef = match (r.stage.as_str(), r.config["rule"].as_str()) {
                ("events", Some("wksp")) => Arc::new(serde_json::from_value::<WkspEventsConfig>(r.config["wksp"].clone()).map_err(parse_err)?),
                ("events", Some("keyframe")) => Arc::new(serde_json::from_value::<KeyframeConfig>(r.config["keyframe"].clone()).map_err(parse_err)?),
                ("salient", _) => Arc::new(serde_json::from_value::<SalientSetsConfig>(r.config.clone()).map_err(parse_err)?),
                ("point", _) if r.config["pointer"]["kind"] == "oracle" => Arc::new(PointConfig {
                    pointer: PointerConfig::Oracle(serde_json::from_value(r.config["pointer"]["oracle"].clone()).map_err(parse_err)?),
                    tracking_interval: r.config["tracking_interval"].as_i64().unwrap_or_default(),
                    camera: r.config["camera"].as_str().unwrap_or_default().to_string(),
                }),
                (stage, _) => {
                    return Err(Error::Config(format!(
                        "{}: relabel cannot recompute its {stage} stage (stages: {}; it recomputes events, salient and point with the oracle pointer); rerun the pipeline from the corrected labels instead",
                        dir.display(),
                        names()
                    )));
                }
            };
            Ok((r.clone(), stage))
        })
        .collect()
}

/// The schema the later stages read, the dataset's columns up to those they appended (each
/// stage appends its columns, so it is a prefix), and the schema they plan over it, which must
/// be the dataset's.
fn input_schema(dir: &Path, schema: &SchemaRef, stages: &[StageRef], later: &[(StageRecord, StageRef)]) -> Result<(SchemaRef, SchemaRef)> {
    let same = |a: &SchemaRef| {
        a.fields().len() == schema.fields().len()
            && a.fields().iter().zip(schema.fields()).all(|(x, y)| x.name() == y.name() && x.data_type().equals_datatype(y.data_type()))
    };
    let label = schema.index_of(LABEL_EVENT)?;
    for end in (label + 1..=schema.fields().len()).rev() {
        let prefix = Arc::new(schema.project(&(0..end).collect::<Vec<_>>())?);
        if let Ok(planned) = plan_chain(stages, &prefix).map(|p| same(&p).then_some(p))
            && let Some(planned) = planned
        {
            return Ok((prefix, planned));
        }
    }
    Err(Error::Config(format!(
        "{}: its columns are not those of its stages after label ({}) appended to the labels; rerun the pipeline from the corrected labels instead",
        dir.display(),
        later.iter().map(|(r, _)| r.stage.as_str()).collect::<Vec<_>>().join(", ")
    )))
}

/// The corrections, repeats removed, each naming an episode and frame of the dataset; two
/// different answers for one frame are refused.
fn checked(dataset: &Dataset, corrections: &[Correction], origin: &str) -> Result<Vec<Correction>> {
    let lengths: BTreeMap<i64, usize> = dataset.episodes().iter().map(|e| (e.episode_index, e.length)).collect();
    let at = |c: &Correction| Location::file(PathBuf::from(origin)).episode(c.episode).frame(c.frame);
    let mut seen: BTreeMap<(i64, i64), bool> = BTreeMap::new();
    for c in corrections {
        let Some(&length) = lengths.get(&c.episode) else {
            return Err(Error::data(at(c), format!("no such episode in {} ({} episodes)", dataset.root().display(), lengths.len())));
        };
        if c.frame < 0 || c.frame as usize >= length {
            return Err(Error::data(at(c), format!("no such frame: the episode has {length} frames")));
        }
        if let Some(&answer) = seen.get(&(c.episode, c.frame))
            && answer != c.answer
        {
            return Err(Error::data(at(c), "corrected twice, to yes and to no"));
        }
        seen.insert((c.episode, c.frame), c.answer);
    }
    Ok(seen.into_iter().map(|((episode, frame), answer)| Correction { episode, frame, answer }).collect())
}

fn labels_of(frames: &RecordBatch) -> Result<&BooleanArray> {
    frames.column_by_name(LABEL_EVENT).and_then(|c| c.as_boolean_opt()).ok_or_else(|| Error::Internal("checked label.event vanished".into()))
}

/// `frames` cut to the later stages' input, with `label.event` set to `answers`.
fn with_labels(frames: &RecordBatch, input: &SchemaRef, answers: Vec<Option<bool>>) -> Result<RecordBatch> {
    let columns = input
        .fields()
        .iter()
        .map(|f| {
            if f.name() == LABEL_EVENT {
                Ok(Arc::new(BooleanArray::from(answers.clone())) as _)
            } else {
                Ok(frames.column_by_name(f.name()).ok_or_else(|| Error::Internal(format!("column {} vanished", f.name())))?.clone())
            }
        })
        .collect::<Result<Vec<_>>>()?;
    Ok(RecordBatch::try_new(input.clone(), columns)?)
}

/// The frames of an episode's events (`event.index` set), in order of the index.
fn event_frames(frames: &RecordBatch) -> Result<Vec<i64>> {
    let Some(index) = frames.column_by_name(EVENT_INDEX) else { return Ok(Vec::new()) };
    let index = index.as_primitive_opt::<arrow::datatypes::Int32Type>().ok_or_else(|| Error::Internal("event.index is not Int32".into()))?;
    let frame_indices = batch::frame_indices(frames)?;
    let mut events: Vec<(i32, i64)> = (0..index.len()).filter(|&r| index.is_valid(r)).map(|r| (index.value(r), frame_indices[r])).collect();
    events.sort_unstable();
    Ok(events.into_iter().map(|(_, f)| f).collect())
}
