//! Deployment latency, measured the paper's way (table "latency"): the mean wall time to run the
//! policy across the previous action chunk and replan the next one, one environment at a time.
//!
//! A chunk's time is the perception of the steps it covered (a baseline's backbone on each frame;
//! Keyframe's in-loop VLM question on its labeler's sampled frames; Wksp's backbone and encoder)
//! plus the replan (the condition, the pooled frames, DDIM sampling). What a robot's hardware
//! does is not timed: the camera's rendering and the physics. The first chunk, which follows no
//! chunk, is left out of the mean.
//!
//! A [`LatencyVariant`] is a row of the paper's table: `batch` observes the frames seen during
//! the previous chunk in one call at the replan (one backbone batch, one encoder call, the VLM's
//! questions in flight at once) instead of each at its step; without `kv_cache` the Wksp
//! encoder re-encodes the whole history at each call instead of extending its KV cache.
//!
//! The in-loop labeler that the Keyframe memory reads stays the policy's. For a policy on oracle
//! labels (so that the rollout is the one it was trained for), the VLM's cost is measured by
//! asking a VLM beside it ([`measure_latency`]'s `vlm`): the task's event prompt with the
//! frame, through the `openai` client, every reply awaited, its answer not used; that time is
//! the row's `vlm_ms`. A policy on VLM labels asks its own VLM in the loop ([`InLoopVlm`]):
//! then that time is part of `perception_ms`, and no questions are asked beside it.
//!
//! # Output
//! [`LatencyMeasurement`]: the row's name, the chunks timed, the mean chunk time and its parts
//! (perception, side VLM questions, replan), in ms.

use std::time::Instant;

use serde::{Deserialize, Serialize};

use super::memory::InLoopVlm;
use super::session::{CapturedSensors, Controller, Sensors};
use crate::core::error::{Error, Result};
use crate::tasks::{Task, episode_seed};
use crate::vision::RgbImage;

/// How a deployment feeds its perception: a row of the latency table.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct LatencyVariant {
    /// Observe the chunk's frames in one call at the replan (else each at its step).
    pub batch: bool,
    /// Extend the Wksp encoder's KV cache (else re-encode the history at each call).
    pub kv_cache: bool,
}

impl LatencyVariant {
    /// Each step on its own, with the encoder's cache: what `wksp eval` and `wksp serve` run.
    pub const STEPWISE: Self = Self { batch: false, kv_cache: true };

    /// The table's rows for a method: baselines without memory have one; Keyframe adds its
    /// batched VLM questions; Wksp is measured without the cache (stepwise and batched), then
    /// with it (stepwise, what `wksp eval` runs, and batched).
    pub fn for_method(method: &str) -> Vec<Self> {
        let (stepwise, batched) = (Self::STEPWISE, Self { batch: true, kv_cache: true });
        match method {
            "wksp" => vec![Self { batch: false, kv_cache: false }, Self { batch: true, kv_cache: false }, stepwise, batched],
            "keyframe" => vec![stepwise, batched],
            _ => vec![stepwise],
        }
    }

    /// The row's name, as the paper writes it: `keyframe+batch`, `wksp`, `wksp+batch`,
    /// `wksp+batch+kv` (the cache only matters to Wksp, which alone is named with it).
    pub fn label(&self, method: &str) -> String {
        let batch = if self.batch { "+batch" } else { "" };
        let kv = if method == "wksp" && self.kv_cache { "+kv" } else { "" };
        format!("{method}{batch}{kv}")
    }
}

/// One (method, variant) measurement.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LatencyMeasurement {
    /// The row's name ([`LatencyVariant::label`]).
    pub variant: String,
    /// Chunks timed (the first of each episode left out).
    pub chunks: usize,
    /// Mean time per chunk, ms: perception of the previous chunk's steps plus the replan.
    pub mean_ms: f64,
    /// Of which the backbone, encoder and Keyframe rule.
    pub perception_ms: f64,
    /// Of which the VLM questions asked beside a policy on oracle labels.
    pub vlm_ms: f64,
    /// Those questions, in the timed chunks.
    pub questions: usize,
    /// Of which the replan.
    pub replan_ms: f64,
}

/// Rolls out `controller`'s policy on `task` for the episodes `episodes` of an evaluation seeded
/// with `seed`, one environment at a time, timing each chunk as the module docs say. `vlm`: the
/// VLM asked beside a Keyframe policy on oracle labels (None: no such time, for methods
/// without one or tasks without frames). The controller must match the variant: made
/// [`Controller::without_encoder_cache`] exactly when `variant.kv_cache` is false.
pub fn measure_latency(
    task: &dyn Task,
    controller: &Controller,
    variant: LatencyVariant,
    vlm: Option<&InLoopVlm>,
    seed: u64,
    episodes: std::ops::Range<i64>,
) -> Result<LatencyMeasurement> {
    let method = controller.policy.run.conditioning.method.name();
    if controller.uses_encoder_cache() != variant.kv_cache {
        return Err(Error::Internal(format!(
            "latency: a controller with the encoder cache {} for the row {}",
            controller.uses_encoder_cache(),
            variant.label(method)
        )));
    }
    // The VLM's camera is captured too where Keyframe asks it (before the timed work: the
    // camera's rendering is hardware's).
    let mut cameras = controller.cameras();
    if let Some(q) = vlm.filter(|_| controller.needs_event())
        && !cameras.contains(&q.camera)
    {
        cameras.push(q.camera.clone());
    }
    let ms = |since: Instant| since.elapsed().as_secs_f64() * 1e3;
    let (mut perception, mut asked, mut replanning, mut chunks, mut questions) = (0.0, 0.0, 0.0, 0usize, 0usize);
    for episode in episodes {
        let mut env = task.env(episode_seed(seed, episode));
        let mut session = controller.session(seed, episode)?;
        // This chunk's steps not yet observed (batch) and frames the VLM is asked about.
        let mut pending: Vec<(CapturedSensors, Vec<f32>)> = Vec::new();
        let (mut chunk_perception, mut chunk_vlm, mut chunk_questions) = (0.0, 0.0, 0usize);
        while !env.done() {
            let t = env.t();
            let question = vlm.filter(|_| controller.needs_event() && t.is_multiple_of(controller.event_every()));
            let captured = CapturedSensors::capture(env.as_ref(), &cameras);
            if let Some(q) = question
                && captured.frame(&q.camera).is_none()
            {
                return Err(Error::Config(format!("latency: task {} has no camera {} for the VLM", task.name(), q.camera)));
            }
            let raw = env.observation();
            if variant.batch {
                // Observed, and asked about, at the replan.
                pending.push((captured, raw));
            } else {
                let started = Instant::now();
                controller.observe(&mut session, &captured, t, &raw)?;
                chunk_perception += ms(started);
                if let Some((q, frame)) = question.and_then(|q| captured.frame(&q.camera).map(|f| (q, f))) {
                    let started = Instant::now();
                    q.ask_all(&[(t, frame)], false)?;
                    chunk_vlm += ms(started);
                    chunk_questions += 1;
                }
            }
            if session.needs_replan() {
                if variant.batch {
                    let t0 = t + 1 - pending.len();
                    let started = Instant::now();
                    let sensors: Vec<&dyn Sensors> = pending.iter().map(|(c, _)| c as &dyn Sensors).collect();
                    let raws: Vec<&[f32]> = pending.iter().map(|(_, r)| r.as_slice()).collect();
                    controller.observe_chunk(&mut session, &sensors, t0, &raws)?;
                    chunk_perception += ms(started);
                    if let Some(q) = vlm.filter(|_| controller.needs_event()) {
                        let frames: Vec<(usize, RgbImage)> = pending
                            .iter()
                            .enumerate()
                            .filter(|(i, _)| (t0 + i).is_multiple_of(controller.event_every()))
                            .filter_map(|(i, (c, _))| c.frame(&q.camera).map(|f| (t0 + i, f)))
                            .collect();
                        if !frames.is_empty() {
                            let started = Instant::now();
                            q.ask_all(&frames, true)?;
                            chunk_vlm += ms(started);
                            chunk_questions += frames.len();
                        }
                    }
                    pending.clear();
                }
                let started = Instant::now();
                controller.replan(&mut [&mut session])?;
                let replan = ms(started);
                if session.replans() > 1 {
                    perception += chunk_perception;
                    asked += chunk_vlm;
                    replanning += replan;
                    chunks += 1;
                    questions += chunk_questions;
                }
                (chunk_perception, chunk_vlm, chunk_questions) = (0.0, 0.0, 0);
            }
            let action = session.next_action()?;
            env.step(&action);
        }
    }
    if chunks == 0 {
        return Err(Error::Config(format!(
            "latency: no chunk to time on {}: its rollouts end within their first action chunk ({} steps)",
            task.name(),
            controller.policy.run.training.policy.action_horizon
        )));
    }
    let n = chunks as f64;
    Ok(LatencyMeasurement {
        variant: variant.label(method),
        chunks,
        mean_ms: (perception + asked + replanning) / n,
        perception_ms: perception / n,
        vlm_ms: asked / n,
        questions,
        replan_ms: replanning / n,
    })
}
