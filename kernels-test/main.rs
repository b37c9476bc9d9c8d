//! Shader unit tests: naga validation of every WGSL file (no device needed), then one module
//! per op family that runs the kernel on the selected adapter (lavapipe in CI) and compares it
//! with an independent reference.

mod activation;
mod common;
mod ddpm;
mod ddpm_schedule;
mod elementwise;
mod ensemble;
mod linear;
mod mlp_ensemble;
mod naga_validate;
mod optim;
mod runtime;
mod sampler;
mod softmax_ce;
