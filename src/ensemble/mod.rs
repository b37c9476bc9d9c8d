//! The inverse-dynamics ensemble stage: training on dataset pairs.

pub mod train;

use std::path::{Path, PathBuf};

/// Where the ensemble stage keeps its files.
pub struct EnsemblePaths {
    pub dir: PathBuf,
}

impl EnsemblePaths {
    pub fn new(run_dir: &Path) -> EnsemblePaths {
        EnsemblePaths {
            dir: run_dir.join("ensemble"),
        }
    }
    pub fn model(&self) -> PathBuf {
        self.dir.join("ensemble.safetensors")
    }
    pub fn report(&self) -> PathBuf {
        self.dir.join("report.json")
    }
}
