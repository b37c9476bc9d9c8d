//! What the integration tests share: one GPU context per test binary, the CI config, and the
//! trained CI-sized stages, all through the library (not the command line).
#![allow(dead_code)] // each test binary uses its own subset

use adaplan::config::Config;
use adaplan::gpu::{GpuContext, GpuOptions};
use adaplan::pipeline::{self, RunDir};
use std::path::Path;
use std::sync::OnceLock;

/// The test binary's context on the default adapter (lavapipe on CI).
pub fn gpu() -> &'static GpuContext {
    static CTX: OnceLock<GpuContext> = OnceLock::new();
    CTX.get_or_init(|| GpuContext::new(&GpuOptions::default()).expect("a GPU adapter"))
}

pub const CI_CONFIG: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/configs/ci.toml");

/// configs/ci.toml with `sets` applied.
pub fn ci_config(sets: &[&str]) -> Config {
    let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
    Config::load(Some(Path::new(CI_CONFIG)), &sets).expect("configs/ci.toml loads")
}

/// Trains every model stage (expert, dataset, diffusion, ensemble, bc) of `cfg` into `run`.
pub fn train_stages(cfg: &Config, run: &RunDir) {
    pipeline::expert::train(cfg, run).unwrap();
    pipeline::dataset::generate_dataset(cfg, run, None).unwrap();
    pipeline::diffusion::train(&[gpu()], cfg, run, false).unwrap();
    pipeline::ensemble::train(gpu(), cfg, run).unwrap();
    pipeline::bc::train(gpu(), cfg, run).unwrap();
}
