//! What a method keeps at deployment besides the observations, one implementation per
//! [`Memory`]: nothing (VanillaDP, HistoryDP), the Keyframe rule run on the labeler's answers in
//! the loop (Keyframe: the oracle with its noise, the cost workspace models remove), or the frozen
//! encoder run one step at a time with its KV cache and no labeler (Wksp; an image encoder first
//! runs the frozen backbone of the tokenize stage it was trained after on the camera's frame).
//!
//! [`Deployment`] is loaded once per evaluation; [`Deployment::start`] gives each rollout its own
//! [`RolloutMemory`], which the closed loop ([`super::rollout`]) asks to observe every step, or
//! a chunk's steps at once where the deployment batches them ([`super::latency`]).

use std::path::Path;

use candle_core::{Device, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::session::Sensors;
use super::{History, Memory, Method, Normalizers, recording};
use crate::core::error::{Error, Result};
use crate::learn::encoder::{EncoderTrainingConfig, WorkspaceModel};
use crate::learn::run_dir::read_json;
use crate::models::seeded_init::normals;
use crate::models::transformer::KvCache;
use crate::models::workspace::ObservationInput;
use crate::stages::events::KeyframeConfig;
use crate::stages::events::keyframe::KeyframeState;
use crate::stages::label::openai::{ChatRequest, ClientConfig, OpenAiLabelerConfig, PromptsConfig, VlmClient, parse_yes_no};
use crate::stages::label::{OracleLabelerConfig, mix};
use crate::tasks::recorder::FrameValue;
use crate::vision::{Backbone, RgbImage};

/// What a method needs besides the policy at deployment, by its [`Memory`].
pub enum Deployment {
    /// VanillaDP, HistoryDP: nothing.
    Observations,
    /// Keyframe: the in-loop labeler and rule (from the evaluation's config).
    Keyframe,
    /// Wksp: the frozen encoder (a `wksp train-encoder` run; its proprio input is the first
    /// `config.proprio_dim` observation components).
    Wksp {
        /// The encoder.
        model: Box<WorkspaceModel>,
        /// Image encoders: the backbone and the image column it tokenizes.
        backbone: Option<(Box<dyn Backbone>, String)>,
    },
}

/// One rollout's memory: what its method observes each step beyond the observation.
pub trait RolloutMemory: Send {
    /// Observes step `t` (`raw`: its observation, not normalized; `sensors`: the frame and
    /// event answer where the method reads them) and pushes this step's memory into `history`
    /// (whose `obs` already holds step `t`).
    fn observe(&mut self, sensors: &dyn Sensors, t: usize, raw: &[f32], history: &mut History) -> Result<()>;
    /// Observes the steps `t0..t0 + raws.len()` at once (`sensors[i]` and `raws[i]` of step
    /// `t0 + i`; `history.obs` already holds them all): by default one step after another; the
    /// Wksp encoder runs its backbone and its encoder once over them all.
    fn observe_chunk(&mut self, sensors: &[&dyn Sensors], t0: usize, raws: &[&[f32]], history: &mut History) -> Result<()> {
        for (i, (sensors, raw)) in sensors.iter().zip(raws).enumerate() {
            self.observe(*sensors, t0 + i, raw, history)?;
        }
        Ok(())
    }
    /// This step's values of the method's recorded columns ([`recording::method_fields`] after
    /// `eval.replan`).
    fn recorded(&self) -> Result<Vec<FrameValue>>;
}

/// Where the Keyframe memory comes from at deployment.
#[derive(Clone, Copy)]
pub struct KeyframeLoop<'a> {
    /// The labeler asked in the loop (unless `vlm` is given).
    pub labeler: &'a OracleLabelerConfig,
    /// The rule run on its answers.
    pub rule: &'a KeyframeConfig,
    /// A VLM asked in the loop instead of the oracle: what a policy trained on `openai` labels
    /// deploys with.
    pub vlm: Option<&'a InLoopVlm>,
}

impl KeyframeLoop<'_> {
    /// Ask every this many steps: the VLM's labeler's rate, else the oracle's.
    pub fn sample_rate(&self) -> usize {
        self.vlm.map_or(self.labeler.sample_rate, |v| v.sample_rate).max(1)
    }
}

/// A VLM behind an OpenAI-compatible server, asked the training labels' event question about
/// the camera's frame on the sampled steps of a Keyframe rollout.
pub struct InLoopVlm {
    client: VlmClient,
    prompts: PromptsConfig,
    /// The camera column shown to the model.
    pub camera: String,
    sample_rate: usize,
}

impl InLoopVlm {
    /// The client of `config` (the label stage's settings; no reply cache: a rollout's frames
    /// are new, and a cached reply would hide the VLM's time) with its prompts resolved.
    pub fn new(config: &OpenAiLabelerConfig) -> Result<Self> {
        let what = "keyframe: the VLM in the loop";
        let client = VlmClient::new(&ClientConfig { cache_dir: Default::default(), ..config.client.clone() }, 0, what)?;
        Ok(Self { client, prompts: config.prompts.resolve(what)?, camera: config.camera.clone(), sample_rate: config.sample_rate.max(1) })
    }

    /// The model's answers about each `(step, frame)`, asked one after another or all in
    /// flight at once; None for a reply that says neither yes nor no (the step stays
    /// unlabeled, as the label stage leaves such a frame).
    pub fn ask_all(&self, frames: &[(usize, RgbImage)], at_once: bool) -> Result<Vec<Option<bool>>> {
        let asked: Vec<(String, Vec<u8>)> =
            frames.iter().map(|(t, f)| (self.prompts.event_prompt(*t as i64), crate::sim::camera::encode_png(&f.pixels, f.width, f.height))).collect();
        let requests: Vec<ChatRequest> = asked.iter().map(|(prompt, png)| ChatRequest { prompt, png }).collect();
        let replies = if at_once { self.client.complete_all(&requests) } else { requests.iter().map(|r| self.client.complete(r)).collect() };
        replies.into_iter().map(|r| r.map(|reply| parse_yes_no(&reply))).collect()
    }
}

impl Deployment {
    /// Loads what `method` needs; `encoder` is the encoder run of a Wksp policy.
    pub fn for_method(method: &Method, encoder: Option<&Path>) -> Result<Self> {
        Ok(match method.memory() {
            Memory::Observations => Self::Observations,
            Memory::Keyframes => Self::Keyframe,
            Memory::WorkspaceTokens => {
                let run = encoder.ok_or_else(|| Error::Config(format!("a {} policy needs its encoder run (--encoder DIR)", method.name())))?;
                let training: EncoderTrainingConfig = read_json(&run.join("config.json"))?;
                let backbone = match (&training.input.tokens, &training.input.tokenizer) {
                    (None, _) => None,
                    (Some(tokens), None) => {
                        return Err(Error::Config(format!(
                            "{}: the encoder observes {tokens} but its dataset does not say which tokenize stage made them",
                            run.display()
                        )));
                    }
                    (Some(_), Some(tokenizer)) => Some((tokenizer.build_backbone()?, tokenizer.camera.clone())),
                };
                Self::Wksp { model: Box::new(WorkspaceModel::load(run)?), backbone }
            }
        })
    }

    /// The camera column a Wksp image encoder reads, if it reads one.
    pub fn camera(&self) -> Option<&str> {
        match self {
            Self::Wksp { backbone: Some((_, camera)), .. } => Some(camera),
            _ => None,
        }
    }

    /// The encoder's (token width, decoder slots), for a Wksp deployment.
    pub fn encoder_shape(&self) -> Option<(usize, usize)> {
        match self {
            Self::Wksp { model, .. } => Some((model.config.hidden, model.config.slots)),
            _ => None,
        }
    }

    /// A fresh memory for rollout `episode` of an evaluation seeded with `seed`.
    /// `labeler_seed` seeds a Keyframe memory's in-loop labeler; `encoder_cache: false` makes a
    /// Wksp memory re-encode the whole history at every step instead of extending the encoder's
    /// KV cache (the same tokens, at a cost quadratic in the episode's length: the paper's
    /// latency table's row without KV).
    pub fn start<'a>(
        &'a self,
        keyframe: KeyframeLoop<'a>,
        labeler_seed: u64,
        normalizers: &'a Normalizers,
        (seed, episode): (u64, i64),
        encoder_cache: bool,
    ) -> Result<Box<dyn RolloutMemory + 'a>> {
        Ok(match self {
            Self::Observations => Box::new(NoMemory),
            Self::Keyframe => Box::new(KeyframeMemory {
                state: KeyframeState::new(keyframe.rule),
                labeler: OracleLabelerConfig { seed: labeler_seed, ..keyframe.labeler.clone() },
                vlm: keyframe.vlm,
                sample_rate: keyframe.sample_rate(),
                rule: keyframe.rule,
                episode,
            }),
            Self::Wksp { model, backbone } => Box::new(WorkspaceMemory {
                model,
                backbone: backbone.as_ref().map(|(b, camera)| (b.as_ref(), camera.as_str())),
                normalizer: normalizers.token.as_ref().ok_or_else(|| Error::Internal("wksp policy without a token normalizer".into()))?,
                cache: encoder_cache.then(|| model.encoder.new_cache()),
                inputs: Vec::new(),
                z_rng: ChaCha8Rng::seed_from_u64(mix(seed, episode as u64, 3)),
                token: Vec::new(),
            }),
        })
    }
}

struct NoMemory;

impl RolloutMemory for NoMemory {
    fn observe(&mut self, _: &dyn Sensors, _: usize, _: &[f32], _: &mut History) -> Result<()> {
        Ok(())
    }
    fn recorded(&self) -> Result<Vec<FrameValue>> {
        Ok(Vec::new())
    }
}

/// The labeler (the oracle, or a VLM) answers on its sampled frames; the causal rule keeps its
/// FIFO.
struct KeyframeMemory<'a> {
    state: KeyframeState,
    labeler: OracleLabelerConfig,
    vlm: Option<&'a InLoopVlm>,
    /// Label every this many steps ([`KeyframeLoop::sample_rate`]).
    sample_rate: usize,
    rule: &'a KeyframeConfig,
    episode: i64,
}

impl KeyframeMemory<'_> {
    /// The labels of steps `t0..`: the VLM's answers (asked all at once) or the oracle's, on
    /// the sampled steps; None elsewhere. Nothing changes here, so a failure leaves the memory
    /// as it was.
    fn labels(&self, sensors: &[&dyn Sensors], t0: usize) -> Result<Vec<Option<bool>>> {
        let sampled = |i: usize| (t0 + i).is_multiple_of(self.sample_rate);
        match self.vlm {
            Some(vlm) => {
                let mut frames = Vec::new();
                for (i, s) in sensors.iter().enumerate().filter(|(i, _)| sampled(*i)) {
                    let t = t0 + i;
                    let frame = s
                        .frame(&vlm.camera)
                        .ok_or_else(|| Error::Config(format!("step {t}: a keyframe policy's VLM sees {}, but no such camera frame was given", vlm.camera)))?;
                    frames.push((t, frame));
                }
                let mut answers = vlm.ask_all(&frames, true)?.into_iter();
                Ok((0..sensors.len()).map(|i| if sampled(i) { answers.next().flatten() } else { None }).collect())
            }
            None => (0..sensors.len())
                .map(|i| {
                    let t = t0 + i;
                    if !sampled(i) {
                        return Ok(None);
                    }
                    let truth = sensors[i]
                        .event()
                        .ok_or_else(|| Error::Config(format!("step {t}: a keyframe policy needs the event answer on its labeler's sampled steps")))?;
                    Ok(Some(self.labeler.answer(truth, self.episode, t as i64)))
                })
                .collect(),
        }
    }
}

impl RolloutMemory for KeyframeMemory<'_> {
    fn observe(&mut self, sensors: &dyn Sensors, t: usize, raw: &[f32], history: &mut History) -> Result<()> {
        self.observe_chunk(&[sensors], t, &[raw], history)
    }
    fn observe_chunk(&mut self, sensors: &[&dyn Sensors], t0: usize, _: &[&[f32]], history: &mut History) -> Result<()> {
        for (i, label) in self.labels(sensors, t0)?.into_iter().enumerate() {
            self.state.push(self.rule, (t0 + i) as i64, label);
            history.memory.push(self.state.memory());
        }
        Ok(())
    }
    fn recorded(&self) -> Result<Vec<FrameValue>> {
        Ok(vec![FrameValue::Ints(self.state.memory())])
    }
}

/// The frozen encoder, run over each new step or chunk of steps.
struct WorkspaceMemory<'a> {
    model: &'a WorkspaceModel,
    backbone: Option<(&'a dyn Backbone, &'a str)>,
    normalizer: &'a crate::models::diffusion_policy::MinMax,
    /// The encoder's KV cache; None: re-encode the whole history at every call.
    cache: Option<Vec<KvCache>>,
    /// Without a cache: the encoder's inputs (observation, proprio, slot) of every chunk so far.
    inputs: Vec<[Tensor; 3]>,
    z_rng: ChaCha8Rng,
    /// This step's token, not normalized (what is recorded).
    token: Vec<f32>,
}

impl WorkspaceMemory<'_> {
    /// Encodes the steps whose observations are `raws` (and, for an image encoder, whose
    /// frames `sensors` give) with one backbone call and one encoder call.
    fn observe_steps(&mut self, sensors: &[&dyn Sensors], raws: &[&[f32]], history: &mut History) -> Result<()> {
        let model_err = |e: candle_core::Error| Error::Internal(format!("rollout: {e}"));
        let (n, width) = (raws.len(), raws.first().map_or(0, |r| r.len()));
        let state = Tensor::from_vec(raws.concat(), (1, n, width), &Device::Cpu).map_err(model_err)?;
        let obs = match (self.backbone, self.model.config.observation) {
            (Some((backbone, camera)), ObservationInput::Patches { patches, dim }) => {
                camera_tokens(sensors, backbone, camera, [patches, dim])?.unsqueeze(0).map_err(model_err)?
            }
            _ => state.clone(),
        };
        // A failed call leaves the memory as it was: the slot noise is drawn from a copy, and
        // the cache and the kept inputs change only once the encoder has run.
        let (model, mut z_rng) = (self.model, self.z_rng.clone());
        let (cache, inputs) = (&mut self.cache, &mut self.inputs);
        let encode = || -> candle_core::Result<(Vec<Vec<f32>>, ChaCha8Rng)> {
            let proprio = state.narrow(2, 0, model.config.proprio_dim)?.contiguous()?;
            let z = model.encoder.slot_inputs(1, n, |k| normals(&mut z_rng, k))?;
            let w = match cache {
                Some(cache) => {
                    let mut extended = cache.clone();
                    let w = model.encoder.step(&obs, &proprio, &z, &mut extended)?;
                    *cache = extended;
                    w
                }
                None => {
                    let all = |k: usize| Tensor::cat(&inputs.iter().map(|x| &x[k]).chain([[&obs, &proprio, &z][k]]).collect::<Vec<_>>(), 1);
                    let w = model.encoder.forward(&all(0)?, &all(1)?, &all(2)?, false)?;
                    inputs.push([obs, proprio, z]);
                    let steps = w.dim(1)?;
                    w.narrow(1, steps - n, n)?
                }
            };
            Ok((w.squeeze(0)?.to_vec2::<f32>()?, z_rng))
        };
        let (tokens, z_rng) = encode().map_err(model_err)?;
        self.z_rng = z_rng;
        for token in &tokens {
            history.tokens.push(self.normalizer.normalize(token));
        }
        self.token = tokens.last().cloned().unwrap_or_default();
        Ok(())
    }
}

impl RolloutMemory for WorkspaceMemory<'_> {
    fn observe(&mut self, sensors: &dyn Sensors, _: usize, raw: &[f32], history: &mut History) -> Result<()> {
        self.observe_steps(&[sensors], &[raw], history)
    }
    fn observe_chunk(&mut self, sensors: &[&dyn Sensors], _: usize, raws: &[&[f32]], history: &mut History) -> Result<()> {
        self.observe_steps(sensors, raws, history)
    }
    fn recorded(&self) -> Result<Vec<FrameValue>> {
        let probabilities = recording::slot_probabilities(self.model, &self.token)?;
        let slots = if probabilities.len() == 1 { FrameValue::Float(probabilities[0]) } else { FrameValue::Floats(probabilities) };
        Ok(vec![FrameValue::Floats(self.token.clone()), slots])
    }
}

/// The patch tokens `[n, patches, dim]` of the current frames of `camera` that `sensors` (n of
/// them) give, in one backbone call; they must have the training data's `shape`.
pub(crate) fn camera_tokens(sensors: &[&dyn Sensors], backbone: &dyn Backbone, camera: &str, shape: [usize; 2]) -> Result<Tensor> {
    let frames = sensors
        .iter()
        .map(|s| s.frame(camera).ok_or_else(|| Error::Config(format!("the policy observes {camera} but no such camera frame was given"))))
        .collect::<Result<Vec<_>>>()?;
    let tokens = backbone.tokens(&frames)?;
    if tokens.dims() != [frames.len(), shape[0], shape[1]] {
        return Err(Error::Config(format!(
            "{camera} frames give {:?} tokens but the training data had {shape:?}: roll out at the demonstrations' image size",
            &tokens.dims()[1..]
        )));
    }
    Ok(tokens)
}
