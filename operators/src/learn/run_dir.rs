//! The files of a training run directory (`wksp train-encoder`, `wksp train-policy`): JSON
//! read with errors naming the file, and checkpoints written atomically (a temp file, then a
//! rename), so that an interrupted run never leaves a half-written file for a resume to read.

use std::collections::HashMap;
use std::path::Path;

use candle_core::Tensor;
use candle_nn::VarMap;

use crate::core::error::{Error, Result};
use crate::models::optim::AdamW;

/// Reads and parses a JSON file.
pub fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    serde_json::from_str(&text).map_err(|e| Error::Json { path: path.to_path_buf(), source: e })
}

/// Writes `path` through `write` on a temp file beside it, then renames it into place.
fn via_temp(path: &Path, write: impl FnOnce(&Path) -> candle_core::Result<()>) -> Result<()> {
    let tmp = path.with_extension("safetensors.tmp");
    write(&tmp).map_err(|e| Error::model(&tmp, format!("writing: {e}")))?;
    // On disk before the rename makes it visible, so a crash never exposes an empty file.
    std::fs::File::open(&tmp).and_then(|f| f.sync_all()).map_err(|e| Error::io(&tmp, e))?;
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

/// Resumes the run in `run` (created if missing) from its last checkpoint when `current`
/// accepts the checkpoint's state (the same configuration and data): the weights go into
/// `vars`, the moments into `optimizer`, and the state and checkpoint directory come back for
/// what else the trainer keeps there. Otherwise None, and an earlier run's final
/// `model.safetensors` is removed so that it cannot pass for this run's. A `state.json` that
/// exists but cannot be read is an error, not a reason to start over.
pub fn resume<S: serde::de::DeserializeOwned>(
    run: &Path,
    vars: &VarMap,
    optimizer: &mut AdamW,
    step_of: impl Fn(&S) -> u64,
    current: impl Fn(&S) -> bool,
) -> Result<Option<(S, std::path::PathBuf)>> {
    std::fs::create_dir_all(run).map_err(|e| Error::io(run, e))?;
    let last = last_checkpoint(run);
    let state = last.as_ref().map(|l| read_json::<S>(&l.join("state.json"))).transpose()?.filter(current);
    match (state, last) {
        (Some(state), Some(last)) => {
            let file = |name: &str| last.join(name);
            vars.clone().load(file("model.safetensors")).map_err(|e| Error::model(file("model.safetensors"), e))?;
            optimizer.load(&file("optimizer.safetensors"), step_of(&state)).map_err(|e| Error::model(file("optimizer.safetensors"), e))?;
            Ok(Some((state, last)))
        }
        _ => {
            remove_stale(&run.join("model.safetensors"))?;
            Ok(None)
        }
    }
}

/// Removes a file left by an earlier run, if there is one.
pub fn remove_stale(path: &Path) -> Result<()> {
    match std::fs::remove_file(path) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(Error::io(path, e)),
        _ => Ok(()),
    }
}

/// The run's last checkpoint directory, `RUN/last/`.
pub const LAST: &str = "last";

/// The checkpoint to resume from: `RUN/last/`, or `RUN/last.old/` when a run was killed between
/// the two renames of [`commit_checkpoint`]; None for a fresh run.
pub fn last_checkpoint(run: &Path) -> Option<std::path::PathBuf> {
    [LAST, "last.old"].iter().map(|d| run.join(d)).find(|d| d.join("state.json").exists())
}

/// Writes a whole checkpoint and swaps it in as `RUN/last/` with renames, so that a resume sees
/// either the previous checkpoint or this one, never weights of one step beside the state of
/// another: `write` fills `RUN/last.next/` (weights first, `state.json` last), then `last/`
/// becomes `last.old/`, `last.next/` becomes `last/`, and `last.old/` is removed.
pub fn commit_checkpoint(run: &Path, write: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    let (next, last, old) = (run.join("last.next"), run.join(LAST), run.join("last.old"));
    let io = |p: &Path| {
        let p = p.to_path_buf();
        move |e| Error::io(&p, e)
    };
    if next.exists() {
        std::fs::remove_dir_all(&next).map_err(io(&next))?;
    }
    std::fs::create_dir_all(&next).map_err(io(&next))?;
    write(&next)?;
    if last.exists() {
        if old.exists() {
            std::fs::remove_dir_all(&old).map_err(io(&old))?;
        }
        std::fs::rename(&last, &old).map_err(io(&last))?;
    }
    std::fs::rename(&next, &last).map_err(io(&next))?;
    // The renames on disk before the previous checkpoint goes.
    std::fs::File::open(run).and_then(|d| d.sync_all()).map_err(io(run))?;
    if old.exists() {
        std::fs::remove_dir_all(&old).map_err(io(&old))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_checkpoint_is_swapped_in_whole_and_a_kill_between_renames_resumes_the_old_one() {
        let dir = tempfile::tempdir().unwrap();
        let run = dir.path();
        assert_eq!(last_checkpoint(run), None);
        let write = |step: u64| move |d: &Path| std::fs::write(d.join("state.json"), step.to_string()).map_err(|e| Error::io(d, e));
        commit_checkpoint(run, write(1)).unwrap();
        commit_checkpoint(run, write(2)).unwrap();
        let at = last_checkpoint(run).unwrap();
        assert_eq!((at.file_name().unwrap().to_str().unwrap(), std::fs::read_to_string(at.join("state.json")).unwrap().as_str()), ("last", "2"));
        assert!(!run.join("last.old").exists() && !run.join("last.next").exists());
        // Killed after `last/` became `last.old/`: the old checkpoint is found.
        std::fs::rename(run.join("last"), run.join("last.old")).unwrap();
        assert_eq!(last_checkpoint(run), Some(run.join("last.old")));
        // A failed write leaves the previous checkpoint in place.
        let failing = |d: &Path| Err(Error::io(d, std::io::Error::other("disk full")));
        assert!(commit_checkpoint(run, failing).is_err());
        assert_eq!(last_checkpoint(run), Some(run.join("last.old")));
    }
}
