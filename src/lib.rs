//! adaplan: uncertainty-adaptive diffusion planning on a Rust highway simulator, with every
//! piece of network math in our own WGSL compute shaders.
//!
//! Data flows one way: `sim` -> `expert` -> `data` -> `diffusion` / `ensemble` -> `plan` ->
//! `eval` -> `report`; `pipeline` runs those stages over a run's folders, and `cli` only parses
//! arguments and calls it. Network math goes through `gpu` (device, tensors, pipelines,
//! timing) and `nn` (ops and models built from them).

pub mod bc;
pub mod bench;
pub mod cli;
pub mod config;
pub mod data;
pub mod diffusion;
pub mod ensemble;
pub mod eval;
pub mod expert;
pub mod gpu;
pub mod nn;
pub mod pipeline;
pub mod plan;
pub mod report;
pub mod rollout;
pub mod sim;
pub mod util;
