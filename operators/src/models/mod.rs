//! The learning core's models: candle layers with gradients everywhere ([`transformer`]), the
//! workspace encoder and set decoder ([`workspace`]) with its image pooler
//! ([`attention_pool`]), exact assignment for the set loss ([`matching`]) and the diffusion
//! noise schedule ([`noise_scheduler`]).

pub mod attention_pool;
pub mod conv;
pub mod diffusion_policy;
pub mod ema;
pub mod flash_attention;
pub mod fused;
pub mod linear;
pub mod matching;
pub mod noise_scheduler;
pub mod optim;
pub mod seeded_init;
pub mod transformer;
pub mod unet;
pub mod workspace;
