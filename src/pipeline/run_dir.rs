//! Where a run's files live: the models under `runs/<name>/` and the report under
//! `results/<name>/`. Every stage folder is named here and nowhere else; each stage's own
//! file names stay with the stage (`ExpertPaths`, `DataPaths`, ...).

use crate::bc::BcPaths;
use crate::config::Config;
use crate::data::DataPaths;
use crate::diffusion::train::DiffusionPaths;
use crate::ensemble::EnsemblePaths;
use crate::expert::train::ExpertPaths;
use std::path::{Path, PathBuf};

#[derive(Clone, Debug, PartialEq)]
pub struct RunDir {
    /// Models, data and the stage markers (`runs/<name>/` by default).
    pub models: PathBuf,
    /// The report (`results/<name>/` by default).
    pub results: PathBuf,
}

impl RunDir {
    pub fn new(models: impl Into<PathBuf>, results: impl Into<PathBuf>) -> RunDir {
        RunDir {
            models: models.into(),
            results: results.into(),
        }
    }

    /// `runs/<name>` and `results/<name>`, each unless given.
    pub fn for_config(cfg: &Config, models: Option<&Path>, results: Option<&Path>) -> RunDir {
        let or = |p: Option<&Path>, root: &str| {
            p.map_or_else(|| Path::new(root).join(&cfg.name), Path::to_path_buf)
        };
        RunDir::new(or(models, "runs"), or(results, "results"))
    }

    pub fn expert(&self) -> ExpertPaths {
        ExpertPaths::new(&self.models)
    }
    pub fn data(&self) -> DataPaths {
        DataPaths::new(&self.models)
    }
    pub fn diffusion(&self) -> DiffusionPaths {
        DiffusionPaths::new(&self.models)
    }
    pub fn ensemble(&self) -> EnsemblePaths {
        EnsemblePaths::new(&self.models)
    }
    pub fn bc(&self) -> BcPaths {
        BcPaths::new(&self.models)
    }
    /// The skip markers of `adaplan run` (never committed: a fresh clone runs its own stages).
    pub fn markers(&self) -> PathBuf {
        self.models.join("stages")
    }
    /// The evaluation's and the sweep's own folders (their `stage.json` records the key).
    pub fn eval_record(&self) -> PathBuf {
        self.results.join("eval")
    }
    pub fn sweep_record(&self) -> PathBuf {
        self.results.join("sweep")
    }
    /// What `adaplan run` did: its stage times and revision.
    pub fn run_record(&self) -> PathBuf {
        self.results.join("run.json")
    }
    pub fn table(&self) -> PathBuf {
        self.results.join("table.md")
    }
    /// `adaplan render planner`'s drawings.
    pub fn render(&self) -> PathBuf {
        self.results.join("render")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_follow_the_config_name_and_overrides_win() {
        let cfg = Config {
            name: "q".into(),
            ..Config::default()
        };
        let d = RunDir::for_config(&cfg, None, None);
        assert_eq!(d, RunDir::new("runs/q", "results/q"));
        let d = RunDir::for_config(&cfg, Some(Path::new("/m")), None);
        assert_eq!(d, RunDir::new("/m", "results/q"));
        assert_eq!(
            d.ensemble().model(),
            Path::new("/m/ensemble/ensemble.safetensors")
        );
        assert_eq!(d.markers(), Path::new("/m/stages"));
    }
}
