//! What a trained policy needs at deployment, read from the provenance of the dataset it was
//! trained on and saved beside it as `RUN/deployment.json`, so that `wksp eval` needs no
//! retyped flags: the Keyframe rule and the labeler that Keyframe runs in the loop, and the
//! encoder run whose tokens a Wksp policy conditions on.
//!
//! A run directory from before this record has none; [`DeploymentRecord::load`] then gives the
//! empty record and every setting comes from flags or defaults.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::{Memory, Method};
use crate::core::error::{Error, Result};
use crate::dataset::Dataset;
use crate::dataset::writer::write_json;
use crate::stages::events::KeyframeConfig;
use crate::stages::label::OracleLabelerConfig;
use crate::stages::label::openai::OpenAiLabelerConfig;

/// The record's file in a policy run directory.
pub const DEPLOYMENT_PATH: &str = "deployment.json";

/// The training data's deployment settings.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DeploymentRecord {
    /// Keyframe: the rule of the training data's (last) events stage.
    pub keyframe: Option<KeyframeConfig>,
    /// Keyframe: the oracle labeler of the training data's (last) label stage.
    pub labeler: Option<OracleLabelerConfig>,
    /// Keyframe: the `openai` labeler of the training data's (last) label stage, as its
    /// provenance records it (model, prompts, sample rate, camera; not the servers), which
    /// deployment asks in the loop.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub vlm: Option<OpenAiLabelerConfig>,
    /// Wksp: the encoder run of the training data's encode stage.
    pub encoder: Option<PathBuf>,
}

impl DeploymentRecord {
    /// What `method` needs of `dataset`'s provenance (only what it uses); an error where its
    /// label stage is a VLM whose settings do not read back (deployment would otherwise ask
    /// another labeler than training did).
    pub fn of_dataset(dataset: &Dataset, method: &Method) -> Result<Self> {
        let last = |stage: &str| dataset.info().wksp_stages.iter().rev().find(|s| s.stage == stage).map(|s| &s.config);
        let vlm = match last("label").filter(|c| c["labeler"] == "openai") {
            None => None,
            Some(c) => {
                let mut c = c.clone();
                if let Some(fields) = c.as_object_mut() {
                    fields.remove("labeler");
                }
                let labels =
                    serde_json::from_value(c).map_err(|e| Error::Config(format!("the dataset's openai label stage does not read back as a labeler: {e}")))?;
                Some(labels)
            }
        };
        Ok(match method.memory() {
            Memory::Keyframes => Self {
                keyframe: last("events").filter(|c| c["rule"] == "keyframe").and_then(|c| serde_json::from_value(c["keyframe"].clone()).ok()),
                labeler: last("label").filter(|c| c["labeler"] == "oracle").and_then(|c| serde_json::from_value(c["oracle"].clone()).ok()),
                vlm,
                encoder: None,
            },
            // Absolute where it can be: the record is read from wherever eval runs.
            Memory::WorkspaceTokens => {
                let run = last("encode").and_then(|c| c["run"].as_str()).map(PathBuf::from);
                Self { encoder: run.map(|r| r.canonicalize().unwrap_or(r)), ..Self::default() }
            }
            Memory::Observations => Self::default(),
        })
    }

    /// Writes `RUN/deployment.json` under the run's lock, so that it never lands beside the
    /// weights of another trainer that took the run directory meanwhile.
    pub fn save(&self, run: &Path) -> Result<()> {
        let _lock = crate::core::lock::DirLock::acquire(run, "training run")?;
        write_json(&run.join(DEPLOYMENT_PATH), self)
    }

    /// Reads `RUN/deployment.json`; the empty record for runs that have none.
    pub fn load(run: &Path) -> Result<Self> {
        let path = run.join(DEPLOYMENT_PATH);
        match std::fs::read_to_string(&path) {
            Ok(text) => serde_json::from_str(&text).map_err(|e| Error::Json { path, source: e }),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(Self::default()),
            Err(e) => Err(Error::io(&path, e)),
        }
    }

    /// The encoder run to deploy: `given` (a flag) must name the recorded one when both exist.
    pub fn encoder(&self, given: Option<&Path>, run: &Path) -> Result<Option<PathBuf>> {
        match (given, &self.encoder) {
            (Some(g), Some(r)) if !same_dir(g, r) => Err(Error::Config(format!(
                "--encoder {} is not the encoder the policy's tokens came from ({}, {}); drop the flag",
                g.display(),
                r.display(),
                run.join(DEPLOYMENT_PATH).display()
            ))),
            (Some(g), _) => Ok(Some(g.to_path_buf())),
            (None, r) => Ok(r.clone()),
        }
    }

    /// The Keyframe rule to deploy: the recorded one with `given` (flags) laid over it, each of
    /// which must agree with the record (the policy was trained on those keyframes).
    pub fn keyframe(&self, given: KeyframeFlags, run: &Path) -> Result<KeyframeConfig> {
        let Some(recorded) = self.keyframe else {
            // Runs from before the record: the rule `wksp eval` assumed then (PointGoal's).
            let d = crate::tasks::point_goal::KEYFRAME;
            return Ok(KeyframeConfig {
                ignore_before: given.ignore_before.unwrap_or(d.ignore_before),
                sample_rate: given.sample_rate.unwrap_or(d.sample_rate),
                cooldown: given.cooldown.unwrap_or(d.cooldown),
                max_events: given.max_events.unwrap_or(d.max_events),
            });
        };
        let check = |flag: &str, given: Option<i64>, recorded: i64| match given {
            Some(g) if g != recorded => Err(Error::Config(format!(
                "--{flag} {g} differs from the Keyframe rule the policy was trained with ({flag} {recorded}, {}); drop the flag",
                run.join(DEPLOYMENT_PATH).display()
            ))),
            _ => Ok(()),
        };
        check("ignore-before", given.ignore_before, recorded.ignore_before)?;
        check("sample-rate", given.sample_rate, recorded.sample_rate)?;
        check("cooldown", given.cooldown, recorded.cooldown)?;
        check("max-events", given.max_events.map(|m| m as i64), recorded.max_events as i64)?;
        Ok(recorded)
    }
}

/// Keyframe rule settings given as flags (None: not given).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct KeyframeFlags {
    /// Frames never classified.
    pub ignore_before: Option<i64>,
    /// Classify every this many frames.
    pub sample_rate: Option<i64>,
    /// Frames skipped after a keyframe.
    pub cooldown: Option<i64>,
    /// FIFO capacity.
    pub max_events: Option<usize>,
}

fn same_dir(a: &Path, b: &Path) -> bool {
    a == b || matches!((a.canonicalize(), b.canonicalize()), (Ok(x), Ok(y)) if x == y)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flags_may_repeat_the_recorded_rule_but_not_contradict_it() {
        let recorded = KeyframeConfig { ignore_before: 0, sample_rate: 1, cooldown: 1, max_events: 1 };
        let record = DeploymentRecord { keyframe: Some(recorded), ..Default::default() };
        let run = Path::new("P");
        assert_eq!(record.keyframe(KeyframeFlags::default(), run).unwrap(), recorded);
        assert_eq!(record.keyframe(KeyframeFlags { cooldown: Some(1), ..Default::default() }, run).unwrap(), recorded);
        let err = record.keyframe(KeyframeFlags { cooldown: Some(30), ..Default::default() }, run).unwrap_err().to_string();
        assert!(err.contains("--cooldown 30") && err.contains("cooldown 1") && err.contains("deployment.json"), "{err}");
        // Without a record (runs from before it): flags over the rule eval assumed then.
        let none = DeploymentRecord::default().keyframe(KeyframeFlags { max_events: Some(2), ..Default::default() }, run).unwrap();
        assert_eq!(none, KeyframeConfig { max_events: 2, ..crate::tasks::point_goal::KEYFRAME });
        let enc = DeploymentRecord { encoder: Some("/runs/enc".into()), ..Default::default() };
        assert_eq!(enc.encoder(None, run).unwrap(), Some(PathBuf::from("/runs/enc")));
        assert!(enc.encoder(Some(Path::new("/runs/other")), run).unwrap_err().to_string().contains("/runs/enc"));
    }
}
