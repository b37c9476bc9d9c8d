//! Network math on the GPU: one host wrapper per shader file in `ops`.

pub mod mlp_ensemble;
pub mod ops;
