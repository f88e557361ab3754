//! `wksp plot decoder` and `wksp plot tokens`: what a workspace model does over one episode (the
//! paper's figures "decoder_firing" and "generalization", right).
//!
//! - Decoder firing: each decoder slot's existence probability per step, with the true event
//!   onsets (`privileged.event` turning true) and the post-processed events (`event.index`)
//!   marked.
//! - Token smoothness: the episode's workspace tokens on their first two principal components,
//!   step by step, beside the same for each frame's mean patch token (what a baseline without a
//!   pooler observes of the camera), the events marked on both.
//!
//! # Schema in
//! One episode of a dataset with `workspace.token` (an encoded dataset, a recorded rollout, which
//! also holds `workspace.slot_probability`), or of any dataset the encoder run `--encoder` reads
//! (the episode is then encoded anew, as `wksp encode` with seed 0 encodes it).
//!
//! # Out
//! The PNG, and its numbers beside it as CSV (`OUT.csv`): `frame`, then per slot `slot_{k}`
//! (decoder), or `token_pc1`, `token_pc2` and, where the dataset has patch tokens,
//! `camera_pc1`, `camera_pc2` (tokens).

use std::path::PathBuf;

use arrow::array::{Array, AsArray, RecordBatch};
use wksp_operators::core::schema::{EVENT_INDEX, PRIVILEGED_EVENT};
use wksp_operators::dataset::writer::write_atomic;
use wksp_operators::stages::tokenize::{TOKENS_PREFIX, tensor_rows};
use wksp_operators::vision::patch::mean_token;
use wksp_operators::{Error, Result};

use crate::inspect::read_episode;
use crate::plot::{EpisodeMarks, TokenPath, slot_firing, token_paths};
use crate::view::{Workspace, decoded_slots, encoded_workspace, principal_components, recorded_workspace};

/// One episode's figure.
#[derive(Debug, Clone)]
pub struct WorkspaceFigureRequest {
    /// The dataset.
    pub dir: PathBuf,
    /// The episode.
    pub episode: i64,
    /// An encoder run to encode the episode with (else the dataset's own tokens).
    pub encoder: Option<PathBuf>,
    /// The PNG to write (its CSV goes beside it).
    pub out: PathBuf,
}

/// Draws the decoder's slot probabilities over the episode; returns a line saying what was drawn.
pub fn decoder_firing(request: &WorkspaceFigureRequest) -> Result<String> {
    let (frames, workspace, what) = episode_workspace(request)?;
    let (values, slots) = match (workspace.slots, workspace.tokens, &request.encoder) {
        (Some(slots), _, _) => slots,
        (None, Some((tokens, dim)), Some(run)) => decoded_slots(run, &tokens, dim)?,
        _ => return Err(Error::Config(format!("{what}: no slot probabilities to draw; give the encoder run with --encoder"))),
    };
    let series: Vec<Vec<f32>> = (0..slots).map(|k| values.iter().skip(k).step_by(slots.max(1)).copied().collect()).collect();
    let marks = marks(&frames)?;
    let title = format!("{what}: decoder slot existence probabilities ({slots} slots)");
    slot_firing(&title, &series, &marks, &request.out)?;
    let names: Vec<String> = (0..slots).map(|k| format!("slot_{k}")).collect();
    let csv_path = write_columns(&request.out, &names, &series, frames.num_rows())?;
    let fired = series.iter().filter(|s| s.iter().any(|&p| p >= 0.5)).count();
    Ok(format!("{what}: {slots} slots over {} frames ({fired} fire at p >= 0.5) -> {}, {}", frames.num_rows(), request.out.display(), csv_path.display()))
}

/// Draws the workspace tokens' first two principal components over the episode, beside the mean
/// patch tokens'; returns a line saying what was drawn.
pub fn token_trajectory(request: &WorkspaceFigureRequest) -> Result<String> {
    let (frames, workspace, what) = episode_workspace(request)?;
    let (tokens, dim) = workspace.tokens.ok_or_else(|| Error::Config(format!("{what}: no workspace.token column; give the encoder run with --encoder")))?;
    let mut paths = vec![path_of("workspace.token", &tokens, dim)];
    let camera = format!("{TOKENS_PREFIX}global");
    if frames.column_by_name(&camera).is_some() {
        let (patches, count, channels) = tensor_rows(&frames, &camera)?;
        let means: Vec<f32> = patches.chunks((count * channels).max(1)).flat_map(|frame| mean_token(frame, channels)).collect();
        paths.push(path_of(&format!("{camera} (mean patch token)"), &means, channels));
    }
    let marks = marks(&frames)?;
    token_paths(&format!("{what}: first two principal components over the episode"), &paths, &marks, &request.out)?;
    let names: Vec<String> = ["token", "camera"].iter().take(paths.len()).flat_map(|p| [format!("{p}_pc1"), format!("{p}_pc2")]).collect();
    let columns: Vec<Vec<f32>> = paths.iter().flat_map(|p| [0, 1].map(|i| p.points.iter().map(|q| q[i]).collect())).collect();
    let csv_path = write_columns(&request.out, &names, &columns, frames.num_rows())?;
    let shares: Vec<String> = paths.iter().map(|p| format!("{} {:.0}%", p.name, 100.0 * (p.shares[0] + p.shares[1]))).collect();
    Ok(format!(
        "{what}: {} frames, variance in the first two components: {} -> {}, {}",
        frames.num_rows(),
        shares.join(", "),
        request.out.display(),
        csv_path.display()
    ))
}

/// Writes `OUT.csv` beside the figure `out`: `frame`, then a column per name, one row per frame
/// (NaN where a column is short); returns its path.
fn write_columns(out: &std::path::Path, names: &[String], columns: &[Vec<f32>], frames: usize) -> Result<PathBuf> {
    let mut csv = std::iter::once("frame".to_string()).chain(names.iter().cloned()).collect::<Vec<_>>().join(",");
    csv.push('\n');
    for t in 0..frames {
        csv.push_str(&t.to_string());
        columns.iter().for_each(|c| csv.push_str(&format!(",{}", c.get(t).copied().unwrap_or(f32::NAN))));
        csv.push('\n');
    }
    let path = out.with_extension("csv");
    write_atomic(&path, csv.as_bytes())?;
    Ok(path)
}

/// The first two principal components of `rows` (`dim` wide), named.
fn path_of(name: &str, rows: &[f32], dim: usize) -> TokenPath {
    let (scores, mut shares) = principal_components(rows, dim, 2);
    let k = shares.len().max(1);
    shares.resize(2, 0.0);
    let points = scores.chunks(k).map(|s| [s[0], s.get(1).copied().unwrap_or(0.0)]).collect();
    TokenPath { name: name.to_string(), points, shares: [shares[0], shares[1]] }
}

/// The episode, its workspace tokens and slot probabilities (from the dataset, or encoded anew
/// with the request's encoder), and its name for messages.
fn episode_workspace(request: &WorkspaceFigureRequest) -> Result<(RecordBatch, Workspace, String)> {
    let (_, frames) = read_episode(&request.dir, request.episode)?;
    let what = format!("{} episode {}", request.dir.display(), request.episode);
    let workspace = match &request.encoder {
        Some(run) => encoded_workspace(run, &frames, &what)?,
        None => recorded_workspace(&frames)?.ok_or_else(|| Error::Config(format!("{what}: no workspace.token column; give the encoder run with --encoder")))?,
    };
    Ok((frames, workspace, what))
}

/// The episode's true event onsets and post-processed events.
fn marks(frames: &RecordBatch) -> Result<EpisodeMarks> {
    let onsets = match frames.column_by_name(PRIVILEGED_EVENT).and_then(|c| c.as_boolean_opt().cloned()) {
        Some(truth) => (0..truth.len()).filter(|&t| truth.value(t) && (t == 0 || !truth.value(t - 1))).map(|t| t as i64).collect(),
        None => Vec::new(),
    };
    let events = match frames.column_by_name(EVENT_INDEX) {
        Some(c) => (0..c.len()).filter(|&t| c.is_valid(t)).map(|t| t as i64).collect(),
        None => Vec::new(),
    };
    Ok(EpisodeMarks { frames: frames.num_rows(), onsets, events })
}
