//! The point stage (paper section 3.2, appendix C): after events are post-processed, a
//! pointing model names where the event-point prompt's object is on every event frame, and
//! where the transient-point prompt's object is every `tracking_interval` frames. Pointing
//! after post-processing pays for points only where the salient sets use them.
//!
//! # Schema
//! In: `episode_index`, `frame_index`, `event.index` (Int32, non-null on event frames); the
//! pointer's own inputs: the oracle reads `privileged.point.event` / `privileged.point.transient`
//! (normalized `[x, y]`, NaN when not in view) and the image column's shape; the `openai`
//! pointer reads the image column.
//! Out: the input plus `label.point.event` and `label.point.transient`
//! (`List<FixedSizeList<Float32, 2>>`, normalized, x right, y down): the points on frames that
//! were asked (an empty list: nothing found, or a dropped answer), null on the others.
//!
//! # Oracle noise
//! Each point is jittered by a normal of `jitter_px` pixels per axis and dropped with
//! probability `drop_rate`, drawn from (seed, episode, frame, prompt) alone.
//!
//! # State
//! Stateless: which frames are asked depends on the frame's own columns.

use std::sync::Arc;

use arrow::array::{Array, AsArray, RecordBatch};
use arrow::datatypes::{DataType, Field, Int32Type, SchemaRef};
use serde::{Deserialize, Serialize};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::mix;
use crate::core::batch;
use crate::core::error::{Error, Location, Result};
use crate::core::op::{BatchOp, Stage};
use crate::core::schema::{
    self, EPISODE_INDEX, EVENT_INDEX, FRAME_INDEX, IMAGE_GLOBAL, LABEL_POINT_EVENT, LABEL_POINT_TRANSIENT, PRIVILEGED_POINT_EVENT, PRIVILEGED_POINT_TRANSIENT,
};
use crate::models::seeded_init::standard_normal;

/// Which of the task's two point prompts a request asks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PointPrompt {
    /// The event-point prompt, on event frames.
    Event,
    /// The transient-point prompt, on tracked frames.
    Transient,
}

/// One point request: a frame and a prompt, with what each pointer may read.
#[derive(Debug, Clone)]
pub struct PointRequest<'a> {
    /// Episode of the frame.
    pub episode: i64,
    /// Frame index.
    pub frame: i64,
    /// The prompt.
    pub prompt: PointPrompt,
    /// The true point where the dataset has it (privileged columns).
    pub truth: Option<[f32; 2]>,
    /// The encoded frame where the pointer reads images.
    pub image: Option<&'a [u8]>,
}

/// A pointing model: answers a batch of requests with normalized points, in request order.
pub trait Pointer: Send {
    /// Points for each request (empty: nothing found).
    fn point(&mut self, requests: &[PointRequest<'_>]) -> Result<Vec<Vec<[f32; 2]>>>;
}

/// The oracle pointer's noise.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OraclePointerConfig {
    /// Standard deviation of the jitter, pixels per axis.
    pub jitter_px: f64,
    /// Probability that an answer is dropped (no point).
    pub drop_rate: f64,
    /// Seed of the noise.
    pub seed: u64,
}

impl Default for OraclePointerConfig {
    fn default() -> Self {
        Self { jitter_px: 0.0, drop_rate: 0.0, seed: 0 }
    }
}

/// The oracle pointer: the true point, jittered, sometimes dropped; see the module docs.
pub struct OraclePointer {
    config: OraclePointerConfig,
    /// `[width, height]` of the frames, to turn pixels into normalized units.
    size: [f64; 2],
}

impl OraclePointer {
    /// The noisy answer to one request.
    pub fn answer(&self, request: &PointRequest<'_>) -> Vec<[f32; 2]> {
        let Some(truth) = request.truth.filter(|t| t.iter().all(|v| v.is_finite())) else { return Vec::new() };
        let salt = match request.prompt {
            PointPrompt::Event => 0x0e,
            PointPrompt::Transient => 0x7a,
        };
        let mut rng = ChaCha8Rng::seed_from_u64(mix(mix(self.config.seed, salt, request.episode as u64), request.frame as u64, 0));
        if rng.random::<f64>() < self.config.drop_rate {
            return Vec::new();
        }
        let mut jitter = |axis: usize| (f64::from(truth[axis]) + self.config.jitter_px * standard_normal(&mut rng) / self.size[axis]).clamp(0.0, 1.0) as f32;
        let x = jitter(0);
        vec![[x, jitter(1)]]
    }
}

impl Pointer for OraclePointer {
    fn point(&mut self, requests: &[PointRequest<'_>]) -> Result<Vec<Vec<[f32; 2]>>> {
        Ok(requests.iter().map(|r| self.answer(r)).collect())
    }
}

/// Pointers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case")]
#[allow(clippy::large_enum_variant)] // a config, built once per run: boxing would only cost readability
pub enum PointerConfig {
    /// True points from privileged state, with jitter and drops.
    Oracle(OraclePointerConfig),
    /// A pointing VLM behind an OpenAI-compatible server.
    #[serde(rename = "openai")]
    OpenAi(super::openai::OpenAiPointerConfig),
}

impl Default for PointerConfig {
    fn default() -> Self {
        Self::Oracle(OraclePointerConfig::default())
    }
}

/// Point-stage parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PointConfig {
    /// The pointing model.
    pub pointer: PointerConfig,
    /// Ask the transient prompt every this many frames (0: never); the paper's tracking
    /// interval (2 for CubeDrop, BalanceBar and DrawerRecall).
    pub tracking_interval: i64,
    /// The image column the points refer to.
    pub camera: String,
}

impl Default for PointConfig {
    fn default() -> Self {
        Self { pointer: PointerConfig::default(), tracking_interval: 2, camera: IMAGE_GLOBAL.to_string() }
    }
}

impl PointConfig {
    fn make_pointer(&self, input: &SchemaRef, worker: usize) -> Result<Box<dyn Pointer>> {
        let stage = "point";
        match &self.pointer {
            PointerConfig::Oracle(c) => {
                if !((0.0..=1.0).contains(&c.drop_rate) && c.jitter_px.is_finite() && c.jitter_px >= 0.0) {
                    return Err(Error::Config(format!(
                        "oracle pointer: drop_rate must be in [0, 1] and jitter_px >= 0, got {} and {}",
                        c.drop_rate, c.jitter_px
                    )));
                }
                for column in [PRIVILEGED_POINT_EVENT, PRIVILEGED_POINT_TRANSIENT] {
                    schema::require(input, column, stage, "normalized [x, y] (FixedSizeList<Float32, 2>) for the oracle pointer", |t| {
                        schema::types_compatible(&schema::f32_vector(2), t)
                    })?;
                }
                let size = self.image_size(input)?;
                Ok(Box::new(OraclePointer { config: c.clone(), size: [size[1] as f64, size[0] as f64] }))
            }
            PointerConfig::OpenAi(c) => {
                self.image_size(input)?;
                Ok(Box::new(super::openai::OpenAiPointer::new(c, worker)?))
            }
        }
    }

    fn image_size(&self, input: &SchemaRef) -> Result<[usize; 3]> {
        schema::require(input, &self.camera, "point", "an image column (struct<bytes, path>)", |t| schema::types_compatible(&schema::image_type(), t))?;
        let field = input.field_with_name(&self.camera).map_err(|_| Error::Internal("required column vanished".into()))?;
        schema::image_shape(field)
            .ok_or_else(|| Error::schema(Location::default().column(&self.camera), "no image shape in the field metadata (wksp.image_shape)"))
    }
}

impl Stage for PointConfig {
    fn name(&self) -> &'static str {
        "point"
    }
    fn config_json(&self) -> Result<serde_json::Value> {
        let pointer = match &self.pointer {
            PointerConfig::Oracle(c) => serde_json::json!({ "kind": "oracle", "oracle": c }),
            PointerConfig::OpenAi(c) => {
                serde_json::json!({ "kind": "openai", "client": c.client.provenance(), "prompts": c.prompts, "format": c.format, "template": c.template })
            }
        };
        Ok(serde_json::json!({ "pointer": pointer, "tracking_interval": self.tracking_interval, "camera": self.camera }))
    }
    fn plan(&self, input: &SchemaRef) -> Result<SchemaRef> {
        let output = self.checked(input)?;
        // The pointer's own checks (rates, columns, its client's config); building one sends nothing.
        self.make_pointer(input, 0)?;
        Ok(output)
    }
    fn build(&self, input: &SchemaRef) -> Result<Box<dyn BatchOp>> {
        self.build_on_worker(input, 0, 1)
    }
    fn build_on_worker(&self, input: &SchemaRef, worker: usize, _peers: usize) -> Result<Box<dyn BatchOp>> {
        let output = self.checked(input)?;
        let pointer = self.make_pointer(input, worker)?;
        Ok(Box::new(Points { config: self.clone(), pointer, output }))
    }
}

impl PointConfig {
    /// Checks the config and the stage's own input columns: the output schema.
    fn checked(&self, input: &SchemaRef) -> Result<SchemaRef> {
        if self.tracking_interval < 0 {
            return Err(Error::Config("point: tracking_interval must be >= 0".into()));
        }
        let stage = "point";
        schema::require(input, EPISODE_INDEX, stage, "Int64", |t| t == &DataType::Int64)?;
        schema::require(input, FRAME_INDEX, stage, "Int64", |t| t == &DataType::Int64)?;
        schema::require(input, EVENT_INDEX, stage, "Int32 event ordinals (run `wksp events` first)", |t| t == &DataType::Int32)?;
        schema::with_appended(
            input,
            vec![Field::new(LABEL_POINT_EVENT, schema::points_type(), true), Field::new(LABEL_POINT_TRANSIENT, schema::points_type(), true)],
            stage,
        )
    }
}

/// The point stage's core; see the module docs.
pub struct Points {
    config: PointConfig,
    pointer: Box<dyn Pointer>,
    output: SchemaRef,
}

impl BatchOp for Points {
    fn name(&self) -> &'static str {
        "Points"
    }
    fn output_schema(&self) -> SchemaRef {
        self.output.clone()
    }
    fn process(&mut self, frames: RecordBatch) -> Result<Vec<RecordBatch>> {
        let episodes = batch::i64_column(&frames, EPISODE_INDEX)?;
        let indices = batch::i64_column(&frames, FRAME_INDEX)?;
        let events = frames
            .column_by_name(EVENT_INDEX)
            .and_then(|c| c.as_primitive_opt::<Int32Type>())
            .ok_or_else(|| Error::Internal("validated event.index vanished".into()))?;
        let truth = |name: &str| -> Option<Vec<f32>> { batch::f32_vector_rows(&frames, name).ok().map(|(v, _)| v) };
        let (truth_event, truth_transient) = (truth(PRIVILEGED_POINT_EVENT), truth(PRIVILEGED_POINT_TRANSIENT));
        let images = batch::png_rows(&frames, &self.config.camera)?;
        let mut requests = Vec::new();
        for r in 0..frames.num_rows() {
            let (episode, frame) = (episodes.value(r), indices.value(r));
            let interval = self.config.tracking_interval;
            let asked =
                [(PointPrompt::Event, events.is_valid(r), &truth_event), (PointPrompt::Transient, interval > 0 && frame % interval == 0, &truth_transient)];
            for (prompt, ask, truth) in asked {
                if ask {
                    let image = images[r];
                    let truth = truth.as_ref().map(|t| [t[2 * r], t[2 * r + 1]]);
                    requests.push((r, PointRequest { episode, frame, prompt, truth, image }));
                }
            }
        }
        let (rows, asked): (Vec<usize>, Vec<PointRequest<'_>>) = requests.into_iter().unzip();
        let answers = self.pointer.point(&asked)?;
        if answers.len() != asked.len() {
            return Err(Error::Internal(format!("pointer answered {} of {} requests", answers.len(), asked.len())));
        }
        let (mut event_points, mut transient_points) = (vec![None; frames.num_rows()], vec![None; frames.num_rows()]);
        for ((r, request), points) in rows.into_iter().zip(&asked).zip(answers) {
            match request.prompt {
                PointPrompt::Event => event_points[r] = Some(points),
                PointPrompt::Transient => transient_points[r] = Some(points),
            }
        }
        let mut columns = frames.columns().to_vec();
        columns.push(Arc::new(batch::points_array(&event_points)));
        columns.push(Arc::new(batch::points_array(&transient_points)));
        Ok(vec![RecordBatch::try_new(self.output.clone(), columns)?])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn oracle_jitter_has_the_configured_spread_and_drops_at_the_rate() {
        let pointer = OraclePointer { config: OraclePointerConfig { jitter_px: 2.0, drop_rate: 0.25, seed: 3 }, size: [64.0, 32.0] };
        let (mut dropped, mut dx, mut dy, n) = (0, Vec::new(), Vec::new(), 20_000);
        for f in 0..n {
            let request = PointRequest { episode: 1, frame: f, prompt: PointPrompt::Event, truth: Some([0.5, 0.5]), image: None };
            match pointer.answer(&request).as_slice() {
                [] => dropped += 1,
                [p] => {
                    dx.push((f64::from(p[0]) - 0.5) * 64.0);
                    dy.push((f64::from(p[1]) - 0.5) * 32.0);
                }
                other => panic!("{other:?}"),
            }
        }
        let std = |v: &[f64]| (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt();
        assert!((dropped as f64 / n as f64 - 0.25).abs() < 0.01, "{dropped}");
        assert!((std(&dx) - 2.0).abs() < 0.05 && (std(&dy) - 2.0).abs() < 0.05, "{} {}", std(&dx), std(&dy));
        let hidden = PointRequest { episode: 1, frame: 0, prompt: PointPrompt::Event, truth: Some([f32::NAN, f32::NAN]), image: None };
        assert!(pointer.answer(&hidden).is_empty());
        let exact = OraclePointer { config: OraclePointerConfig::default(), size: [64.0, 64.0] };
        assert_eq!(exact.answer(&PointRequest { truth: Some([0.25, 0.75]), ..hidden }), vec![[0.25, 0.75]]);
    }
}
