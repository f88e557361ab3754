//! `wksp view`: one episode of a dataset as a Rerun recording (`.rrd`), written with Rerun's
//! Rust SDK and scrubbed through in the Rerun viewer (no viewer is needed to write it): the
//! camera frames with the VLM's points and the salient patches drawn on them, state and action
//! as time series, the labeler's answers and the post-processed events, and, given an encoder
//! run, the set decoder's slot probabilities and the workspace tokens' first principal
//! components (without one: the components of a `workspace.token` column, and a recorded
//! rollout's slot probabilities).
//!
//! # Schema in
//! Any wksp or LeRobot v3 dataset (`dtype: video` cameras decoded as every verb decodes them).
//! Only the frame keys are required; every other column is drawn where the dataset has it:
//! image columns `observation.images.*`, `observation.state`, `action`, `label.event`,
//! `label.point.event` / `label.point.transient` (on the point stage's camera),
//! `privileged.event`, `privileged.point.*`, `event.index`, `event.memory`, `salient.patch`
//! with `salient.kind` and `salient.step` (on the grid of the salient stage's token column),
//! `workspace.token`, and a recorded rollout's `workspace.slot_probability`, `eval.replan` and
//! `eval.outcome`.
//!
//! # Recording out
//! Timelines `frame` (`frame_index`) and `time` (`timestamp`, seconds). Entities:
//! - `task` (TextDocument, static): the episode's task, the dataset and the stages that made it.
//! - `cameras/<camera>` (EncodedImage, PNG) per image column `observation.images.<camera>`, and
//!   on it, in pixels: `vlm_points` (Points2D: the pointer's answers, event red, transient
//!   yellow), `true_points` (Points2D: where `privileged.point.*` says the
//!   objects truly are, green), `salient` (Boxes2D: the
//!   patches of S_t, labelled with their kind and source step). Each is logged on every frame,
//!   empty where the frame has none, so nothing stale stays on screen.
//! - `observation/state`, `action` (Scalars, one series per component, named after the
//!   feature's `names`).
//! - `vlm/event` (Scalars: 1 yes, 0 no, on labeled frames only) and `vlm/answers` (TextLog).
//! - `events/truth` (Scalars: `privileged.event`), `events/post_processed` (TextLog on each
//!   frame with an `event.index`), `events/remembered` (Scalars: how many events
//!   `event.memory` holds).
//! - `workspace/slot_probability` (Scalars, one series per decoder slot) and
//!   `workspace/principal_components` (Scalars: the tokens' first three principal components
//!   over the episode, each series named with its share of the variance).
//! - Recorded rollouts: `eval/replan` (Scalars), `eval/outcome` (TextDocument, static).

use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow::array::{Array, AsArray, RecordBatch};
use arrow::datatypes::{DataType, Float64Type, Int32Type};
use wksp_operators::core::batch;
use wksp_operators::core::op::{StageRef, run_episodes};
use wksp_operators::core::schema::{
    ACTION, EVENT_INDEX, EVENT_MEMORY, IMAGE_GLOBAL, LABEL_EVENT, LABEL_POINT_EVENT, LABEL_POINT_TRANSIENT, OBSERVATION_IMAGES_PREFIX, OBSERVATION_STATE,
    PRIVILEGED_EVENT, PRIVILEGED_POINT_EVENT, PRIVILEGED_POINT_TRANSIENT, TIMESTAMP, WORKSPACE_TOKEN,
};
use wksp_operators::dataset::Dataset;
use wksp_operators::learn::encoder::WorkspaceModel;
use wksp_operators::learn::policy::recording::{EVAL_OUTCOME, EVAL_REPLAN, SLOT_PROBABILITY, slot_probabilities};
use wksp_operators::stages::encode::EncodeConfig;
use wksp_operators::stages::salient::{KIND_EVENT, SALIENT_KIND, SALIENT_PATCH, SALIENT_STEP, SalientSetsConfig};
use wksp_operators::stages::tokenize::{TOKENS_PREFIX, tokenizer_of};
use wksp_operators::vision::TokenGrid;
use wksp_operators::{Error, Result};

use crate::inspect::read_episode;

/// What `wksp view` draws.
#[derive(Debug, Clone)]
pub struct ViewRequest {
    /// The dataset.
    pub dir: PathBuf,
    /// The episode.
    pub episode: i64,
    /// A `wksp train-encoder` run whose encoder embeds the episode (its decoder then gives the
    /// slot probabilities); without one, a `workspace.token` column is drawn where there is one.
    pub encoder: Option<PathBuf>,
    /// The `.rrd` file to write.
    pub out: PathBuf,
}

/// How many principal components of the workspace tokens are drawn.
const COMPONENTS: usize = 3;

/// Writes the recording `request` asks for, atomically (a temporary file renamed into place);
/// returns a line saying what was drawn.
pub fn episode_view(request: &ViewRequest) -> Result<String> {
    let (dataset, frames) = read_episode(&request.dir, request.episode)?;
    let what = format!("{} episode {}", request.dir.display(), request.episode);
    let workspace = match &request.encoder {
        Some(run) => Some(encoded_workspace(run, &frames, &what)?),
        None => recorded_workspace(&frames)?,
    };
    if let Some(dir) = request.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    }
    let tmp = request.out.with_extension("rrd.tmp");
    let rerun_error = |e: &dyn std::fmt::Display| Error::io(&tmp, std::io::Error::other(e.to_string()));
    // Enabled whatever RERUN says in the environment: the file is what was asked for.
    let recording = rerun::RecordingStreamBuilder::new("wksp").enabled(true).save(&tmp).map_err(|e| rerun_error(&e))?;
    let logged = log_episode(&recording, &dataset, &frames, workspace.as_ref(), &what);
    let flushed = recording.flush_blocking();
    drop(recording);
    let entities = match (logged, flushed) {
        (Ok(entities), Ok(())) => entities,
        (Err(e), _) => {
            let _ = std::fs::remove_file(&tmp);
            return Err(e);
        }
        (_, Err(e)) => {
            let _ = std::fs::remove_file(&tmp);
            return Err(rerun_error(&e));
        }
    };
    if let Err(e) = std::fs::rename(&tmp, &request.out) {
        let _ = std::fs::remove_file(&tmp);
        return Err(Error::io(&request.out, e));
    }
    Ok(format!("{what}: {} frames, {} -> {}", frames.num_rows(), entities.join(", "), request.out.display()))
}

/// An episode's workspace tokens (rows of `dim`) and the decoder's slot probabilities (rows of
/// `slots`), each where known.
pub(crate) struct Workspace {
    pub tokens: Option<(Vec<f32>, usize)>,
    pub slots: Option<(Vec<f32>, usize)>,
}

/// The tokens and slot probabilities a recorded rollout or an encoded dataset holds, if any.
pub(crate) fn recorded_workspace(frames: &RecordBatch) -> Result<Option<Workspace>> {
    let tokens = frames.column_by_name(WORKSPACE_TOKEN).is_some().then(|| batch::f32_vector_rows(frames, WORKSPACE_TOKEN)).transpose()?;
    let slots = crate::inspect::slot_probability_rows(frames)?;
    Ok((tokens.is_some() || slots.is_some()).then_some(Workspace { tokens, slots }))
}

/// The episode embedded by the encoder of `run` (the encode stage itself, seed 0 like `wksp
/// encode`'s default) and read by its decoder.
pub(crate) fn encoded_workspace(run: &Path, frames: &RecordBatch, what: &str) -> Result<Workspace> {
    // The stage appends its own token column: drop a recorded one first.
    let keep: Vec<usize> =
        (0..frames.num_columns()).filter(|&i| ![WORKSPACE_TOKEN, SLOT_PROBABILITY].contains(&frames.schema().field(i).name().as_str())).collect();
    let input = frames.project(&keep)?;
    let stage: StageRef = Arc::new(EncodeConfig { run: run.to_path_buf(), seed: 0 });
    let encoded =
        run_episodes(&[stage], &input.schema(), [Ok(input.clone())]).map_err(|e| Error::Config(format!("{what}: encoding with {}: {e}", run.display())))?;
    let encoded = encoded.first().ok_or_else(|| Error::Internal("the encode stage gave no batch for one episode".into()))?;
    let (tokens, dim) = batch::f32_vector_rows(encoded, WORKSPACE_TOKEN)?;
    let slots = decoded_slots(run, &tokens, dim)?;
    Ok(Workspace { tokens: Some((tokens, dim)), slots: Some(slots) })
}

/// The slot probabilities (rows of `slots`) that the decoder of `run` reads from `tokens`
/// (rows of `dim`).
pub(crate) fn decoded_slots(run: &Path, tokens: &[f32], dim: usize) -> Result<(Vec<f32>, usize)> {
    let model = WorkspaceModel::load(run)?;
    let slots: Vec<f32> = tokens.chunks(dim.max(1)).map(|w| slot_probabilities(&model, w)).collect::<Result<Vec<_>>>()?.concat();
    let width = slots.len() / (tokens.len() / dim.max(1)).max(1);
    Ok((slots, width))
}

/// The first `k` principal components of `rows` (row-major, `dim` wide) over the rows: each
/// row's scores (row-major, `k'` wide, `k' = min(k, dim, rows)`) and each component's share of
/// the total variance. A component's sign is fixed so that its largest loading is positive.
/// Rows holding a non-finite value give no components.
pub fn principal_components(rows: &[f32], dim: usize, k: usize) -> (Vec<f32>, Vec<f64>) {
    let n = rows.len().checked_div(dim).unwrap_or(0);
    let k = k.min(dim).min(n);
    // An eigensolver on non-finite values need not converge (a diverged encoder's tokens).
    if k == 0 || rows.iter().any(|v| !v.is_finite()) {
        return (Vec::new(), Vec::new());
    }
    let x = nalgebra::DMatrix::from_row_iterator(n, dim, rows.iter().map(|&v| f64::from(v)));
    let mean = x.row_mean();
    let centered = nalgebra::DMatrix::from_fn(n, dim, |r, c| x[(r, c)] - mean[c]);
    let covariance = centered.transpose() * &centered / (n.max(2) - 1) as f64;
    let eigen = covariance.symmetric_eigen();
    let mut order: Vec<usize> = (0..dim).collect();
    order.sort_by(|&a, &b| eigen.eigenvalues[b].total_cmp(&eigen.eigenvalues[a]));
    let total: f64 = eigen.eigenvalues.iter().map(|v| v.max(0.0)).sum();
    let mut scores = vec![0f32; n * k];
    let mut shares = Vec::with_capacity(k);
    for (j, &i) in order.iter().take(k).enumerate() {
        let mut axis = eigen.eigenvectors.column(i).into_owned();
        let largest = axis.iter().copied().fold(0f64, |m, v| if v.abs() > m.abs() { v } else { m });
        if largest < 0.0 {
            axis = -axis;
        }
        let projected = &centered * axis;
        for r in 0..n {
            scores[r * k + j] = projected[r] as f32;
        }
        shares.push(if total > 0.0 { eigen.eigenvalues[i].max(0.0) / total } else { 0.0 });
    }
    (scores, shares)
}

/// The pixel box `(min, size)` of patch `patch` of `grid` on a `width` x `height` frame.
pub fn patch_box(patch: usize, grid: &TokenGrid, width: usize, height: usize) -> ([f32; 2], [f32; 2]) {
    let [rows, cols] = grid.grid;
    let [x0, y0, x1, y1] = grid.view;
    let (row, col) = (patch / cols.max(1), patch % cols.max(1));
    let (w, h) = ((x1 - x0) / cols.max(1) as f64, (y1 - y0) / rows.max(1) as f64);
    let min = [(x0 + col as f64 * w) * width as f64, (y0 + row as f64 * h) * height as f64];
    ([min[0] as f32, min[1] as f32], [(w * width as f64) as f32, (h * height as f64) as f32])
}

/// The values of a boolean or numeric column as f64 per row (`None` where null), if present.
fn scalar_rows(frames: &RecordBatch, name: &str) -> Result<Option<Vec<Option<f64>>>> {
    let Some(column) = frames.column_by_name(name) else { return Ok(None) };
    if !(column.data_type().is_numeric() || column.data_type() == &DataType::Boolean) {
        return Ok(None);
    }
    let cast = arrow::compute::cast(column, &DataType::Float64)?;
    let values = cast.as_primitive::<Float64Type>();
    Ok(Some((0..values.len()).map(|r| values.is_valid(r).then(|| values.value(r))).collect()))
}

/// The rows of a list column as vectors of i64 (`None` where the column is missing or not a
/// list of integers; an empty vector where a row is null).
fn int_list_rows(frames: &RecordBatch, name: &str) -> Result<Option<Vec<Vec<i64>>>> {
    let Some(list) = frames.column_by_name(name).and_then(|c| c.as_list_opt::<i32>()) else { return Ok(None) };
    if !list.value_type().is_integer() {
        return Ok(None);
    }
    (0..list.len())
        .map(|r| {
            if list.is_null(r) {
                return Ok(Vec::new());
            }
            let values = arrow::compute::cast(&list.value(r), &DataType::Int64)?;
            Ok(values.as_primitive::<arrow::datatypes::Int64Type>().values().to_vec())
        })
        .collect::<Result<Vec<_>>>()
        .map(Some)
}

/// The names of a vector feature's components, or their indices where it has none.
fn component_names(dataset: &Dataset, name: &str, width: usize) -> Vec<String> {
    match dataset.info().features.get(name).and_then(|f| f.names.clone()) {
        Some(names) if names.len() == width => names,
        _ => (0..width).map(|i| format!("{name}[{i}]")).collect(),
    }
}

/// A salient set's drawing: where its token column's patches lie and on which camera.
struct SalientGrid {
    camera: String,
    grid: TokenGrid,
}

/// The salient stage's token column, its camera and its patch grid, where the dataset says.
fn salient_grid(dataset: &Dataset, frames: &RecordBatch) -> Option<SalientGrid> {
    frames.column_by_name(SALIENT_PATCH)?;
    let tokens = SalientSetsConfig::of_dataset(dataset).map(|c| c.tokens).unwrap_or_else(|| format!("{TOKENS_PREFIX}global"));
    let camera = tokenizer_of(dataset, &tokens)
        .map(|t| t.camera)
        .unwrap_or_else(|| format!("{OBSERVATION_IMAGES_PREFIX}{}", tokens.strip_prefix(TOKENS_PREFIX).unwrap_or(&tokens)));
    let schema = frames.schema();
    let grid = schema.field_with_name(&tokens).ok().and_then(TokenGrid::of_field)?;
    Some(SalientGrid { camera, grid })
}

/// The camera the point stage asked about (its provenance), else the global one.
fn pointer_camera(dataset: &Dataset) -> String {
    let stage = dataset.info().wksp_stages.iter().rev().find(|s| s.stage == "point");
    stage.and_then(|s| s.config.get("camera")?.as_str().map(String::from)).unwrap_or_else(|| IMAGE_GLOBAL.to_string())
}

/// One camera's frames and its size in pixels (from its first frame).
struct Camera<'a> {
    column: String,
    entity: String,
    images: Vec<Option<&'a [u8]>>,
    size: [usize; 2],
}

/// Every image column of `frames`.
fn cameras<'a>(frames: &'a RecordBatch, what: &str) -> Result<Vec<Camera<'a>>> {
    let schema = frames.schema();
    let columns: Vec<String> = schema
        .fields()
        .iter()
        .filter(|f| f.name().starts_with(OBSERVATION_IMAGES_PREFIX) && matches!(f.data_type(), DataType::Struct(_)))
        .map(|f| f.name().clone())
        .collect();
    columns
        .into_iter()
        .map(|column| {
            let images = batch::png_rows(frames, &column)?;
            let first = images.iter().flatten().next().ok_or_else(|| Error::Config(format!("{what} column {column}: {}", batch::NO_IMAGE_BYTES)))?;
            let (_, width, height) = wksp_operators::sim::camera::decode_png(first, &format!("{what} column {column}"))?;
            let entity = format!("cameras/{}", &column[OBSERVATION_IMAGES_PREFIX.len()..]);
            Ok(Camera { column, entity, images, size: [width, height] })
        })
        .collect()
}

/// A points column's rows (`None` where a row is null), where the dataset has the column.
type PointRows = Option<Vec<Option<Vec<[f32; 2]>>>>;

/// The points of a column, where the dataset has it: a list of points per row (the pointer's
/// answers), or one point per row (the simulator's truth; a non-finite one is no point).
fn points_of(frames: &RecordBatch, name: &str) -> Result<PointRows> {
    match frames.column_by_name(name).map(|c| c.data_type().clone()) {
        None => Ok(None),
        Some(DataType::FixedSizeList(..)) => {
            let (values, width) = batch::f32_vector_rows(frames, name)?;
            if width != 2 {
                return Err(Error::schema(wksp_operators::Location::default().column(name), format!("a point has 2 components, not {width}")));
            }
            Ok(Some(values.chunks(2).map(|p| p.iter().all(|v| v.is_finite()).then(|| vec![[p[0], p[1]]])).collect()))
        }
        Some(_) => batch::points_rows(frames, name).map(Some),
    }
}

/// Points drawn on a camera: event points in one colour, transient ones in another.
struct PointLayer<'a> {
    entity: String,
    size: [usize; 2],
    events: &'a PointRows,
    transients: &'a PointRows,
    colors: [rerun::Color; 2],
}

/// A vector column drawn as one series per component.
struct Series {
    entity: &'static str,
    rows: Vec<f32>,
    width: usize,
}

/// Logs every entity of the module docs; returns the entities logged.
fn log_episode(rec: &rerun::RecordingStream, dataset: &Dataset, frames: &RecordBatch, workspace: Option<&Workspace>, what: &str) -> Result<Vec<String>> {
    let log_error = |e: rerun::RecordingStreamError| Error::Internal(format!("{what}: logging to Rerun: {e}"));
    let n = frames.num_rows();
    let indices = batch::frame_indices(frames)?;
    let timestamps = scalar_rows(frames, TIMESTAMP)?.unwrap_or_else(|| vec![None; n]);
    let mut entities: Vec<String> = vec!["task".into()];

    let task = crate::inspect::episode_task(dataset, frames);
    let stages: Vec<String> = dataset.info().wksp_stages.iter().map(|s| format!("- `{}` {}", s.stage, s.fingerprint)).collect();
    let text = format!("# {task}\n\n{what}\n\nMade by:\n{}", if stages.is_empty() { "- (no wksp stages)".to_string() } else { stages.join("\n") });
    rec.log_static("task", &rerun::TextDocument::from_markdown(text)).map_err(log_error)?;

    let cameras = cameras(frames, what)?;
    entities.extend(cameras.iter().map(|c| c.entity.clone()));
    let camera_entity = |column: &str| cameras.iter().find(|c| c.column == column).map(|c| (c.entity.clone(), c.size));
    let (event_points, transient_points) = (points_of(frames, LABEL_POINT_EVENT)?, points_of(frames, LABEL_POINT_TRANSIENT)?);
    let pointed = camera_entity(&pointer_camera(dataset)).filter(|_| event_points.is_some() || transient_points.is_some());
    let (true_event, true_transient) = (points_of(frames, PRIVILEGED_POINT_EVENT)?, points_of(frames, PRIVILEGED_POINT_TRANSIENT)?);
    let truly_pointed = camera_entity(IMAGE_GLOBAL).filter(|_| true_event.is_some() || true_transient.is_some());
    let salient = salient_grid(dataset, frames).and_then(|g| camera_entity(&g.camera).map(|c| (g, c)));
    let (salient_patch, salient_kind, salient_step) =
        (int_list_rows(frames, SALIENT_PATCH)?, int_list_rows(frames, SALIENT_KIND)?, int_list_rows(frames, SALIENT_STEP)?);
    let red_yellow = [rerun::Color::from_rgb(230, 40, 40), rerun::Color::from_rgb(240, 200, 30)];
    let green = [rerun::Color::from_rgb(40, 200, 80); 2];
    let point_layers: Vec<PointLayer> = [
        (pointed.map(|(e, s)| (format!("{e}/vlm_points"), s)), &event_points, &transient_points, red_yellow),
        (truly_pointed.map(|(e, s)| (format!("{e}/true_points"), s)), &true_event, &true_transient, green),
    ]
    .into_iter()
    .filter_map(|(target, events, transients, colors)| target.map(|(entity, size)| PointLayer { entity, size, events, transients, colors }))
    .collect();
    entities.extend(point_layers.iter().map(|l| l.entity.clone()));
    entities.extend(salient.iter().map(|(_, (e, _))| format!("{e}/salient")));

    let mut series = Vec::new();
    for (entity, column) in [("observation/state", OBSERVATION_STATE), ("action", ACTION)] {
        let float32_vector =
            frames.column_by_name(column).is_some_and(|c| matches!(c.data_type(), DataType::FixedSizeList(f, _) if f.data_type() == &DataType::Float32));
        if float32_vector {
            let (rows, width) = batch::f32_vector_rows(frames, column)?;
            let names = component_names(dataset, column, width);
            rec.log_static(entity, &rerun::SeriesLines::new().with_names(names)).map_err(log_error)?;
            series.push(Series { entity, rows, width });
        }
    }
    if let Some(workspace) = workspace {
        if let Some((rows, width)) = &workspace.slots {
            let names: Vec<String> = (0..*width).map(|i| format!("slot {i}")).collect();
            rec.log_static("workspace/slot_probability", &rerun::SeriesLines::new().with_names(names)).map_err(log_error)?;
            series.push(Series { entity: "workspace/slot_probability", rows: rows.clone(), width: *width });
        }
        if let Some((tokens, dim)) = &workspace.tokens {
            let (scores, shares) = principal_components(tokens, *dim, COMPONENTS);
            if !shares.is_empty() {
                let names: Vec<String> = shares.iter().enumerate().map(|(i, s)| format!("PC{} ({:.0}% of variance)", i + 1, 100.0 * s)).collect();
                rec.log_static("workspace/principal_components", &rerun::SeriesLines::new().with_names(names)).map_err(log_error)?;
                series.push(Series { entity: "workspace/principal_components", rows: scores, width: shares.len() });
            }
        }
    }
    entities.extend(series.iter().map(|s| s.entity.to_string()));

    let scalars: Vec<(&str, Vec<Option<f64>>)> = [("vlm/event", LABEL_EVENT), ("events/truth", PRIVILEGED_EVENT), ("eval/replan", EVAL_REPLAN)]
        .into_iter()
        .filter_map(|(entity, column)| scalar_rows(frames, column).transpose().map(|rows| rows.map(|r| (entity, r))))
        .collect::<Result<_>>()?;
    entities.extend(scalars.iter().map(|(e, _)| e.to_string()));
    let labels = frames.column_by_name(LABEL_EVENT).and_then(|c| c.as_boolean_opt());
    if labels.is_some() {
        entities.push("vlm/answers".into());
    }
    let event_index = frames.column_by_name(EVENT_INDEX).and_then(|c| c.as_primitive_opt::<Int32Type>());
    if event_index.is_some() {
        entities.push("events/post_processed".into());
    }
    let remembered = int_list_rows(frames, EVENT_MEMORY)?;
    if remembered.is_some() {
        entities.push("events/remembered".into());
    }
    if let Some(outcome) = frames.column_by_name(EVAL_OUTCOME).and_then(|c| c.as_string_opt::<i32>()).filter(|o| !o.is_empty() && o.is_valid(0)) {
        rec.log_static("eval/outcome", &rerun::TextDocument::new(format!("outcome: {}", outcome.value(0)))).map_err(log_error)?;
        entities.push("eval/outcome".into());
    }

    for t in 0..n {
        rec.set_time_sequence("frame", indices[t]);
        if let Some(seconds) = timestamps[t] {
            rec.set_duration_secs("time", seconds);
        }
        for camera in &cameras {
            if let Some(png) = camera.images[t] {
                rec.log(camera.entity.as_str(), &rerun::EncodedImage::from_file_contents(png.to_vec()).with_media_type(rerun::MediaType::png()))
                    .map_err(log_error)?;
            }
        }
        let pixels = |points: &PointRows, size: [usize; 2]| -> Vec<(f32, f32)> {
            let row = points.as_ref().and_then(|p| p[t].clone()).unwrap_or_default();
            row.iter().map(|p| (p[0] * size[0] as f32, p[1] * size[1] as f32)).collect()
        };
        for PointLayer { entity, size, events, transients, colors } in &point_layers {
            let (events, transients) = (pixels(events, *size), pixels(transients, *size));
            let labels: Vec<&str> = events.iter().map(|_| "event").chain(transients.iter().map(|_| "transient")).collect();
            let colors: Vec<rerun::Color> = events.iter().map(|_| colors[0]).chain(transients.iter().map(|_| colors[1])).collect();
            let positions: Vec<(f32, f32)> = events.into_iter().chain(transients).collect();
            rec.log(entity.as_str(), &rerun::Points2D::new(positions).with_labels(labels).with_colors(colors).with_radii([2.0])).map_err(log_error)?;
        }
        if let (Some((grid, (entity, size))), Some(patches)) = (&salient, &salient_patch) {
            let kinds = salient_kind.as_ref().map(|k| k[t].clone()).unwrap_or_default();
            let steps = salient_step.as_ref().map(|s| s[t].clone()).unwrap_or_default();
            let boxes: Vec<([f32; 2], [f32; 2])> = patches[t].iter().map(|&p| patch_box(p.max(0) as usize, &grid.grid, size[0], size[1])).collect();
            let event = |i: usize| kinds.get(i).is_some_and(|&k| k == i64::from(KIND_EVENT));
            let labels: Vec<String> = (0..boxes.len())
                .map(|i| format!("{} @{}", if event(i) { "event" } else { "transient" }, steps.get(i).map_or_else(|| "?".into(), i64::to_string)))
                .collect();
            let colors: Vec<rerun::Color> =
                (0..boxes.len()).map(|i| if event(i) { rerun::Color::from_rgb(230, 40, 40) } else { rerun::Color::from_rgb(240, 200, 30) }).collect();
            let archetype = rerun::Boxes2D::from_mins_and_sizes(boxes.iter().map(|b| (b.0[0], b.0[1])), boxes.iter().map(|b| (b.1[0], b.1[1])));
            rec.log(format!("{entity}/salient"), &archetype.with_labels(labels).with_colors(colors)).map_err(log_error)?;
        }
        for s in &series {
            let row = &s.rows[t * s.width..(t + 1) * s.width];
            rec.log(s.entity, &rerun::Scalars::new(row.iter().map(|&v| f64::from(v)))).map_err(log_error)?;
        }
        for (entity, rows) in &scalars {
            if let Some(v) = rows[t] {
                rec.log(*entity, &rerun::Scalars::single(v)).map_err(log_error)?;
            }
        }
        if let Some(labels) = labels.filter(|l| l.is_valid(t)) {
            rec.log("vlm/answers", &rerun::TextLog::new(format!("frame {}: {}", indices[t], if labels.value(t) { "yes" } else { "no" }))).map_err(log_error)?;
        }
        if let Some(e) = event_index.filter(|e| e.is_valid(t)) {
            rec.log("events/post_processed", &rerun::TextLog::new(format!("event {} at frame {}", e.value(t), indices[t]))).map_err(log_error)?;
        }
        if let Some(remembered) = &remembered {
            rec.log("events/remembered", &rerun::Scalars::single(remembered[t].len() as f64)).map_err(log_error)?;
        }
    }
    Ok(entities)
}

#[cfg(test)]
mod tests {
    use super::*;
    use wksp_operators::vision::patch_of;

    #[test]
    fn each_patch_box_holds_exactly_the_points_patch_lookup_gives_its_patch() {
        // The oracle is patch lookup itself: a box's centre and points just inside its corners
        // name its patch; a cropped view shifts and shrinks the boxes.
        for grid in [TokenGrid::full([4, 4]), TokenGrid { grid: [2, 3], view: [0.125, 0.0, 0.875, 1.0] }] {
            let (width, height) = (64, 48);
            for patch in 0..grid.patches() {
                let (min, size) = patch_box(patch, &grid, width, height);
                let norm = |x: f32, y: f32| [x / width as f32, y / height as f32];
                for (x, y) in [(0.5, 0.5), (0.01, 0.01), (0.99, 0.99), (0.01, 0.99)] {
                    let point = norm(min[0] + x * size[0], min[1] + y * size[1]);
                    assert_eq!(patch_of(point, &grid), Some(patch), "{grid:?} patch {patch} at ({x}, {y})");
                }
            }
            let (_, size) = patch_box(0, &grid, width, height);
            let cover = size[0] * grid.grid[1] as f32 * size[1] * grid.grid[0] as f32;
            let view = (grid.view[2] - grid.view[0]) * (grid.view[3] - grid.view[1]) * (width * height) as f64;
            assert!((f64::from(cover) - view).abs() < 1e-3, "the boxes tile the view: {cover} vs {view}");
        }
    }

    #[test]
    fn a_one_slot_decoders_plain_probability_column_is_one_series() {
        use arrow::array::Float32Array;
        use arrow::datatypes::{Field, Schema};
        let schema = Arc::new(Schema::new(vec![Field::new(SLOT_PROBABILITY, DataType::Float32, false)]));
        let frames = RecordBatch::try_new(schema, vec![Arc::new(Float32Array::from(vec![0.25, 0.75, 1.0]))]).unwrap();
        let workspace = recorded_workspace(&frames).unwrap().unwrap();
        assert_eq!(workspace.slots, Some((vec![0.25, 0.75, 1.0], 1)));
        assert!(workspace.tokens.is_none());
    }

    #[test]
    fn principal_components_recover_the_axes_of_an_analytic_cloud() {
        // Rows a_r u + b_r v + c with orthonormal u, v in 4 dimensions and var(a) > var(b): the
        // first component is u with scores a - mean(a), the second v, and the shares are
        // var(a) / (var(a) + var(b)) and the rest.
        let s = 0.5f64.sqrt();
        let (u, v) = ([s, s, 0.0, 0.0], [0.0, 0.0, -s, s]);
        let a: Vec<f64> = (0..20).map(|i| f64::from(i) - 9.5).collect();
        // b = +1, -1, -1, +1, ...: mean zero and uncorrelated with a.
        let b: Vec<f64> = (0..20).map(|i| if i % 4 == 0 || i % 4 == 3 { 1.0 } else { -1.0 }).collect();
        let (a, b) = (&a, &b);
        let rows: Vec<f32> = (0..20).flat_map(|r| (0..4).map(move |c| (a[r] * u[c] + b[r] * v[c] + [3.0, -1.0, 0.5, 2.0][c]) as f32)).collect();
        let (scores, shares) = principal_components(&rows, 4, 3);
        assert_eq!(shares.len(), 3);
        let var = |x: &[f64]| x.iter().map(|v| v * v).sum::<f64>() / 19.0;
        let (va, vb) = (var(a), var(b));
        assert!((shares[0] - va / (va + vb)).abs() < 1e-6 && (shares[1] - vb / (va + vb)).abs() < 1e-6 && shares[2].abs() < 1e-6, "{shares:?}");
        for r in 0..20 {
            // u's largest loading is positive already; v's is +s at index 3.
            assert!((f64::from(scores[r * 3]) - a[r]).abs() < 1e-4, "row {r}: {} vs {}", scores[r * 3], a[r]);
            assert!((f64::from(scores[r * 3 + 1]) - b[r]).abs() < 1e-4, "row {r}: {} vs {}", scores[r * 3 + 1], b[r]);
        }
        assert_eq!(principal_components(&rows[..4], 4, 3).0.len(), 1, "one row: one component");
        assert!(principal_components(&[], 4, 3).1.is_empty());
        let mut diverged = rows.clone();
        diverged[5] = f32::NAN;
        assert!(principal_components(&diverged, 4, 3).1.is_empty(), "non-finite tokens give no components");
    }
}
