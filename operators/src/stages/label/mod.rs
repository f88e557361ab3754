//! Labelers: answers to a task's event question per sampled frame (and, for image tasks,
//! points), from which post-processing derives events.

pub mod openai;
pub mod oracle;
pub mod point;

pub use openai::{OpenAiLabelerConfig, OpenAiPointerConfig};
pub use oracle::{OracleLabeler, OracleLabelerConfig};
pub use point::{OraclePointerConfig, PointConfig, PointerConfig};

/// splitmix64 of three words: a counter-based random number, so that a frame's noise depends
/// only on (seed, episode, frame) and not on batch boundaries or worker count.
pub fn mix(a: u64, b: u64, c: u64) -> u64 {
    let mut z = a ^ b.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ c.wrapping_mul(0xc2b2_ae3d_27d4_eb4f);
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// A uniform number in [0, 1) from [`mix`].
pub fn uniform(a: u64, b: u64, c: u64) -> f64 {
    (mix(a, b, c) >> 11) as f64 / (1u64 << 53) as f64
}
