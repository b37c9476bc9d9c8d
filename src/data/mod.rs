//! The offline dataset the expert writes, and the per-dimension normaliser fitted on it.

pub mod dataset;
pub mod generate;
pub mod normalizer;
