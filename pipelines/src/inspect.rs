//! What `wksp info`, `wksp render` and `wksp plot events` show of a dataset: a text summary
//! (episodes, features, provenance, label coverage, events and their error against the truth),
//! one episode's frames as a filmstrip, and one episode's labels and events over time.
//!
//! # Schema in
//! Any wksp or LeRobot v3 dataset; the filmstrip needs an image column, the timeline
//! `label.event`. Marks come from `event.index` (post-processed events), else `label.event`
//! (labeler answers), else `privileged.event` (true event onsets), where the dataset has them.

use std::path::{Path, PathBuf};

use arrow::array::{Array, AsArray, RecordBatch};
use arrow::datatypes::Int32Type;
use indexmap::IndexMap;
use wksp_operators::core::batch;
use wksp_operators::core::schema::{EVENT_INDEX, EVENT_MEMORY, LABEL_EVENT, PRIVILEGED_EVENT};
use wksp_operators::dataset::{Dataset, FeatureStats, STATS_PATH};
use wksp_operators::stages::events::report::EventReport;
use wksp_operators::{Error, Result};

use wksp_operators::learn::policy::recording::{EVAL_OUTCOME, SLOT_PROBABILITY};

use crate::plot::{EventTimeline, FilmFrame, captioned_frame, event_timeline, filmstrip};

/// The dataset at `dir` and its episode `episode` as one batch.
pub fn read_episode(dir: &Path, episode: i64) -> Result<(Dataset, RecordBatch)> {
    let dataset = Dataset::open(dir)?;
    // Only this episode's videos are decoded.
    let found = dataset.read_episodes_where(|e| e == episode).next().transpose()?;
    if let Some(frames) = found {
        return Ok((dataset, frames));
    }
    Err(Error::Config(format!("{}: no episode {episode}", dir.display())))
}

/// The dataset's summary, one line per fact; with `full`, also its tasks, features and
/// provenance.
pub fn summary(dataset: &Dataset, full: bool) -> Result<String> {
    let mut lines = Vec::new();
    let info = dataset.info();
    let root = dataset.root();
    lines.push(format!("{}: {} episodes, {} frames at {} fps, {} task(s)", root.display(), info.total_episodes, info.total_frames, info.fps, info.total_tasks));
    if full {
        for (i, t) in dataset.tasks().iter().enumerate() {
            lines.push(format!("  task {i}: {t}"));
        }
        lines.push("features:".to_string());
        for (name, f) in &info.features {
            let names = f.names.as_ref().map(|n| format!(" {n:?}")).unwrap_or_default();
            lines.push(format!("  {name:<28} {:<8} {:?}{names}", f.dtype, f.shape));
        }
        lines.push("produced by:".to_string());
        for s in &info.wksp_stages {
            lines.push(format!("  {:<8} {}  {}", s.stage, s.fingerprint, s.config));
        }
    }
    let stats_path = root.join(STATS_PATH);
    let text = std::fs::read_to_string(&stats_path).map_err(|e| Error::io(&stats_path, e))?;
    let stats: IndexMap<String, FeatureStats> = serde_json::from_str(&text).map_err(|e| Error::Json { path: stats_path.clone(), source: e })?;
    if let Some(s) = stats.get(LABEL_EVENT) {
        let labeled = s.rows();
        lines.push(format!(
            "labels: {labeled} of {} frames labeled ({:.1}% coverage), {:.1}% of them positive",
            info.total_frames,
            100.0 * labeled as f64 / info.total_frames.max(1) as f64,
            100.0 * s.mean.first().copied().unwrap_or(0.0)
        ));
    }
    if let Some(s) = stats.get(EVENT_INDEX) {
        lines.push(format!(
            "events: {} over {} episodes ({:.2} per episode)",
            s.rows(),
            info.total_episodes,
            s.rows() as f64 / info.total_episodes.max(1) as f64
        ));
    }
    if info.features.contains_key(EVENT_MEMORY) && info.features.contains_key(PRIVILEGED_EVENT) {
        lines.push(EventReport::of_dataset(dataset)?.render());
    }
    Ok(lines.join("\n") + "\n")
}

/// Draws episode `episode` of `dir`'s labeler answers, true events and post-processed events
/// over time into the PNG `out`; returns a line saying what was drawn.
pub fn events_figure(dir: &Path, episode: i64, out: &Path) -> Result<String> {
    let (dataset, frames) = read_episode(dir, episode)?;
    let label = frames
        .column_by_name(LABEL_EVENT)
        .and_then(|c| c.as_boolean_opt())
        .ok_or_else(|| Error::Config(format!("{}: no boolean column '{LABEL_EVENT}' (run `wksp label` first)", dir.display())))?;
    let indices = batch::frame_indices(&frames)?;
    let detections: Vec<(i64, bool)> = (0..frames.num_rows()).filter(|&r| label.is_valid(r)).map(|r| (indices[r], label.value(r))).collect();
    let truth =
        frames.column_by_name(PRIVILEGED_EVENT).and_then(|c| c.as_boolean_opt()).map(|t| (0..frames.num_rows()).map(|r| t.is_valid(r) && t.value(r)).collect());
    let events = frames
        .column_by_name(EVENT_INDEX)
        .and_then(|c| c.as_primitive_opt::<Int32Type>())
        .map_or_else(Vec::new, |e| (0..frames.num_rows()).filter(|&r| e.is_valid(r)).map(|r| indices[r]).collect());
    let title = format!(
        "{} episode {episode}: labeler yes (red) / no (grey), truth (green), events (blue)",
        dataset.root().file_name().and_then(|n| n.to_str()).unwrap_or("")
    );
    let timeline = EventTimeline { frames: frames.num_rows(), detections: detections.clone(), truth, events: events.clone() };
    event_timeline(&title, &timeline, out)?;
    Ok(format!(
        "{}: episode {episode}: {} labeled frames ({} yes), {} events -> {}",
        dir.display(),
        detections.len(),
        detections.iter().filter(|d| d.1).count(),
        events.len(),
        out.display()
    ))
}

/// A filmstrip of one episode's frames.
#[derive(Debug, Clone)]
pub struct FilmstripRequest {
    /// The dataset.
    pub dir: PathBuf,
    /// The episode.
    pub episode: i64,
    /// The image column.
    pub camera: String,
    /// Every k-th frame (None: about 32 frames in all); marked frames are always shown.
    pub every: Option<usize>,
    /// Frames per row.
    pub columns: usize,
    /// The PNG to write.
    pub out: PathBuf,
}

/// Each frame's mark and whether it is highlighted: post-processed events first, else labeler
/// answers, else true event onsets; in recorded rollouts, the Keyframe rule's keyframes and the
/// Wksp decoder's firing slots (existence probability at least 0.5).
fn frame_marks(frames: &RecordBatch) -> Vec<(String, bool)> {
    let flags = |name: &str| frames.column_by_name(name).and_then(|c| c.as_boolean_opt().cloned());
    let event_index = frames.column_by_name(EVENT_INDEX).and_then(|c| c.as_primitive_opt::<Int32Type>().cloned());
    let (label, truth) = (flags(LABEL_EVENT), flags(PRIVILEGED_EVENT));
    let recorded = frames.column_by_name(EVAL_OUTCOME).is_some();
    // A rollout's keyframes: every frame its FIFO ever held (later ones push earlier ones out).
    let keyframes: std::collections::BTreeSet<i64> = match (recorded, frames.column_by_name(EVENT_MEMORY).and_then(|c| c.as_list_opt::<i32>().cloned())) {
        (true, Some(m)) => {
            (0..m.len()).filter_map(|r| m.value(r).as_primitive_opt::<arrow::datatypes::Int64Type>().map(|v| v.values().to_vec())).flatten().collect()
        }
        _ => Default::default(),
    };
    let firing = slot_probability_rows(frames)
        .ok()
        .flatten()
        .map(|(values, width)| values.chunks(width.max(1)).map(|p| p.iter().copied().fold(0f32, f32::max)).collect::<Vec<_>>());
    (0..frames.num_rows())
        .map(|t| {
            if keyframes.contains(&(t as i64)) {
                return ("keyframe".into(), true);
            }
            if let Some(p) = firing.as_ref().and_then(|f| f.get(t)).filter(|&&p| p >= 0.5) {
                return (format!("slot fires, p {p:.2}"), true);
            }
            if let Some(e) = &event_index {
                return if e.is_valid(t) { (format!("event {}", e.value(t)), true) } else { (String::new(), false) };
            }
            if let Some(l) = &label {
                return if l.is_valid(t) && l.value(t) { ("yes".into(), true) } else { (String::new(), false) };
            }
            match &truth {
                Some(p) if p.value(t) && (t == 0 || !p.value(t - 1)) => ("event".into(), true),
                _ => (String::new(), false),
            }
        })
        .collect()
}

/// A recorded rollout's slot probabilities, row-major, and the slot count: a fixed-size vector
/// column, or a one-slot decoder's plain float column; `None` where the frames have none.
pub(crate) fn slot_probability_rows(frames: &RecordBatch) -> Result<Option<(Vec<f32>, usize)>> {
    match frames.column_by_name(SLOT_PROBABILITY) {
        None => Ok(None),
        Some(c) if c.data_type() == &arrow::datatypes::DataType::Float32 => Ok(Some((c.as_primitive::<arrow::datatypes::Float32Type>().values().to_vec(), 1))),
        Some(_) => batch::f32_vector_rows(frames, SLOT_PROBABILITY).map(Some),
    }
}

/// The task text of an episode's first frame.
pub(crate) fn episode_task<'a>(dataset: &'a Dataset, frames: &RecordBatch) -> &'a str {
    let task = batch::i64_column(frames, wksp_operators::core::schema::TASK_INDEX).ok().filter(|c| !c.is_empty()).map(|c| c.value(0));
    task.and_then(|i| dataset.tasks().get(usize::try_from(i).ok()?)).map_or("", String::as_str)
}

/// Decodes every frame of `camera` in `frames` with its mark.
fn film_frames(frames: &RecordBatch, camera: &str, what: &str) -> Result<Vec<FilmFrame>> {
    let images = batch::png_rows(frames, camera).map_err(|e| Error::Config(format!("{what} (it needs an image column): {e}")))?;
    images
        .iter()
        .zip(frame_marks(frames))
        .enumerate()
        .map(|(t, (png, (mark, highlight)))| {
            let at = format!("{what} frame {t} column {camera}");
            let png = png.ok_or_else(|| Error::Config(format!("{at}: {}", batch::NO_IMAGE_BYTES)))?;
            let (rgb, width, height) = wksp_operators::sim::camera::decode_png(png, &at)?;
            Ok(FilmFrame { frame: t as i64, rgb, width, height, mark, highlight })
        })
        .collect()
}

/// Writes the frames of `camera` in one episode's `frames` as an MP4 at `fps`, each scaled 4
/// times and captioned with `title`, its timestep and its mark; returns the frame count.
pub fn write_episode_video(frames: &RecordBatch, camera: &str, title: &str, fps: u32, what: &str, out: &Path) -> Result<usize> {
    let film = film_frames(frames, camera, what)?;
    let images = film.iter().map(|f| captioned_frame(title, f, 4)).collect::<Result<Vec<_>>>()?;
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    }
    // Written next to it, then renamed into place.
    let tmp = out.with_extension("mp4.tmp");
    let encoded = wksp_operators::dataset::video::encode_mp4(&tmp, &images, fps, &wksp_operators::Location::default().column(camera));
    if encoded.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    encoded.map_err(|e| Error::Config(format!("{what}: {e}")))?;
    std::fs::rename(&tmp, out).map_err(|e| Error::io(out, e))?;
    Ok(images.len())
}

/// Writes one dataset episode as a captioned MP4 (`wksp render --mp4`); returns a line saying
/// what was written.
pub fn episode_video(dir: &Path, episode: i64, camera: &str, out: &Path) -> Result<String> {
    let (dataset, frames) = read_episode(dir, episode)?;
    let title = format!("episode {episode}: {}", episode_task(&dataset, &frames));
    let what = format!("{} episode {episode}", dir.display());
    let n = write_episode_video(&frames, camera, &title, dataset.info().fps, &what, out)?;
    Ok(format!("{}: {n} frames of episode {episode} -> {}", dir.display(), out.display()))
}

/// Draws the filmstrip `request` asks for; returns a line saying what was drawn.
pub fn episode_filmstrip(request: &FilmstripRequest) -> Result<String> {
    let FilmstripRequest { dir, episode, camera, every, columns, out } = request;
    let (dataset, frames) = read_episode(dir, *episode)?;
    let what = format!("{} episode {episode}", dir.display());
    let shown = draw_filmstrip(&frames, camera, *every, *columns, &format!("{}  episode {episode}", episode_task(&dataset, &frames)), &what, out)?;
    Ok(format!("{}: {shown} frames of episode {episode} -> {}", dir.display(), out.display()))
}

/// Draws one recorded rollout's frames of `camera` (about 32 of them, with each keyframe and
/// each frame where a decoder slot starts to fire) as a filmstrip titled `title` into the PNG
/// `out`.
pub fn rollout_filmstrip(frames: &RecordBatch, camera: &str, title: &str, out: &Path) -> Result<()> {
    draw_filmstrip(frames, camera, None, 8, title, title, out).map(|_| ())
}

/// Every `every`-th frame (None: about 32 in all) and each frame where a mark begins, under
/// `title`; returns the frames shown.
fn draw_filmstrip(frames: &RecordBatch, camera: &str, every: Option<usize>, columns: usize, title: &str, what: &str, out: &Path) -> Result<usize> {
    let n = frames.num_rows();
    let all = film_frames(frames, camera, what)?;
    let every = every.unwrap_or_else(|| n.div_ceil(32)).max(1);
    // A marked frame is shown where its mark begins: a decoder slot that fires for the rest of
    // the episode marks one frame, not hundreds.
    let begins: Vec<bool> = (0..all.len()).map(|t| all[t].highlight && (t == 0 || !all[t - 1].highlight)).collect();
    let film: Vec<FilmFrame> = all.into_iter().zip(begins).filter(|(f, begins)| (f.frame as usize).is_multiple_of(every) || *begins).map(|(f, _)| f).collect();
    filmstrip(&format!("{title}  ({n} frames, one in {every} shown; red: marked)"), &film, columns, 128, out)?;
    Ok(film.len())
}
