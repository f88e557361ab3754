//! Tasks: seeded environments with scripted experts that record demonstrations.
//!
//! A [`Task`] turns an episode seed into one expert episode in the demonstration schema
//! (key columns, `observation.state`, `action`, `privileged.*`), so that collection is the
//! same loop for every task and any number of workers. Every task is one file, listed once in
//! the `tasks!` registry, from which [`TaskConfig`] and the CLI's list follow.

pub mod manipulation;
pub mod recorder;

use std::collections::HashMap;

use arrow::array::RecordBatch;
use arrow::datatypes::SchemaRef;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use std::sync::Arc;

use crate::core::error::Result;

/// One expert episode and whether the expert succeeded.
#[derive(Debug, Clone)]
pub struct Demonstration {
    /// The frames, one batch.
    pub frames: RecordBatch,
    /// The task's success predicate at the end of the episode.
    pub success: bool,
}

/// A task that can record expert demonstrations.
pub trait Task: Send + Sync {
    /// The task's CLI name (`point-goal`).
    fn name(&self) -> &'static str;
    /// The resolved task configuration, for provenance.
    fn config_json(&self) -> serde_json::Value;
    /// Frame schema of the demonstrations.
    fn schema(&self) -> SchemaRef;
    /// Frames per second.
    fn fps(&self) -> u32;
    /// Task description (row 0 of `meta/tasks.parquet`).
    fn description(&self) -> String;
    /// Component names of vector columns.
    fn names(&self) -> HashMap<String, Vec<String>>;
    /// The expert's episode `episode` under dataset seed `seed`: a pure function of both.
    fn demonstrate(&self, seed: u64, episode: i64) -> Result<Demonstration>;
    /// The task's prompts for a VLM labeler (paper appendix C), if it has images.
    fn prompts(&self) -> Option<manipulation::Prompts> {
        None
    }
    /// A fresh closed-loop environment for episode seed `seed` (see [`episode_seed`]), with the
    /// observation and action schema of the demonstrations.
    fn env(&self, seed: u64) -> Box<dyn Env>;
}

/// How an evaluation episode ended (the paper's failure classes).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Outcome {
    /// The success predicate holds.
    Success,
    /// The right skill in the wrong mode (PointGoal: ended on the wrong side, or never left).
    MemoryError,
    /// The right mode, but a skill failed (PointGoal: right side, outside the tolerance).
    ControlError,
}

impl Outcome {
    /// Its name in reports and Parquet.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Success => "success",
            Self::MemoryError => "memory-error",
            Self::ControlError => "control-error",
        }
    }
}

/// One episode of a task, driven by a policy: the evaluation environment.
pub trait Env: Send {
    /// `observation.state` now.
    fn observation(&self) -> Vec<f32>;
    /// The true answer to the task's event question now (what the oracle labeler is asked).
    fn event(&self) -> bool;
    /// Applies one `action` row and advances one policy step.
    fn step(&mut self, action: &[f32]);
    /// Policy steps taken.
    fn t(&self) -> usize;
    /// Whether the episode is over (success, failure or the length cap).
    fn done(&self) -> bool;
    /// The outcome, meaningful once [`Env::done`].
    fn outcome(&self) -> Outcome;
    /// The frame of the camera whose image column is `column` (`observation.images.global`),
    /// for tasks that have it.
    fn frame(&self, column: &str) -> Option<crate::vision::RgbImage> {
        let _ = column;
        None
    }
    /// This step's row of the task's frame schema ([`Task::schema`]) after the key columns, in
    /// order, with `action` as the action taken (for [`recorder::FrameRecorder`]): what a
    /// recorded rollout stores. None for a task that cannot record its rollouts.
    fn frame_values(&self, action: &[f32]) -> Option<Vec<recorder::FrameValue>> {
        let _ = action;
        None
    }
}

/// The seed of episode `episode` of a dataset seeded with `seed` (splitmix64 of both), so
/// that episodes are independent of which worker records them.
pub fn episode_seed(seed: u64, episode: i64) -> u64 {
    crate::stages::label::mix(seed, episode as u64, 0x5eed)
}

/// A task's entry in the registry, implemented by its configuration: its name, how it is built,
/// and what labeling and the memory probe need of it.
pub trait TaskSpec: Serialize + DeserializeOwned + Default + Clone + PartialEq {
    /// The CLI name (`point-goal`), also the `task` tag of configs.
    const NAME: &'static str;
    /// One line for `--help`.
    const ABOUT: &'static str;
    /// The labeling parameters (paper appendix C), for tasks that have them.
    const LABELING: Option<manipulation::Labeling> = None;
    /// The prompts (paper appendix C), for tasks with images.
    const PROMPTS: Option<manipulation::Prompts> = None;
    /// The hidden variable's column, for the memory probe ([`builtin_hidden_variable`]).
    const HIDDEN_VARIABLE: Option<&'static str> = None;
    /// The validated task.
    fn build(&self) -> Result<Arc<dyn Task>>;
}

/// The registry: `Variant(file::Config)`, one line per task (it declares the file's module).
/// The variant's kebab-case name is the `task` tag of configs and must equal the config's
/// `NAME` (a test checks it).
macro_rules! tasks {
    ($($variant:ident($module:ident::$config:ident)),* $(,)?) => {
        $(pub mod $module;)*

        /// A task and its parameters, tagged by the task's name (`task = "cube-drop"`).
        #[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
        #[serde(tag = "task", rename_all = "kebab-case")]
        pub enum TaskConfig {
            $(
                #[doc = concat!("`", stringify!($module::$config), "`.")]
                $variant($module::$config),
            )*
        }

        impl TaskConfig {
            /// Every task's name, in registry order.
            pub const NAMES: &[&str] = &[$(<$module::$config as TaskSpec>::NAME),*];
            /// Every task's name and one-line description, in registry order.
            pub const ALL: &[(&str, &str)] = &[$((<$module::$config as TaskSpec>::NAME, <$module::$config as TaskSpec>::ABOUT)),*];

            /// The validated task.
            pub fn build(&self) -> Result<Arc<dyn Task>> {
                match self { $(Self::$variant(c) => c.build()),* }
            }

            /// Its name.
            pub fn name(&self) -> &'static str {
                match self { $(Self::$variant(_) => <$module::$config as TaskSpec>::NAME),* }
            }
        }

        /// The labeling parameters (paper appendix C) of a built-in task by its CLI name.
        pub fn builtin_labeling(task: &str) -> Option<manipulation::Labeling> {
            $(if task == <$module::$config as TaskSpec>::NAME { return <$module::$config as TaskSpec>::LABELING; })*
            None
        }

        /// The prompts (paper appendix C) of a built-in task by its CLI name.
        pub fn builtin_prompts(task: &str) -> Option<manipulation::Prompts> {
            $(if task == <$module::$config as TaskSpec>::NAME { return <$module::$config as TaskSpec>::PROMPTS; })*
            None
        }

        /// The column of a built-in task's hidden variable (constant within an episode, shown
        /// once, needed later), for the memory probe; None where the memory is not one such
        /// value (CubeDrop's and HalfAndHalf's counts change as the episode goes).
        pub fn builtin_hidden_variable(task: &str) -> Option<&'static str> {
            $(if task == <$module::$config as TaskSpec>::NAME { return <$module::$config as TaskSpec>::HIDDEN_VARIABLE; })*
            None
        }
    };
}

tasks! {
    PointGoal(point_goal::PointGoalConfig),
    CubeDrop(cube_drop::CubeDropConfig),
    HalfAndHalf(half_and_half::HalfAndHalfConfig),
    BalanceBar(balance_bar::BalanceBarConfig),
    DrawerRecall(drawer_recall::DrawerRecallConfig),
}

impl Default for TaskConfig {
    fn default() -> Self {
        Self::PointGoal(point_goal::PointGoalConfig::default())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_registered_task_builds_by_its_tag_and_names_itself() {
        for name in TaskConfig::NAMES {
            let config: TaskConfig = serde_json::from_value(serde_json::json!({ "task": name })).unwrap();
            assert_eq!(config.name(), *name);
            assert_eq!(config.build().unwrap().name(), *name);
            assert_eq!(serde_json::to_value(&config).unwrap()["task"], *name);
        }
        assert_eq!(builtin_labeling("balance-bar"), Some(balance_bar::LABELING));
        assert_eq!(builtin_labeling("point-goal"), None);
        assert_eq!(builtin_hidden_variable("drawer-recall"), Some(drawer_recall::HIDDEN_VARIABLE));
    }
}
