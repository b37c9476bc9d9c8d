//! Shader unit tests: naga validation of every WGSL file (no device needed), then one module
//! per op family that runs the kernel on the selected adapter (lavapipe in CI) and compares it
//! with an independent reference.

mod common;
mod elementwise;
mod naga_validate;
mod runtime;
