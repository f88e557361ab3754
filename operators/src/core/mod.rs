//! The contract every stage is written against: the error type, the frame schema's column
//! names, record-batch helpers, the operator contract ([`op::BatchOp`], [`op::Stage`]) and its
//! timely adapters ([`dataflow`]).

pub mod batch;
pub mod cluster;
pub mod dataflow;
pub mod error;
pub mod lock;
pub mod op;
pub mod schema;
