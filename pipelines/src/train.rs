//! `wksp train-encoder` and `wksp train-policy` over a dataset directory: the presets that
//! depend on the dataset (the decoder's slots follow its salient sets' `max_size`), loading its
//! episodes, training, and the policy's deployment record.

use std::path::Path;

use wksp_operators::Result;
use wksp_operators::dataset::Dataset;
use wksp_operators::learn::encoder::{EncoderRunState, EncoderTrainingConfig, load_episodes as load_encoder_episodes, train_encoder};
use wksp_operators::learn::policy::Method;
use wksp_operators::learn::policy::deployment::DeploymentRecord;
use wksp_operators::learn::policy::train::{PolicyRunState, PolicyTrainingConfig, load_episodes as load_policy_episodes, train_policy};
use wksp_operators::stages::salient::SalientSetsConfig;

/// Step callback of a trainer: (step, total, loss) -> keep going.
pub type StepProgress<'a> = &'a mut dyn FnMut(u64, u64, f64) -> bool;

/// The encoder preset `name` for `dataset`: the decoder has a slot per member of the largest
/// salient set the dataset was built for (its provenance), unless a config or flag says otherwise.
pub fn encoder_preset(dataset: &Dataset, name: &str) -> Result<EncoderTrainingConfig> {
    let mut preset = EncoderTrainingConfig::preset(name)?;
    if let Some(salient) = SalientSetsConfig::of_dataset(dataset) {
        preset.model.slots = salient.max_size;
    }
    Ok(preset)
}

/// Trains the encoder `config` on `dataset` into the run directory `out`; returns the run's
/// state and the number of episodes.
pub fn train_encoder_on(dataset: &Dataset, mut config: EncoderTrainingConfig, out: &Path, progress: StepProgress<'_>) -> Result<(EncoderRunState, usize)> {
    let episodes = load_encoder_episodes(dataset, &mut config.input)?;
    let state = train_encoder(&episodes, &config, out, progress)?;
    Ok((state, episodes.len()))
}

/// The policy preset `name` for `method`.
pub fn policy_preset(name: &str, method: Method) -> Result<PolicyTrainingConfig> {
    PolicyTrainingConfig::preset(name, method)
}

/// Trains the policy `config` on `dataset` into the run directory `out`, with the deployment
/// record `wksp eval` reads; returns the run's state and the number of episodes.
pub fn train_policy_on(dataset: &Dataset, mut config: PolicyTrainingConfig, out: &Path, progress: StepProgress<'_>) -> Result<(PolicyRunState, usize)> {
    let (episodes, normalizers) = load_policy_episodes(dataset, &config.method, config.image.as_mut())?;
    let state = train_policy(&episodes, &normalizers, &config, out, progress)?;
    DeploymentRecord::of_dataset(dataset, &config.method)?.save(out)?;
    Ok((state, episodes.len()))
}
