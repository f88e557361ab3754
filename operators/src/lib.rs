//! wksp stages: the dataset format, the operator contract and its dataflow adapters, tasks,
//! labelers and event post-processing, the models and their trainers.
//!
//! | folder | what it holds |
//! |---|---|
//! | [`core`] | error, schema names, batch helpers, the operator contract and its dataflow adapters |
//! | [`dataset`] | the LeRobot v3 layout: reader, writer, info, stats |
//! | [`stages`] | collect, tokenize, label, point, events, salient, encode |
//! | [`learn`] | the workspace encoder and its trainer, the policy, rollouts, run directories |
//! | [`models`] | candle layers, one per file |
//! | [`sim`], [`tasks`] | the Franka simulator and the tasks with their experts |
//! | [`vision`] | frozen backbones and patch lookup |
//!
//! Every stage is a core with no I/O ([`core::op::BatchOp`]) built by a validated plan node
//! ([`core::op::Stage`]); [`core::dataflow`] runs stages on timely workers, and
//! [`core::op::drive_episodes`] runs them in-process, as the reference.

pub mod core;
pub mod dataset;
pub mod learn;
pub mod models;
pub mod sim;
pub mod stages;
pub mod tasks;
pub mod vision;

pub use crate::core::error::{Error, Location, Result};
