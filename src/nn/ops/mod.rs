//! One module per WGSL file in `shaders/`, with the same name.

pub mod conv1d;
pub mod conv_transpose1d;
pub mod elementwise;
pub mod embed;
pub mod group_norm;
pub mod loss;
pub mod mish;
