//! Following a growing input: `wksp run PIPELINE.toml --follow` keeps processing a dataset
//! source as episodes are appended to it (by `wksp collect --append` in another process, or a
//! recorder that commits whole episodes), until it is told to stop.
//!
//! Each time the input's identity changes (a commit of new episodes), the pipeline runs again
//! in append mode ([`crate::run`]): only the input's new episodes go through the dataflow, and
//! the output grows by one atomic commit. So the output is, at every moment, what the offline
//! pipeline makes of some complete state of the input, and after the last commit it equals an
//! offline run over the whole input, file for file. Memory stays bounded: a batch flows
//! through the dataflow's flow control (`RunOptions::max_in_flight`) like an offline run.
//!
//! The output may be corrected in place meanwhile (`wksp relabel` in another process): the
//! corrections stay in it as it grows ([`crate::run`]), and a batch that meets the relabel at
//! work (the output's lock held, or the output committed under it) waits and runs again.
//!
//! A stop request (Ctrl-C in the CLI) is honoured between batches: a batch that has started
//! finishes and commits first, so the output is closed cleanly.

use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use wksp_operators::core::cluster::Workers;
use wksp_operators::dataset::{DatasetInfo, INFO_PATH, WriterOptions};
use wksp_operators::{Error, Result};

use crate::config::{PipelineConfig, SourceConfig};
use crate::run::{Progress, RunSummary, run_pipeline};

/// How a follow run waits.
#[derive(Clone)]
pub struct FollowOptions {
    /// How often the input is checked for new episodes.
    pub poll: Duration,
    /// Set to stop following (checked between batches and while waiting).
    pub stop: Arc<AtomicBool>,
}

/// Runs `config` over its dataset source each time the source grows, until `options.stop` is
/// set; `on_batch` is told what each run did. Returns the number of runs that wrote episodes.
/// `workers` makes each run's workers (threads of one process: the processes of a cluster
/// would each see the input at their own moments).
pub fn follow_pipeline(
    config: &PipelineConfig,
    workers: &dyn Fn() -> Result<Workers>,
    writer_options: WriterOptions,
    progress: Option<Progress>,
    options: &FollowOptions,
    on_batch: &mut dyn FnMut(&RunSummary),
) -> Result<usize> {
    let SourceConfig::Dataset { path: input } = &config.source else {
        return Err(Error::Config(
            "--follow follows a dataset source ([source] kind = \"dataset\"); a collect source ends, and a stream source is followed by a plain `wksp run`"
                .into(),
        ));
    };
    let config = PipelineConfig { append: true, ..config.clone() };
    let mut seen: Option<String> = None;
    let mut batches = 0;
    while !options.stop.load(Ordering::SeqCst) {
        let Some(identity) = identity_of(input) else {
            wait(options);
            continue;
        };
        if seen.as_ref() != Some(&identity) {
            let output_before = identity_of(&config.output);
            match run_pipeline(&config, workers()?, writer_options, progress.clone()) {
                Ok(summary) => {
                    if !summary.up_to_date {
                        batches += 1;
                    }
                    on_batch(&summary);
                    seen = Some(identity);
                }
                // The input was committed again while this run read it: read it once more.
                Err(_) if identity_of(input).as_ref() != Some(&identity) => continue,
                // A relabel of the output holds it, or committed while this run read it: try
                // again once it is done.
                Err(Error::Busy { dir, .. }) if dir == config.output => {}
                Err(_) if identity_of(&config.output) != output_before => {}
                Err(e) => return Err(e),
            }
        }
        wait(options);
    }
    Ok(batches)
}

/// The input's identity, or None while it is not a complete dataset.
fn identity_of(input: &Path) -> Option<String> {
    DatasetInfo::load(&input.join(INFO_PATH)).ok().map(|info| info.identity())
}

fn wait(options: &FollowOptions) {
    let step = Duration::from_millis(20).min(options.poll);
    let mut waited = Duration::ZERO;
    while waited < options.poll && !options.stop.load(Ordering::SeqCst) {
        std::thread::sleep(step);
        waited += step;
    }
}
