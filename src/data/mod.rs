//! The offline dataset the expert writes, and the per-dimension normaliser fitted on it.

pub mod dataset;
pub mod generate;
pub mod normalizer;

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
