//! The loop both trainers run, written once: a run directory resumed from `last/` when its
//! state carries the same fingerprint (config and data content), one step at a time (each
//! step draws its randomness from (seed, step), so a resumed run continues exactly as an
//! uninterrupted one), and at every checkpoint the whole `last/` swapped in at once and
//! `RUN/metrics.parquet` rewritten from the state's metric rows.
//!
//! A trainer supplies its state ([`RunState`]), its metric row ([`MetricRow`]), one step and
//! what a checkpoint writes; [`run_steps`] does the rest.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow::array::{ArrayRef, RecordBatch};
use arrow::datatypes::{Field, Schema};
use candle_core::Var;
use candle_nn::VarMap;
use serde::de::DeserializeOwned;

use super::run_dir::resume;
use crate::core::error::{Error, Result};
use crate::dataset::writer::write_parquet;
use crate::models::optim::AdamW;

/// A run's state, as `last/state.json` keeps it.
pub trait RunState: DeserializeOwned {
    /// Steps done.
    fn step(&self) -> u64;
    /// The fingerprint of the config and data the run was started with.
    fn fingerprint(&self) -> &str;
}

/// One row of `RUN/metrics.parquet`.
pub trait MetricRow: Sized {
    /// The file's columns.
    fn fields() -> Vec<Field>;
    /// `rows` as those columns.
    fn columns(rows: &[Self]) -> Vec<ArrayRef>;
}

/// Writes `rows` as `path` (atomically).
pub fn write_metrics<R: MetricRow>(path: &Path, rows: &[R]) -> Result<()> {
    write_parquet(path, &RecordBatch::try_new(Arc::new(Schema::new(R::fields())), R::columns(rows))?)
}

/// A model's variables by name (what the optimizer takes).
pub type NamedVars = HashMap<String, Var>;

/// A model's variables by name, and the same sorted by name (the order gradients are clipped
/// and averaged in, so that it does not depend on a hash map's).
pub fn named_vars(vars: &VarMap) -> Result<(NamedVars, Vec<(String, Var)>)> {
    let named = vars.data().lock().map_err(|_| Error::Internal("var map poisoned".into()))?.clone();
    let mut sorted: Vec<(String, Var)> = named.clone().into_iter().collect();
    sorted.sort_by(|a, b| a.0.cmp(&b.0));
    Ok((named, sorted))
}

/// The state to continue from: `run`'s `last/` (weights into `vars`, moments into
/// `optimizer`) when its state has `fingerprint`, with the checkpoint's directory; else
/// `fresh()`.
pub fn start<S: RunState>(run: &Path, vars: &VarMap, optimizer: &mut AdamW, fingerprint: &str, fresh: impl FnOnce() -> S) -> Result<(S, Option<PathBuf>)> {
    match resume(run, vars, optimizer, |s: &S| s.step(), |s| s.fingerprint() == fingerprint)? {
        Some((state, last)) => Ok((state, Some(last))),
        None => Ok((fresh(), None)),
    }
}

/// When checkpoints are written: every `every` steps, at `max_steps`, and, with `on_stop`,
/// when the caller stops the run early.
#[derive(Debug, Clone, Copy)]
pub struct Checkpoints {
    /// Steps between checkpoints.
    pub every: u64,
    /// The run's length.
    pub max_steps: u64,
    /// Also checkpoint the step at which `progress` stopped the run.
    pub on_stop: bool,
}

/// Runs `state` up to `when.max_steps`: `step` advances it one step and returns the step's
/// loss; `progress(step, max_steps, loss)` follows, and returning false stops the run there (as
/// if interrupted); `checkpoint` runs at the steps `when` names. Both get `learner`, what they
/// share (the optimizer, an average of the weights).
pub fn run_steps<S: RunState, L>(
    state: &mut S,
    learner: &mut L,
    when: Checkpoints,
    mut step: impl FnMut(&mut S, &mut L) -> Result<f64>,
    mut checkpoint: impl FnMut(&mut S, &mut L) -> Result<()>,
    mut progress: impl FnMut(u64, u64, f64) -> bool,
) -> Result<()> {
    while state.step() < when.max_steps {
        let loss = step(state, learner)?;
        let go_on = progress(state.step(), when.max_steps, loss);
        if state.step().is_multiple_of(when.every) || state.step() == when.max_steps || (when.on_stop && !go_on) {
            checkpoint(state, learner)?;
        }
        if !go_on {
            break;
        }
    }
    Ok(())
}

/// A candle error inside a trainer or a model: a bug, since shapes were checked before.
pub fn model_err(e: candle_core::Error) -> Error {
    Error::Internal(format!("model: {e}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    struct Counter {
        step: u64,
        checkpoints: Vec<u64>,
    }

    impl<'de> serde::Deserialize<'de> for Counter {
        fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
            u64::deserialize(d).map(|step| Self { step, checkpoints: Vec::new() })
        }
    }

    impl RunState for Counter {
        fn step(&self) -> u64 {
            self.step
        }
        fn fingerprint(&self) -> &str {
            ""
        }
    }

    fn run(when: Checkpoints, stop_at: u64) -> Vec<u64> {
        let mut state = Counter { step: 0, checkpoints: Vec::new() };
        run_steps(
            &mut state,
            &mut (),
            when,
            |s, _| {
                s.step += 1;
                Ok(0.0)
            },
            |s, _| {
                s.checkpoints.push(s.step);
                Ok(())
            },
            |step, _, _| step < stop_at,
        )
        .unwrap();
        state.checkpoints
    }

    #[test]
    fn checkpoints_fall_every_k_steps_at_the_end_and_where_asked_at_a_stop() {
        assert_eq!(run(Checkpoints { every: 3, max_steps: 7, on_stop: false }, 100), vec![3, 6, 7]);
        assert_eq!(run(Checkpoints { every: 3, max_steps: 7, on_stop: false }, 5), vec![3]);
        assert_eq!(run(Checkpoints { every: 3, max_steps: 7, on_stop: true }, 5), vec![3, 5]);
    }
}

/// The process's peak resident memory so far in MB (`VmHWM` of `/proc/self/status`; `None`
/// where the system has no such file), which the trainers report beside their time.
pub fn peak_resident_mb() -> Option<f64> {
    vm_hwm_mb(&std::fs::read_to_string("/proc/self/status").ok()?)
}

/// `VmHWM` of a `/proc/PID/status` text, in MB (the kernel writes kB).
fn vm_hwm_mb(status: &str) -> Option<f64> {
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.trim_start_matches("VmHWM:").trim().strip_suffix("kB")?.trim().parse().ok()?;
    Some(kb / 1024.0)
}

#[cfg(test)]
mod resident_tests {
    #[test]
    fn peak_resident_memory_is_read_in_mb() {
        let status = "Name:\twksp\nVmPeak:\t 9000000 kB\nVmHWM:\t    2048 kB\nVmRSS:\t    1024 kB\n";
        assert_eq!(super::vm_hwm_mb(status), Some(2.0));
        assert_eq!(super::vm_hwm_mb("VmHWM:\t 2048 MB\n"), None, "another unit");
        assert_eq!(super::vm_hwm_mb("VmRSS:\t 2048 kB\n"), None);
        // This process's own: at least the 64 MB it has written.
        let buffer = vec![1u8; 64 << 20];
        assert_eq!(buffer.iter().step_by(4096).map(|&b| b as usize).sum::<usize>(), (64 << 20) / 4096);
        assert!(super::peak_resident_mb().expect("Linux has /proc/self/status") >= 64.0);
    }
}
