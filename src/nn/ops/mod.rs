//! One module per WGSL file in `shaders/`, with the same name.

pub mod ddpm;
pub mod elementwise;
