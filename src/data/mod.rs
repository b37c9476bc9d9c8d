//! The offline dataset the expert writes, and the per-dimension normaliser fitted on it.

pub mod dataset;
pub mod generate;
pub mod normalizer;
pub mod spread;

pub use config::DataConfig;

pub mod config;

use std::path::{Path, PathBuf};

/// Where the data stage keeps its files.
pub struct DataPaths {
    pub dir: PathBuf,
}

impl DataPaths {
    pub fn new(run_dir: &Path) -> DataPaths {
        DataPaths {
            dir: run_dir.join("data"),
        }
    }
    pub fn dataset(&self) -> PathBuf {
        self.dir.join("dataset.safetensors")
    }
    pub fn normalizer(&self) -> PathBuf {
        self.dir.join("normalizer.safetensors")
    }
}

/// The observation size `[env]` gives (rows x features of the Kinematics observation).
pub fn env_obs_dim(cfg: &crate::config::Config) -> anyhow::Result<usize> {
    let [rows, cols] = crate::sim::HighwayEnv::new(&cfg.env)?.obs_shape();
    Ok(rows * cols)
}

/// The run's dataset and normaliser, checked against each other and against the observation
/// the config's `[env]` produces, so a dataset made under another config is refused by name.
pub fn load_for(
    cfg: &crate::config::Config,
    run_dir: &Path,
) -> anyhow::Result<(dataset::Dataset, normalizer::Normalizer)> {
    let paths = DataPaths::new(run_dir);
    let ds = dataset::Dataset::load(&paths.dataset())?;
    let want = env_obs_dim(cfg)?;
    if ds.obs_dim != want {
        anyhow::bail!(
            "{}: observations of {} values, but the config's [env] observes {want} (vehicles_count x features); regenerate the data or fix the config",
            paths.dataset().display(),
            ds.obs_dim
        );
    }
    let norm = normalizer::Normalizer::load(&paths.normalizer())?;
    if norm.dim() != ds.obs_dim {
        anyhow::bail!(
            "{}: normaliser of {} dims for a dataset of {}",
            paths.normalizer().display(),
            norm.dim(),
            ds.obs_dim
        );
    }
    Ok((ds, norm))
}
