//! `adaplan bench all`: adaplan beside the tools people would use instead (highway-env for the
//! simulator, eager PyTorch for the networks), on the same machine in one run, the two sides'
//! repetitions alternating. One file per case family; `py` drives the Python side
//! (bench/worker.py), `report` writes results/bench.md and bench.json.

pub mod ab;
pub mod ensemble;
pub mod eval;
pub mod flops;
pub mod kernels;
pub mod plan;
pub mod probe;
pub mod py;
pub mod report;
pub mod run;
pub mod sim;
pub mod unet;
mod unet_lanes;

pub use ab::{Timing, alternate};
pub use plan::Plan;
pub use report::{Report, Row};
