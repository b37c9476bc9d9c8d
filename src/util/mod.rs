//! Small helpers shared by every stage.

pub mod digest;
pub mod fsx;
pub mod progress;
pub mod rng;
pub mod safetensors;
