//! The workspace encoder: its model ([`model::WorkspaceModel`]) and its trainer
//! ([`train::train_encoder`]).

pub mod model;
pub mod spill;
pub mod train;

pub use model::WorkspaceModel;
pub use train::*;
