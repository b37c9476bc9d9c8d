//! Shader unit tests: naga validation of every WGSL file (no device needed), then one module
//! per op family that runs the kernel on the selected adapter (lavapipe in CI) and compares it
//! with an independent reference.

mod common;
mod ddpm;
mod ddpm_schedule;
mod elementwise;
mod naga_validate;
mod runtime;
mod sampler;
