//! Network math on the GPU: one host wrapper per shader file in `ops`, and the models built
//! from them.

pub mod checkpoint;
pub mod mlp_ensemble;
pub mod ops;
pub mod unet;
pub mod verify;
