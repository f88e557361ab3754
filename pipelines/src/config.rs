//! Pipeline configuration: a source, stages, an output. Every struct has defaults, so a TOML
//! file names only what differs.
//!
//! ```toml
//! output = "out/point-goal-events"
//! [source]
//! kind = "collect"
//! task = "point-goal"
//! horizon = 32
//! episodes = 200
//! seed = 1
//! [[stages]]
//! stage = "label"
//! labeler = "oracle"
//! false_positive_rate = 0.1
//! [[stages]]
//! stage = "events"
//! rule = "wksp"
//! max_events = 1
//! ```

use std::path::PathBuf;
use std::sync::Arc;

use serde::{Deserialize, Serialize};
use wksp_operators::core::op::StageRef;
use wksp_operators::stages::encode::EncodeConfig;
use wksp_operators::stages::events::{KeyframeConfig, WkspEventsConfig};
use wksp_operators::stages::label::{OpenAiLabelerConfig, OracleLabelerConfig, PointConfig};
use wksp_operators::stages::salient::SalientSetsConfig;
use wksp_operators::stages::tokenize::TokenizeConfig;
pub use wksp_operators::tasks::TaskConfig;
use wksp_operators::{Error, Result};

/// A whole pipeline, as `wksp run` reads it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PipelineConfig {
    /// Where the frames come from.
    pub source: SourceConfig,
    /// Stages, in order.
    #[serde(default)]
    pub stages: Vec<StageConfig>,
    /// The output dataset directory.
    pub output: PathBuf,
    /// Grow an existing output made by the same pipeline instead of refusing it: with a
    /// `collect` source, to the source's `episodes`; with a dataset source, by the input's
    /// episodes the output lacks (see [`crate::run`]).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub append: bool,
}

impl PipelineConfig {
    /// Parses a TOML pipeline file.
    pub fn from_toml(text: &str, origin: &str) -> Result<Self> {
        toml::from_str(text).map_err(|e| Error::Config(format!("{origin}: {}", crate::resolve::toml_error(text, &e))))
    }
}

/// A pipeline's source.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case")]
pub enum SourceConfig {
    /// Record expert demonstrations of a task.
    Collect(CollectConfig),
    /// Read a dataset.
    Dataset {
        /// Its directory.
        path: PathBuf,
    },
    /// Episodes of a task streamed over TCP as Arrow IPC ([`crate::stream`]).
    Stream(StreamConfig),
}

/// A stream source's parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StreamConfig {
    /// The task whose frames are streamed (their schema, fps and task text).
    #[serde(flatten)]
    pub task: TaskConfig,
    /// Where to listen (loopback unless told otherwise).
    #[serde(default = "default_listen")]
    pub listen: String,
    /// The run ends once this many senders have connected and ended their streams.
    #[serde(default = "default_senders")]
    pub senders: usize,
    /// A sender's own episodes it may run ahead of the slowest connected sender, so that what
    /// waits for the output stays bounded (0: no gate; `wksp_pipelines::stream`).
    #[serde(default = "default_lane_window")]
    pub lane_window: usize,
}

fn default_lane_window() -> usize {
    crate::stream::LANE_WINDOW
}

fn default_listen() -> String {
    "127.0.0.1:7070".into()
}

fn default_senders() -> usize {
    1
}

/// Collection parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CollectConfig {
    /// The task and its parameters.
    #[serde(flatten)]
    pub task: TaskConfig,
    /// Number of episodes.
    #[serde(default = "default_episodes")]
    pub episodes: usize,
    /// Dataset seed; episode e is a pure function of (seed, e).
    #[serde(default)]
    pub seed: u64,
}

fn default_episodes() -> usize {
    200
}

impl Default for CollectConfig {
    fn default() -> Self {
        Self { task: TaskConfig::default(), episodes: default_episodes(), seed: 0 }
    }
}

/// A stage of a pipeline.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "stage", rename_all = "kebab-case")]
pub enum StageConfig {
    /// Patch tokens from a frozen backbone.
    Tokenize(TokenizeConfig),
    /// Event labeling.
    Label(LabelConfig),
    /// Points on event and tracked frames (after events).
    Point(PointConfig),
    /// Event post-processing.
    Events(EventsConfig),
    /// Salient sets from remembered events.
    Salient(SalientSetsConfig),
    /// Workspace tokens from a trained encoder.
    Encode(EncodeConfig),
}

/// Labelers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "labeler", rename_all = "kebab-case")]
#[allow(clippy::large_enum_variant)] // a config, built once per run: boxing would only cost readability
pub enum LabelConfig {
    /// Answers from privileged state, with seeded noise.
    Oracle(OracleLabelerConfig),
    /// A VLM behind an OpenAI-compatible chat-completions server.
    #[serde(rename = "openai")]
    OpenAi(OpenAiLabelerConfig),
}

/// Event rules.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "rule", rename_all = "kebab-case")]
pub enum EventsConfig {
    /// Median of each run of positives (offline).
    Wksp(WkspEventsConfig),
    /// Rising edges, cooldown, FIFO (causal).
    Keyframe(KeyframeConfig),
}

impl StageConfig {
    /// The stage as a plan node.
    pub fn to_stage(&self) -> StageRef {
        match self {
            Self::Tokenize(c) => Arc::new(c.clone()),
            Self::Label(LabelConfig::Oracle(c)) => Arc::new(c.clone()),
            Self::Label(LabelConfig::OpenAi(c)) => Arc::new(c.clone()),
            Self::Point(c) => Arc::new(c.clone()),
            Self::Events(EventsConfig::Wksp(c)) => Arc::new(*c),
            Self::Events(EventsConfig::Keyframe(c)) => Arc::new(*c),
            Self::Salient(c) => Arc::new(c.clone()),
            Self::Encode(c) => Arc::new(c.clone()),
        }
    }
}

/// The event rules for PointGoal's one-frame event, as the quickstart compares them
/// ([`wksp_operators::tasks::point_goal::WKSP_EVENTS`], [`wksp_operators::tasks::point_goal::KEYFRAME`]).
pub fn point_goal_rules() -> Vec<(&'static str, EventsConfig)> {
    use wksp_operators::tasks::point_goal;
    vec![("wksp", EventsConfig::Wksp(point_goal::WKSP_EVENTS)), ("keyframe", EventsConfig::Keyframe(point_goal::KEYFRAME))]
}

#[cfg(test)]
mod tests {
    use super::*;
    use wksp_operators::tasks::point_goal::PointGoalConfig;

    #[test]
    fn the_documented_example_parses() {
        let text = r#"
output = "out/point-goal-events"
[source]
kind = "collect"
task = "point-goal"
horizon = 32
episodes = 200
seed = 1
[[stages]]
stage = "label"
labeler = "oracle"
false_positive_rate = 0.1
[[stages]]
stage = "events"
rule = "wksp"
max_events = 1
"#;
        let c = PipelineConfig::from_toml(text, "example").unwrap();
        let SourceConfig::Collect(collect) = &c.source else { panic!() };
        assert_eq!((collect.episodes, collect.seed), (200, 1));
        assert_eq!(collect.task, TaskConfig::PointGoal(PointGoalConfig { horizon: 32, ..Default::default() }));
        assert_eq!(c.stages[0], StageConfig::Label(LabelConfig::Oracle(OracleLabelerConfig { false_positive_rate: 0.1, ..Default::default() })));
        assert_eq!(c.stages[1], StageConfig::Events(EventsConfig::Wksp(WkspEventsConfig { max_events: 1, ..Default::default() })));
    }

    #[test]
    fn an_unknown_key_is_named() {
        let text = "output = 'x'\n[source]\nkind = 'dataset'\npath = 'd'\n[[stages]]\nstage = 'label'\nlabeler = 'oracle'\nfalse_positiv_rate = 0.1\n";
        let err = PipelineConfig::from_toml(text, "p.toml").unwrap_err().to_string();
        assert!(err.contains("p.toml") && err.contains("false_positiv_rate"), "{err}");
    }
}
