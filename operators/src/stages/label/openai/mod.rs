//! The `openai` labeler: a VLM behind any OpenAI-compatible chat-completions server answers the
//! event question (paper appendix C, Fig. "Prompt templates") on sampled frames, and a pointing
//! VLM (a separate endpoint and model) answers the point prompts for the point stage.
//!
//! # Schema (event labeler)
//! In: `episode_index`, `frame_index`, an image column (PNG in struct<bytes, path>).
//! Out: the input plus `label.event` (Boolean): the answer on sampled frames
//! (`frame_index % sample_rate == 0`), null on the others and where the reply said neither yes
//! nor no (a warning names the frame; the raw reply stays in the cache).
//!
//! # State
//! Stateless; each batch's sampled frames are sent together, `max_in_flight` at a time.

pub mod cache;
pub mod client;
pub mod mock;
pub mod parse;

use std::sync::Arc;

use arrow::array::{BooleanArray, RecordBatch};
use arrow::datatypes::{DataType, Field, SchemaRef};
use serde::{Deserialize, Serialize};

use super::point::{PointPrompt, PointRequest, Pointer};
use crate::core::batch;
use crate::core::error::{Error, Location, Result};
use crate::core::op::{BatchOp, Stage};
use crate::core::schema::{self, EPISODE_INDEX, FRAME_INDEX, IMAGE_GLOBAL, LABEL_EVENT};
pub use client::{ChatRequest, ClientConfig, VlmClient};
pub use parse::{PointFormat, parse_points, parse_yes_no};

/// The task's prompts (paper appendix C): either a built-in task's (`task`) or written out.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PromptsConfig {
    /// A built-in task whose prompts to use (`cube-drop`, `drawer-recall`, `balance-bar`,
    /// `half-and-half`); fields set below override its texts.
    pub task: String,
    /// `{task_description}`.
    pub task_description: String,
    /// `{event_prompt}`: the yes/no question.
    pub event: String,
    /// What to point at on event frames.
    pub event_point: String,
    /// What to point at on tracked frames.
    pub transient_point: String,
}

impl PromptsConfig {
    /// The prompts with the built-in task's texts filled in; an error names a missing one.
    pub fn resolve(&self, what: &str) -> Result<Self> {
        let mut out = self.clone();
        if !self.task.is_empty() {
            let p = crate::tasks::builtin_prompts(&self.task).ok_or_else(|| {
                Error::Config(format!("{what}: no built-in prompts for task '{}' (cube-drop, drawer-recall, balance-bar, half-and-half)", self.task))
            })?;
            for (field, text) in [
                (&mut out.task_description, p.task),
                (&mut out.event, p.event),
                (&mut out.event_point, p.event_point),
                (&mut out.transient_point, p.transient_point),
            ] {
                if field.is_empty() {
                    *field = text.to_string();
                }
            }
        }
        Ok(out)
    }

    /// The event prompt of frame `frame` (the paper's template; a question mark ends the
    /// question instead of the template's period).
    pub fn event_prompt(&self, frame: i64) -> String {
        let question = self.event.trim();
        let stop = if question.ends_with(['?', '.', '!']) { "" } else { "." };
        format!(
            "This is frame {frame} from a robot demonstration of the task {}. {question}{stop} Look ONLY at this single frame. Answer with a single word: yes or no.",
            self.task_description.trim()
        )
    }
}

/// The `openai` event labeler's parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OpenAiLabelerConfig {
    /// Server, model, concurrency, retries, cache.
    pub client: ClientConfig,
    /// The prompts.
    pub prompts: PromptsConfig,
    /// Ask every `sample_rate`-th frame.
    pub sample_rate: usize,
    /// The image column shown to the model.
    pub camera: String,
}

impl Default for OpenAiLabelerConfig {
    fn default() -> Self {
        Self { client: ClientConfig::default(), prompts: PromptsConfig::default(), sample_rate: 1, camera: IMAGE_GLOBAL.to_string() }
    }
}

impl Stage for OpenAiLabelerConfig {
    fn name(&self) -> &'static str {
        "label"
    }
    fn config_json(&self) -> Result<serde_json::Value> {
        Ok(
            serde_json::json!({ "labeler": "openai", "client": self.client.provenance(), "prompts": self.prompts, "sample_rate": self.sample_rate, "camera": self.camera }),
        )
    }
    fn plan(&self, input: &SchemaRef) -> Result<SchemaRef> {
        let (_, output) = self.checked(input)?;
        // The client's config (endpoints, model, API key variable); building one sends nothing.
        VlmClient::new(&self.client, 0, "label (openai)")?;
        Ok(output)
    }
    fn build(&self, input: &SchemaRef) -> Result<Box<dyn BatchOp>> {
        self.build_on_worker(input, 0, 1)
    }
    fn build_on_worker(&self, input: &SchemaRef, worker: usize, _peers: usize) -> Result<Box<dyn BatchOp>> {
        let (prompts, output) = self.checked(input)?;
        let client = VlmClient::new(&self.client, worker, "label (openai)")?;
        Ok(Box::new(OpenAiLabeler { config: self.clone(), prompts, client, output }))
    }
}

impl OpenAiLabelerConfig {
    /// Checks the config and the input (no client is made): the resolved prompts and the
    /// output schema.
    fn checked(&self, input: &SchemaRef) -> Result<(PromptsConfig, SchemaRef)> {
        let stage = "label (openai)";
        if self.sample_rate == 0 {
            return Err(Error::Config(format!("{stage}: sample_rate must be at least 1")));
        }
        let prompts = self.prompts.resolve(stage)?;
        if prompts.event.is_empty() || prompts.task_description.is_empty() {
            return Err(Error::Config(format!("{stage}: set prompts.task to a built-in task or give prompts.task_description and prompts.event")));
        }
        schema::require(input, EPISODE_INDEX, stage, "Int64", |t| t == &DataType::Int64)?;
        schema::require(input, FRAME_INDEX, stage, "Int64", |t| t == &DataType::Int64)?;
        schema::require(input, &self.camera, stage, "an image column (struct<bytes, path>)", |t| schema::types_compatible(&schema::image_type(), t))?;
        let output = schema::with_appended(input, vec![Field::new(LABEL_EVENT, DataType::Boolean, true)], stage)?;
        Ok((prompts, output))
    }
}

/// The `openai` event labeler's core; see the module docs.
pub struct OpenAiLabeler {
    config: OpenAiLabelerConfig,
    prompts: PromptsConfig,
    client: VlmClient,
    output: SchemaRef,
}

impl OpenAiLabeler {
    /// The client (its counters).
    pub fn client(&self) -> &VlmClient {
        &self.client
    }
}

impl BatchOp for OpenAiLabeler {
    fn name(&self) -> &'static str {
        "OpenAiLabeler"
    }
    fn output_schema(&self) -> SchemaRef {
        self.output.clone()
    }
    fn process(&mut self, frames: RecordBatch) -> Result<Vec<RecordBatch>> {
        let episode = batch::episode_of(&frames)?;
        let indices = batch::frame_indices(&frames)?;
        let sampled: Vec<usize> = (0..frames.num_rows()).filter(|&r| indices[r].rem_euclid(self.config.sample_rate as i64) == 0).collect();
        let prompts: Vec<String> = sampled.iter().map(|&r| self.prompts.event_prompt(indices[r])).collect();
        let pngs = batch::png_rows(&frames, &self.config.camera)?;
        let requests = sampled
            .iter()
            .zip(&prompts)
            .map(|(&r, prompt)| {
                let png = pngs[r]
                    .ok_or_else(|| Error::data(Location::default().column(&self.config.camera).episode(episode).frame(indices[r]), batch::NO_IMAGE_BYTES))?;
                Ok(ChatRequest { prompt, png })
            })
            .collect::<Result<Vec<_>>>()?;
        let replies = self.client.complete_all(&requests);
        let mut labels = vec![None; frames.num_rows()];
        for (&r, reply) in sampled.iter().zip(replies) {
            let loc = Location::default().column(LABEL_EVENT).episode(episode).frame(indices[r]);
            let reply = reply.map_err(|e| Error::data(loc.clone(), e.to_string()))?;
            labels[r] = parse_yes_no(&reply);
            if labels[r].is_none() {
                eprintln!("warning: {loc}: the reply '{}' says neither yes nor no; the frame stays unlabeled", parse::preview(&reply));
            }
        }
        let mut columns = frames.columns().to_vec();
        columns.push(Arc::new(BooleanArray::from(labels)));
        Ok(vec![RecordBatch::try_new(self.output.clone(), columns)?])
    }
}

/// The `openai` pointer's parameters (a [`super::point::PointerConfig`] variant).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OpenAiPointerConfig {
    /// Server, model, concurrency, retries, cache (a pointing model, e.g. Molmo).
    pub client: ClientConfig,
    /// The prompts (the event-point and transient-point objects).
    pub prompts: PromptsConfig,
    /// How the model writes points.
    pub format: PointFormat,
    /// The point prompt; `{object}` is replaced by the object to point at (empty: the paper's
    /// "Point to the {object}", or Qwen3-VL's JSON request for that format).
    pub template: String,
}

impl OpenAiPointerConfig {
    /// The point prompt for `object`.
    pub fn prompt(&self, object: &str) -> String {
        let template = match (self.template.is_empty(), self.format) {
            (false, _) => self.template.as_str(),
            (true, PointFormat::Qwen3Vl) => {
                "Locate the {object} with a point and report its point coordinates in JSON format like this: {\"point_2d\": [x, y], \"label\": \"{object}\"}"
            }
            (true, _) => "Point to the {object}",
        };
        template.replace("{object}", object)
    }
}

/// The `openai` pointer.
pub struct OpenAiPointer {
    config: OpenAiPointerConfig,
    prompts: [String; 2],
    client: VlmClient,
}

impl OpenAiPointer {
    /// A pointer for timely worker `worker`.
    pub fn new(config: &OpenAiPointerConfig, worker: usize) -> Result<Self> {
        let what = "point (openai)";
        let p = config.prompts.resolve(what)?;
        if p.event_point.is_empty() || p.transient_point.is_empty() {
            return Err(Error::Config(format!("{what}: set prompts.task to a built-in task or give prompts.event_point and prompts.transient_point")));
        }
        let prompts = [config.prompt(&p.event_point), config.prompt(&p.transient_point)];
        Ok(Self { config: config.clone(), prompts, client: VlmClient::new(&config.client, worker, what)? })
    }
}

impl Pointer for OpenAiPointer {
    fn point(&mut self, requests: &[PointRequest<'_>]) -> Result<Vec<Vec<[f32; 2]>>> {
        let chats = requests
            .iter()
            .map(|r| {
                let prompt = &self.prompts[match r.prompt {
                    PointPrompt::Event => 0,
                    PointPrompt::Transient => 1,
                }];
                let png = r.image.ok_or_else(|| Error::data(Location::default().episode(r.episode).frame(r.frame), "no image bytes to point at"))?;
                Ok(ChatRequest { prompt, png })
            })
            .collect::<Result<Vec<_>>>()?;
        let replies = self.client.complete_all(&chats);
        requests
            .iter()
            .zip(replies)
            .map(|(r, reply)| {
                let loc = Location::default().episode(r.episode).frame(r.frame);
                let reply = reply.map_err(|e| Error::data(loc.clone(), e.to_string()))?;
                Ok(parse_points(&reply, self.config.format).unwrap_or_else(|why| {
                    eprintln!("warning: {loc}: unreadable points ({why}); the frame gets none");
                    Vec::new()
                }))
            })
            .collect()
    }
}
