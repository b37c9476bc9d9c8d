//! Shader unit tests: naga validation of every WGSL file (no device needed), then one module
//! per op family that runs the kernel on the selected adapter (lavapipe in CI) and compares it
//! with an independent reference.

mod activation;
mod common;
mod conv1d;
mod conv_norm;
mod conv_transpose1d;
mod cpu_ref;
mod ddpm;
mod ddpm_schedule;
mod elementwise;
mod embed;
mod ensemble;
mod fixture_check;
mod fma_probe;
mod group_norm;
mod linear;
mod loss;
mod mish;
mod mlp_ensemble;
mod naga_validate;
mod optim;
mod runtime;
mod sampler;
mod softmax_ce;
mod tune;
mod unet;
mod verify_fixtures;
