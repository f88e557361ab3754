//! The files of a training run directory (`wksp train-encoder`, `wksp train-policy`): JSON
//! read with errors naming the file, and checkpoints written atomically (a temp file, then a
//! rename), so that an interrupted run never leaves a half-written file for a resume to read.

use std::collections::HashMap;
use std::path::Path;

use candle_core::Tensor;
use candle_nn::VarMap;

use crate::error::{Error, Result};
use crate::models::optim::AdamW;

/// Reads and parses a JSON file.
pub fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    serde_json::from_str(&text).map_err(|e| Error::Json { path: path.to_path_buf(), source: e })
}

/// Writes `path` through `write` on a temp file beside it, then renames it into place.
fn via_temp(path: &Path, write: impl FnOnce(&Path) -> candle_core::Result<()>) -> Result<()> {
    let tmp = path.with_extension("safetensors.tmp");
    write(&tmp).map_err(|e| Error::Internal(format!("writing {}: {e}", tmp.display())))?;
    std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))
}

/// Saves model weights (keys: their `VarBuilder` paths) as safetensors.
pub fn save_vars(vars: &VarMap, path: &Path) -> Result<()> {
    via_temp(path, |tmp| vars.save(tmp))
}

/// Saves named tensors as safetensors.
pub fn save_tensors(tensors: &HashMap<String, Tensor>, path: &Path) -> Result<()> {
    via_temp(path, |tmp| candle_core::safetensors::save(tensors, tmp))
}

/// Saves an optimizer's moments ([`AdamW::save`]).
pub fn save_optimizer(optimizer: &AdamW, path: &Path) -> Result<()> {
    via_temp(path, |tmp| optimizer.save(tmp))
}
