//! The stages of a run, in the order data flows: expert -> dataset -> diffusion / ensemble ->
//! evaluation -> sweep -> report. Each stage is one function over a config, a `RunDir` and,
//! for the stages that run network math, a `GpuContext`; `run` chains them on one context and
//! skips the stages whose inputs have not changed (`stage`). The command line (`cli`) only
//! parses arguments and calls these.

pub mod bc;
pub mod dataset;
pub mod diffusion;
pub mod ensemble;
pub mod evaluate;
pub mod expert;
pub mod render;
mod run;
pub mod run_dir;
pub mod stage;

pub use run::run;
pub use run_dir::RunDir;
