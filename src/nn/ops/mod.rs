//! One module per WGSL file in `shaders/`, with the same name.

pub mod activation;
pub mod conv1d;
pub mod conv_norm;
pub mod conv_transpose1d;
pub mod ddpm;
pub mod elementwise;
pub mod embed;
pub mod ensemble;
pub mod group_norm;
pub mod linear;
pub mod loss;
pub mod mish;
pub mod optim;
pub mod softmax_ce;
