//! The data stages, one per file or folder, each a validated plan node ([`crate::core::op::Stage`])
//! with a pure core ([`crate::core::op::BatchOp`]): collect expert demonstrations, tokenize
//! frames into patch tokens, label events (oracle or VLM) and points, post-process events,
//! build salient sets, and encode workspace tokens with a trained encoder.

pub mod collect;
pub mod encode;
pub mod events;
pub mod label;
pub mod salient;
pub mod tokenize;
