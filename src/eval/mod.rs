//! Evaluation: episodes played by a planner, the paper's metrics and ours.

pub mod compare;
pub mod config;
pub mod episodes;
pub mod fidelity;
pub mod metrics;
pub mod paired;
pub mod row_replay;
pub mod shard;
pub mod suite;
pub mod watch;
