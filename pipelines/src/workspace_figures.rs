//! `wksp plot decoder`, `wksp plot tokens` and `wksp plot attention`: what a workspace model
//! does over an episode (the paper's figures "decoder_firing", "generalization", right, and
//! "jitter_attn_big", right).
//!
//! - Decoder firing: each decoder slot's existence probability per step, with the true event
//!   onsets (`privileged.event` turning true) and the post-processed events (`event.index`)
//!   marked.
//! - Token smoothness: the episode's workspace tokens on their first two principal components,
//!   step by step, beside the same for each frame's mean patch token (what a baseline without a
//!   pooler observes of the camera) and, with `--policy`, a baseline policy's pooled view of
//!   each frame (what its attention pooler, trained with it, makes of the patch tokens), the
//!   events marked on each.
//!
//! - Attention over time: how the encoder's workspace tokens attend to the steps around the
//!   salient step s (the first post-processed event, `event.index`), over several episodes:
//!   per layer, the attention of step t's slot token on step k (its three tokens summed, mean
//!   over heads), divided by the mean attention at the same distance t - k over the episode (the
//!   paper: "relative to the average score at a given offset from the current timestep"), then
//!   averaged over the queries t >= s + window that see the whole window, and over episodes,
//!   at each key offset k - s in -window..=window. Above 1: the encoder looks there more than
//!   at other steps as far back. The true event's share of episodes at each offset is drawn
//!   shaded (the paper's grey segments).
//!
//! # Schema in
//! One episode of a dataset with `workspace.token` (an encoded dataset, a recorded rollout, which
//! also holds `workspace.slot_probability`), or of any dataset the encoder run `--encoder` reads
//! (the episode is then encoded anew, as `wksp encode` with seed 0 encodes it).
//!
//! # Out
//! The PNG, and its numbers beside it as CSV (`OUT.csv`): `frame`, then per slot `slot_{k}`
//! (decoder), or `token_pc1`, `token_pc2` and, where the dataset has patch tokens,
//! `camera_pc1`, `camera_pc2`, with `--policy` `pooled_pc1`, `pooled_pc2` (tokens); for attention `offset`, per layer `layer_{l}` (the
//! relative attention) and `layer_{l}_raw` (the mean attention itself), `event_share`.

use std::path::PathBuf;

use arrow::array::{Array, AsArray, RecordBatch};
use wksp_operators::core::schema::{EVENT_INDEX, PRIVILEGED_EVENT};
use wksp_operators::dataset::writer::write_atomic;
use wksp_operators::stages::tokenize::{TOKENS_PREFIX, tensor_rows};
use wksp_operators::vision::patch::mean_token;
use wksp_operators::{Error, Result};

use crate::inspect::read_episode;
use crate::plot::{EpisodeMarks, TokenPath, attention_offsets, slot_firing, token_paths};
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
    /// Tokens only: a baseline policy run whose image pooler's view of each frame is drawn
    /// beside them, for contrast.
    pub policy: Option<PathBuf>,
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
    let csv_path = write_columns(&request.out, ("frame", &frame_numbers(&frames)), &names, &series)?;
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
    if let Some(run) = &request.policy {
        let policy = wksp_operators::learn::policy::train::TrainedPolicy::load(run)?;
        let (pooled, width) = policy.pooled_observations(&frames).map_err(|e| Error::Config(format!("--policy {}: {e}", run.display())))?;
        paths.push(path_of(&format!("{} (its pooled camera)", policy.run.conditioning.method.name()), &pooled, width));
    }
    let marks = marks(&frames)?;
    token_paths(&format!("{what}: first two principal components over the episode"), &paths, &marks, &request.out)?;
    let mut kinds = vec!["token"];
    kinds.extend(frames.column_by_name(&camera).map(|_| "camera"));
    kinds.extend(request.policy.as_ref().map(|_| "pooled"));
    let names: Vec<String> = kinds.iter().flat_map(|p| [format!("{p}_pc1"), format!("{p}_pc2")]).collect();
    let columns: Vec<Vec<f32>> = paths.iter().flat_map(|p| [0, 1].map(|i| p.points.iter().map(|q| q[i]).collect())).collect();
    let csv_path = write_columns(&request.out, ("frame", &frame_numbers(&frames)), &names, &columns)?;
    let shares: Vec<String> = paths.iter().map(|p| format!("{} {:.0}%", p.name, 100.0 * (p.shares[0] + p.shares[1]))).collect();
    Ok(format!(
        "{what}: {} frames, variance in the first two components: {} -> {}, {}",
        frames.num_rows(),
        shares.join(", "),
        request.out.display(),
        csv_path.display()
    ))
}

/// Writes `OUT.csv` beside the figure `out`: the index column (its name, then a row per value),
/// then a column per name (NaN where a column is short); returns its path.
fn write_columns(out: &std::path::Path, index: (&str, &[i64]), names: &[String], columns: &[Vec<f32>]) -> Result<PathBuf> {
    let (index_name, rows) = index;
    let mut csv = std::iter::once(index_name.to_string()).chain(names.iter().cloned()).collect::<Vec<_>>().join(",");
    csv.push('\n');
    for (t, row) in rows.iter().enumerate() {
        csv.push_str(&row.to_string());
        columns.iter().for_each(|c| csv.push_str(&format!(",{}", c.get(t).copied().unwrap_or(f32::NAN))));
        csv.push('\n');
    }
    let path = out.with_extension("csv");
    write_atomic(&path, csv.as_bytes())?;
    Ok(path)
}

/// Row numbers 0..T of an episode's frames, the CSVs' index.
fn frame_numbers(frames: &RecordBatch) -> Vec<i64> {
    (0..frames.num_rows() as i64).collect()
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

/// `wksp plot attention`: the encoder's attention around the salient step over episodes.
#[derive(Debug, Clone)]
pub struct AttentionRequest {
    /// A dataset with the encoder's observation columns, `event.index` and `privileged.event`
    /// (the salient sets, or the encoded demos).
    pub dir: PathBuf,
    /// The encoder run.
    pub encoder: PathBuf,
    /// Episodes to average over (the first ones with a salient step and a query past the window).
    pub episodes: usize,
    /// Steps each side of the salient step.
    pub window: usize,
    /// The PNG to write (its CSV goes beside it).
    pub out: PathBuf,
}

/// The relative attention profile (module docs); returns a line saying what was drawn.
pub fn encoder_attention(request: &AttentionRequest) -> Result<String> {
    use wksp_operators::dataset::Dataset;
    use wksp_operators::learn::encoder::{EncoderTrainingConfig, WorkspaceModel, observations};
    let what = request.dir.display().to_string();
    let training: EncoderTrainingConfig = wksp_operators::learn::run_dir::read_json(&request.encoder.join("config.json"))?;
    let model = WorkspaceModel::load(&request.encoder)?;
    let w = request.window as i64;
    let offsets = 2 * request.window + 1;
    // Per layer and offset: sums of relative and raw attention, and their count; the event's count.
    let (mut relative, mut raw, mut counts, mut event) = (Vec::<Vec<f64>>::new(), Vec::<Vec<f64>>::new(), vec![0usize; offsets], vec![0usize; offsets]);
    let mut used = 0;
    let dataset = Dataset::open(&request.dir)?;
    if dataset.schema().field_with_name(EVENT_INDEX).is_err() {
        return Err(Error::Config(format!(
            "{what}: no {EVENT_INDEX} column to find the salient step in (the salient sets or encoded demos have it; run `wksp events` first)"
        )));
    }
    for frames in dataset.read_episodes() {
        if used == request.episodes {
            break;
        }
        let frames = frames?;
        let Some(s) = frames.column_by_name(EVENT_INDEX).and_then(|c| (0..c.len()).find(|&t| c.is_valid(t))) else { continue };
        let t_len = frames.num_rows();
        let s = s as i64;
        if s - w < 0 || s + w >= t_len as i64 {
            continue;
        }
        let episode = observations(&frames, &training.input)?;
        let layers = model.step_attention(&episode, training.proprio_dims, 0)?;
        relative.resize(layers.len(), vec![0.0; offsets]);
        raw.resize(layers.len(), vec![0.0; offsets]);
        for (l, a) in layers.iter().enumerate() {
            let at = |t: usize, k: usize| f64::from(a[t * t_len + k]);
            // The mean attention at each distance back from the query, over the episode.
            let by_distance: Vec<f64> = (0..t_len).map(|d| (d..t_len).map(|t| at(t, t - d)).sum::<f64>() / (t_len - d) as f64).collect();
            for (i, delta) in (-w..=w).enumerate() {
                let k = (s + delta) as usize;
                for t in (s + w) as usize..t_len {
                    relative[l][i] += at(t, k) / by_distance[t - k].max(f64::MIN_POSITIVE);
                    raw[l][i] += at(t, k);
                    if l == 0 {
                        counts[i] += 1;
                    }
                }
            }
        }
        if let Some(truth) = frames.column_by_name(PRIVILEGED_EVENT).and_then(|c| c.as_boolean_opt().cloned()) {
            for (i, delta) in (-w..=w).enumerate() {
                let k = (s + delta) as usize;
                event[i] += usize::from(truth.is_valid(k) && truth.value(k));
            }
        }
        used += 1;
    }
    if used == 0 {
        return Err(Error::Config(format!(
            "{what}: no episode has a salient step (event.index) with {} steps of window each side; try a smaller --window",
            request.window
        )));
    }
    let mean = |sums: &[f64]| -> Vec<f32> { sums.iter().zip(&counts).map(|(v, &n)| (v / n.max(1) as f64) as f32).collect() };
    let profiles: Vec<Vec<f32>> = relative.iter().map(|r| mean(r)).collect();
    let raws: Vec<Vec<f32>> = raw.iter().map(|r| mean(r)).collect();
    let share: Vec<f32> = event.iter().map(|&n| n as f32 / used as f32).collect();
    let offsets_axis: Vec<i64> = (-w..=w).collect();
    let title = format!("{what}: encoder attention around the salient step ({used} episodes)");
    attention_offsets(&title, &offsets_axis, &profiles, &share, &request.out)?;
    let (mut names, mut columns) = (Vec::new(), Vec::new());
    for (l, (p, r)) in profiles.iter().zip(&raws).enumerate() {
        names.extend([format!("layer_{l}"), format!("layer_{l}_raw")]);
        columns.extend([p.clone(), r.clone()]);
    }
    names.push("event_share".into());
    columns.push(share);
    let csv_path = write_columns(&request.out, ("offset", &offsets_axis), &names, &columns)?;
    let peak = profiles.last().and_then(|p| p.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1)).map(|(i, v)| (offsets_axis[i], *v)));
    Ok(format!(
        "{what}: {} layers over {used} episodes, last layer's peak {} -> {}, {}",
        profiles.len(),
        peak.map_or_else(|| "-".to_string(), |(d, v)| format!("{v:.2}x at offset {d}")),
        request.out.display(),
        csv_path.display()
    ))
}
