//! One module per WGSL file in `shaders/`, with the same name.

pub mod activation;
pub mod ddpm;
pub mod elementwise;
pub mod ensemble;
pub mod linear;
pub mod optim;
pub mod softmax_ce;
