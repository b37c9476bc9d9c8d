//! The expert that makes the offline dataset: PPO on the vectorised simulator.
//!
//! The nets are small (25 -> 256 -> 256 -> 5), so they run on the CPU: at minibatch 64 a GPU
//! would spend more on dispatch and readback than on the math (docs/stages.md, "Expert and dataset").

pub mod evaluate;
pub mod mlp;
pub mod optim;
pub mod policy;
pub mod ppo;
pub mod shield;
pub mod train;
