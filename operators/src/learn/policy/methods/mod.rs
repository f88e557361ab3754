//! The methods the paper compares, one file each, listed once in `methods!` below: the
//! registry from which the CLI, the pipeline configs and the experiments take their lists.
//!
//! A method says what the policy is conditioned on at step t ([`PolicyMethod::condition`],
//! read from a [`History`] the same way in training and in closed loop) and which memory its
//! history needs beyond observations ([`Memory`]): none, the Keyframe rule's FIFO (labeled in
//! the loop at deployment) or the frozen encoder's workspace tokens; and which steps' frames
//! its condition observes ([`PolicyMethod::observed_steps`]: what a baseline's learned image
//! pooler pools, [`super::ImagePooler`]). Training data, deployment
//! and recorded rollouts follow from the memory, so adding a method that uses one of the three
//! is this folder's one new file and its one line in `methods!`.

use serde::{Deserialize, Serialize};

use super::{Conditioning, History};

/// What a method's history holds beyond the observations.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Memory {
    /// Observations only.
    Observations,
    /// The Keyframe rule's FIFO of keyframe indices (`event.memory`; in the loop, the labeler
    /// and the causal rule).
    Keyframes,
    /// Frozen workspace tokens (`workspace.token`; in the loop, the encoder with its KV cache).
    WorkspaceTokens,
}

/// The knobs a method is built from, by the CLI (`--history-frames`, ...) or by an experiment
/// (which sizes them from its task); each method reads the ones it has.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MethodParams {
    /// History: observations in context.
    pub frames: usize,
    /// History: steps between them.
    pub stride: usize,
    /// Keyframe: FIFO slots in context.
    pub keyframes: usize,
}

impl Default for MethodParams {
    fn default() -> Self {
        Self { frames: 8, stride: 1, keyframes: 1 }
    }
}

/// One method: what it conditions on.
pub trait PolicyMethod {
    /// Its CLI name (also its `method` tag in run configs).
    const NAME: &'static str;
    /// One line for `--help`.
    const ABOUT: &'static str;
    /// What its history needs beyond observations.
    const MEMORY: Memory;
    /// The method with `params`.
    fn from_params(params: &MethodParams) -> Self;
    /// Checks its own parameters against `c`.
    fn validate(&self, c: &Conditioning) -> Result<(), String> {
        let _ = c;
        Ok(())
    }
    /// Width of the condition vector.
    fn cond_dim(&self, c: &Conditioning) -> usize;
    /// Appends the condition at step `t` of `history` (which holds steps 0..=t at least).
    fn condition(&self, c: &Conditioning, history: &History, t: usize, out: &mut Vec<f32>);
    /// Observations the condition reads, in its order ([`Self::observed_steps`]'s length).
    fn observation_slots(&self, c: &Conditioning) -> usize;
    /// Appends the step of each observation the condition at `t` reads, in its order (`None`:
    /// an empty slot): where a learned image pooler's features of those frames go.
    fn observed_steps(&self, c: &Conditioning, history: &History, t: usize, out: &mut Vec<Option<usize>>);
}

/// Appends the last `c.obs_horizon` observations up to `t`, oldest first: the recent context
/// every baseline ends with.
pub(crate) fn recent_observations(c: &Conditioning, history: &History, t: usize, out: &mut Vec<f32>) {
    for k in (0..c.obs_horizon).rev() {
        out.extend_from_slice(&history.obs[t.saturating_sub(k)]);
    }
}

/// Appends the steps of [`recent_observations`].
pub(crate) fn recent_steps(c: &Conditioning, t: usize, out: &mut Vec<Option<usize>>) {
    out.extend((0..c.obs_horizon).rev().map(|k| Some(t.saturating_sub(k))));
}

/// The registry: `Variant(file::Type)`, one line per method (it declares the file's module).
/// The variant's kebab-case name is the serde tag of run configs and must equal the type's
/// `NAME` (a test checks it).
macro_rules! methods {
    ($($variant:ident($module:ident::$ty:ident)),* $(,)?) => {
        $(
            mod $module;
            pub use $module::$ty;
        )*

        /// What a policy is conditioned on: one variant per method of the registry.
        #[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
        #[serde(rename_all = "kebab-case", tag = "method")]
        pub enum Method {
            $(
                #[doc = concat!("[`", stringify!($ty), "`].")]
                $variant($ty),
            )*
        }

        impl Method {
            /// Every method's name and one-line description, in registry order.
            pub const ALL: &[(&str, &str)] = &[$((<$ty as PolicyMethod>::NAME, <$ty as PolicyMethod>::ABOUT)),*];

            /// The method named `name`, built from `params`.
            pub fn from_name(name: &str, params: &MethodParams) -> Result<Self, String> {
                $(if name == <$ty as PolicyMethod>::NAME {
                    return Ok(Self::$variant(<$ty as PolicyMethod>::from_params(params)));
                })*
                Err(format!("unknown method '{name}' (one of {})", Self::names().join(", ")))
            }

            /// Its CLI name.
            pub fn name(&self) -> &'static str {
                match self { $(Self::$variant(_) => <$ty as PolicyMethod>::NAME),* }
            }

            /// What its history needs beyond observations.
            pub fn memory(&self) -> Memory {
                match self { $(Self::$variant(_) => <$ty as PolicyMethod>::MEMORY),* }
            }

            pub(crate) fn validate(&self, c: &Conditioning) -> Result<(), String> {
                match self { $(Self::$variant(m) => m.validate(c)),* }
            }

            pub(crate) fn cond_dim(&self, c: &Conditioning) -> usize {
                match self { $(Self::$variant(m) => m.cond_dim(c)),* }
            }

            pub(crate) fn condition(&self, c: &Conditioning, history: &History, t: usize, out: &mut Vec<f32>) {
                match self { $(Self::$variant(m) => m.condition(c, history, t, out)),* }
            }

            pub(crate) fn observation_slots(&self, c: &Conditioning) -> usize {
                match self { $(Self::$variant(m) => m.observation_slots(c)),* }
            }

            pub(crate) fn observed_steps(&self, c: &Conditioning, history: &History, t: usize, out: &mut Vec<Option<usize>>) {
                match self { $(Self::$variant(m) => m.observed_steps(c, history, t, out)),* }
            }
        }
    };
}

methods! {
    VanillaDp(vanilla_dp::VanillaDp),
    HistoryDp(history_dp::HistoryDp),
    Keyframe(keyframe::Keyframe),
    Wksp(wksp::Wksp),
}

impl Method {
    /// Every method's name, in registry order.
    pub fn names() -> Vec<&'static str> {
        Self::ALL.iter().map(|(name, _)| *name).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_method_reads_back_the_run_configs_of_earlier_versions_and_its_tag_is_its_name() {
        for (text, method) in [
            (r#"{"method":"vanilla-dp"}"#, Method::VanillaDp(VanillaDp)),
            (r#"{"method":"history-dp","frames":4,"stride":2}"#, Method::HistoryDp(HistoryDp { frames: 4, stride: 2 })),
            (r#"{"method":"keyframe","keyframes":3}"#, Method::Keyframe(Keyframe { keyframes: 3 })),
            (r#"{"method":"wksp"}"#, Method::Wksp(Wksp)),
        ] {
            assert_eq!(serde_json::from_str::<Method>(text).unwrap(), method, "{text}");
            assert_eq!(serde_json::to_string(&method).unwrap(), text);
            assert_eq!(serde_json::to_value(&method).unwrap()["method"], method.name());
            assert_eq!(Method::from_name(method.name(), &MethodParams { frames: 4, stride: 2, keyframes: 3 }).unwrap(), method);
        }
        assert!(Method::from_name("nope", &MethodParams::default()).unwrap_err().contains("vanilla-dp, history-dp, keyframe, wksp"));
    }
}
