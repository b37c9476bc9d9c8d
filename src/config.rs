//! Experiment configs: TOML files under `configs/`, overridden by `--set section.key=value`.
//!
//! Every struct denies unknown keys, and every field has a default, so a config names only
//! what differs. Errors name the file, the key path and what was expected.

use anyhow::{Context, Result, anyhow, bail};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The whole experiment. Each stage owns its section's type.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// Run name: models go to `runs/<name>/` (or `--out`), the report to `results/<name>/`
    /// (or `--results`). Default: "default".
    pub name: String,
    /// Master seed: every random stream of the run derives from it. Default: 0.
    pub seed: u64,
    /// The compute device.
    pub gpu: GpuConfig,
    /// The highway environment: `preset` ("highway-v0", "highway-fast-v0", "paper") plus any
    /// highway-env key over it (docs/simulator.md).
    #[serde(deserialize_with = "crate::sim::config::deserialize_section")]
    pub env: crate::sim::EnvConfig,
    /// The PPO expert.
    pub expert: crate::expert::ppo::ExpertConfig,
    /// The offline dataset.
    pub data: crate::data::DataConfig,
    /// The inverse-dynamics ensemble.
    pub ensemble: crate::ensemble::train::EnsembleConfig,
    /// The diffusion planner's model, training and sampling.
    pub diffusion: crate::diffusion::DiffusionConfig,
    /// The planners.
    pub plan: crate::eval::config::PlanConfig,
    /// Evaluation and sweeps.
    pub eval: crate::eval::config::EvalConfig,
}

impl Default for Config {
    fn default() -> Self {
        Self {
            name: "default".into(),
            seed: 0,
            gpu: GpuConfig::default(),
            env: Default::default(),
            expert: Default::default(),
            data: Default::default(),
            ensemble: Default::default(),
            diffusion: Default::default(),
            plan: Default::default(),
            eval: Default::default(),
        }
    }
}

/// `[gpu]`: the adapter itself is chosen from the environment (`WGPU_BACKEND`,
/// `WGPU_ADAPTER_NAME`), see docs/kernels.md.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct GpuConfig {
    /// Longest wait for one GPU submission before it counts as a hang, seconds. Default: 120.
    pub poll_timeout_s: f64,
    /// Time each kernel family's variants on the shapes a run meets and keep the fastest, cached
    /// per adapter under the user's cache directory (docs/kernels.md). Results do not depend on
    /// it. Default: true.
    pub autotune: bool,
    /// Seconds tuning may spend on one shape; candidates not yet tried then are left out (and
    /// listed in the cache file). A candidate far slower than the default is dropped after one
    /// run whatever this says. Default: 5.
    pub tune_budget_s: f64,
    /// Use the kernel choices shipped for known adapters (src/gpu/tune/shipped.json: the main
    /// job's shapes, measured on Mesa lavapipe) where the cache has none, instead of measuring
    /// them. Results do not depend on it. Default: true.
    pub shipped_choices: bool,
    /// GPU contexts that run a stage's independent jobs at once (the planners of an
    /// evaluation, the ensemble and bc trainings beside the diffusion one): 0 picks 2 on a
    /// software adapter with 2 or more cores, 1 on a GPU (src/gpu/lanes.rs). Results do not
    /// depend on it. Default: 0.
    pub lanes: usize,
}

impl Default for GpuConfig {
    fn default() -> Self {
        Self {
            poll_timeout_s: 120.0,
            autotune: true,
            tune_budget_s: 5.0,
            shipped_choices: true,
            lanes: 0,
        }
    }
}

impl GpuConfig {
    /// The run's GPU contexts, opened on first use: one, and `lanes` in all where a stage
    /// asks for every lane.
    pub fn lanes(&self) -> crate::gpu::lanes::LazyLanes {
        crate::gpu::lanes::LazyLanes::new(self.options(), self.lanes)
    }

    pub fn options(&self) -> crate::gpu::GpuOptions {
        crate::gpu::GpuOptions {
            poll_timeout: std::time::Duration::from_secs_f64(self.poll_timeout_s),
            autotune: self.autotune,
            tune_budget: std::time::Duration::from_secs_f64(self.tune_budget_s),
            shipped_choices: self.shipped_choices.then_some(crate::gpu::tune::SHIPPED),
            ..Default::default()
        }
    }
}

/// Parses one override's value as TOML (numbers, booleans, arrays, quoted strings); anything
/// that is not TOML is taken as a bare string.
fn parse_value(raw: &str) -> toml::Value {
    match toml::from_str::<toml::Table>(&format!("v = {raw}")) {
        Ok(mut t) => t.remove("v").unwrap_or(toml::Value::String(raw.into())),
        Err(_) => toml::Value::String(raw.into()),
    }
}

/// Applies `section.key=value` to a TOML tree.
pub fn apply_set(root: &mut toml::Table, set: &str) -> Result<()> {
    let (path, raw) = set
        .split_once('=')
        .ok_or_else(|| anyhow!("--set {set:?}: expected section.key=value"))?;
    let path = path.trim();
    let keys: Vec<&str> = path.split('.').collect();
    if keys.iter().any(|k| k.is_empty()) {
        bail!("--set {set:?}: empty key in `{path}`");
    }
    let mut table = root;
    for k in &keys[..keys.len() - 1] {
        let entry = table
            .entry(k.to_string())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()));
        table = entry
            .as_table_mut()
            .ok_or_else(|| anyhow!("--set {set:?}: `{k}` is a value, not a section"))?;
    }
    table.insert(keys[keys.len() - 1].to_string(), parse_value(raw.trim()));
    Ok(())
}

impl Config {
    /// Reads `path` (or the defaults when `None`), applies the overrides, checks every key and
    /// value.
    pub fn load(path: Option<&Path>, sets: &[String]) -> Result<Config> {
        let source = path.map_or("defaults".to_string(), |p| p.display().to_string());
        let mut table = match path {
            Some(p) => {
                let text = std::fs::read_to_string(p)
                    .with_context(|| format!("config file {}: cannot read", p.display()))?;
                toml::from_str::<toml::Table>(&text)
                    .map_err(|e| anyhow!("config file {}: {e}", p.display()))?
            }
            None => toml::Table::new(),
        };
        for s in sets {
            apply_set(&mut table, s)?;
        }
        Self::from_table(table, &source)
    }

    pub fn from_table(table: toml::Table, source: &str) -> Result<Config> {
        let cfg: Config =
            serde_path_to_error::deserialize(toml::Value::Table(table)).map_err(|e| {
                let key = e.path().to_string();
                // toml appends "\nin `section`"; the path already says where.
                let msg = e.into_inner().to_string();
                let msg = msg.lines().next().unwrap_or_default().to_string();
                // Sections that resolve themselves (`[env]`) already name the full key.
                if msg.starts_with("key `") {
                    anyhow!("config {source}: {msg}")
                } else {
                    anyhow!("config {source}: key `{key}`: {msg}")
                }
            })?;
        cfg.validate()
            .map_err(|e| anyhow!("config {source}: {e}"))?;
        Ok(cfg)
    }

    /// Value checks that serde's types cannot express.
    pub fn validate(&self) -> Result<()> {
        let t = self.gpu.poll_timeout_s;
        if !(t.is_finite() && t > 0.0) {
            bail!("key `gpu.poll_timeout_s`: must be a positive number of seconds, got {t}");
        }
        let b = self.gpu.tune_budget_s;
        if !(b.is_finite() && b >= 0.0) {
            bail!("key `gpu.tune_budget_s`: must be a number of seconds >= 0, got {b}");
        }
        self.expert.validate()?;
        self.data.validate()?;
        self.ensemble.validate()?;
        self.diffusion.validate()?;
        self.plan.validate()?;
        self.check_warm_starts()?;
        self.eval.validate()?;
        if self.name.is_empty() || self.name.contains(['/', '\\']) {
            bail!(
                "key `name`: must be a non-empty file name, got {:?}",
                self.name
            );
        }
        Ok(())
    }

    /// Warm replans take 1 to K of the DDPM sampler's steps.
    fn check_warm_starts(&self) -> Result<()> {
        let mut warm: Vec<usize> = self
            .plan
            .kinds()?
            .iter()
            .map(|s| s.warm_start_steps)
            .collect();
        warm.extend(&self.plan.sweep_warm);
        warm.push(self.plan.warm_start_steps);
        let Some(&most) = warm.iter().max().filter(|&&w| w > 0) else {
            return Ok(());
        };
        let k = self.diffusion.k;
        if most > k {
            bail!(
                "key `plan.warm_start_steps` (or a planner's warm=, or `plan.sweep_warm`): {most} steps, but a chain has K = diffusion.k = {k}"
            );
        }
        if self.diffusion.sampler != crate::diffusion::sample::SamplerKind::Ddpm {
            bail!("key `plan.warm_start_steps`: warm replans need diffusion.sampler = \"ddpm\"");
        }
        Ok(())
    }

    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("config types always serialise")
    }

    /// Writes `config.resolved.toml` into `dir`: the exact settings behind an output.
    pub fn write_resolved(&self, dir: &Path) -> Result<()> {
        crate::util::fsx::write_atomic(&dir.join("config.resolved.toml"), self.to_toml().as_bytes())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every shipped config loads and validates; the record is the main job's recipe with
    /// more episodes (its step's windows in one batch).
    #[test]
    fn every_config_in_configs_loads_and_the_record_is_the_main_jobs_recipe() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs");
        let mut n = 0;
        for entry in std::fs::read_dir(&dir).unwrap() {
            let p = entry.unwrap().path();
            if p.extension().is_some_and(|e| e == "toml") {
                Config::load(Some(&p), &[]).unwrap_or_else(|e| panic!("{e:#}"));
                n += 1;
            }
        }
        assert!(n >= 6, "{n} configs in {}", dir.display());
        let quick = Config::load(Some(&dir.join("quick.toml")), &[]).unwrap();
        let record = Config::load(Some(&dir.join("record.toml")), &[]).unwrap();
        assert_eq!(record.eval.episodes, 500);
        // The record keeps one batch of 32 a step (its models were made so); the main job
        // splits the same 32 windows into micro-batches for its two lanes.
        let (r, q) = (&record.diffusion, &quick.diffusion);
        assert_eq!(r.batch_size * r.grad_accum, q.batch_size * q.grad_accum);
        let split_as_quick = crate::diffusion::DiffusionConfig {
            batch_size: q.batch_size,
            grad_accum: q.grad_accum,
            ..r.clone()
        };
        assert_eq!(
            (&record.env, &record.expert, &record.data, &split_as_quick),
            (&quick.env, &quick.expert, &quick.data, q)
        );
        assert_eq!(
            (&record.ensemble, &record.plan),
            (&quick.ensemble, &quick.plan)
        );
    }

    #[test]
    fn defaults_round_trip() {
        let c = Config::default();
        let back: Config = toml::from_str(&c.to_toml()).unwrap();
        assert_eq!(c, back);
    }

    #[test]
    fn set_overrides_and_types() {
        let c = Config::load(
            None,
            &[
                "seed=7".into(),
                "eval.kernel_profile=false".into(),
                "name=run1".into(),
            ],
        )
        .unwrap();
        assert_eq!(c.seed, 7);
        assert!(!c.eval.kernel_profile);
        assert_eq!(c.name, "run1");
    }

    #[test]
    fn unknown_key_is_named() {
        let e = Config::load(None, &["gpu.bogus=1".into()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("gpu.bogus"), "{e}");
        assert!(!e.contains('\n'), "one line: {e}");
    }

    #[test]
    fn wrong_type_is_named() {
        let e = Config::load(None, &["seed=\"x\"".into()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("`seed`"), "{e}");
    }

    #[test]
    fn bad_value_is_named() {
        let e = Config::load(None, &["gpu.poll_timeout_s=nan".into()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("gpu.poll_timeout_s"), "{e}");
    }

    #[test]
    fn env_section_takes_a_preset_and_overrides() {
        let c = Config::load(
            None,
            &["env.preset=paper".into(), "env.lanes_count=3".into()],
        )
        .unwrap();
        assert_eq!((c.env.vehicles_count, c.env.lanes_count), (200, 3));
        let back = Config::from_table(toml::from_str(&c.to_toml()).unwrap(), "round trip").unwrap();
        assert_eq!(back, c);
        let e = Config::load(None, &["env.vehicle_count=3".into()])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("key `env.vehicle_count`") && !e.contains('\n'),
            "{e}"
        );
        let e = Config::load(None, &["env.observation.order=shuffled".into()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("env.observation.order"), "{e}");
        assert_eq!(Config::default().env.preset, "highway-v0");
    }

    #[test]
    fn file_errors_name_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("x.toml");
        std::fs::write(&p, "seed = 1\n[gpu]\nprofil = true\n").unwrap();
        let e = Config::load(Some(&p), &[]).unwrap_err().to_string();
        assert!(e.contains("x.toml") && e.contains("gpu.profil"), "{e}");
        let e = Config::load(Some(&dir.path().join("missing.toml")), &[]).unwrap_err();
        assert!(format!("{e:#}").contains("missing.toml"), "{e:#}");
    }
}
