//! `adaplan train expert`: PPO on the configured highway environment, with a learning curve
//! (CSV + SVG), periodic checkpoints and the final policy, all written atomically.

use super::ppo::{CurveRow, Ppo};
use crate::config::Config;
use crate::report::plot::{Series, lines};
use crate::rollout::env::highway_envs;
use crate::util::fsx::write_atomic;
use anyhow::Result;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// Where the expert stage keeps its files.
pub struct ExpertPaths {
    pub dir: PathBuf,
}

impl ExpertPaths {
    pub fn new(run_dir: &Path) -> ExpertPaths {
        ExpertPaths {
            dir: run_dir.join("expert"),
        }
    }
    pub fn policy(&self) -> PathBuf {
        self.dir.join("policy.safetensors")
    }
    pub fn curve_csv(&self) -> PathBuf {
        self.dir.join("learning_curve.csv")
    }
    pub fn curve_svg(&self) -> PathBuf {
        self.dir.join("learning_curve.svg")
    }
}

fn write_curve(paths: &ExpertPaths, rows: &[CurveRow]) -> Result<()> {
    let mut csv = String::from(CurveRow::CSV_HEADER);
    csv.push('\n');
    for r in rows {
        csv += &r.csv();
        csv.push('\n');
    }
    write_atomic(&paths.curve_csv(), csv.as_bytes())?;
    let pts = |f: &dyn Fn(&CurveRow) -> f64| -> Vec<(f64, f64)> {
        rows.iter().map(|r| (r.timesteps as f64, f(r))).collect()
    };
    lines(
        &paths.curve_svg(),
        "PPO expert: mean episode return and length (last 100 episodes)",
        "environment steps",
        "value",
        &[
            Series::new("mean return", pts(&|r| r.mean_return)),
            Series::new("mean length", pts(&|r| r.mean_length)),
        ],
        false,
    )
}

/// Trains the expert and returns its learning curve.
pub fn train_expert(
    cfg: &Config,
    run_dir: &Path,
    mut on_row: impl FnMut(&CurveRow, usize, usize),
) -> Result<Vec<CurveRow>> {
    let e = &cfg.expert;
    let paths = ExpertPaths::new(run_dir);
    std::fs::create_dir_all(&paths.dir)?;
    cfg.write_resolved(&paths.dir)?;
    let envs = highway_envs(&cfg.env, e.n_envs)?;
    let mut ppo = Ppo::new(e, cfg.seed, envs)?;
    let per = e.n_envs * e.n_steps;
    let iterations = e.total_timesteps.div_ceil(per);
    let meta = || {
        HashMap::from([
            ("kind".to_string(), "ppo_policy".to_string()),
            (
                "env".to_string(),
                serde_json::to_string(&cfg.env).unwrap_or_default(),
            ),
            (
                "expert".to_string(),
                serde_json::to_string(e).unwrap_or_default(),
            ),
            ("seed".to_string(), cfg.seed.to_string()),
        ])
    };
    let mut rows = Vec::with_capacity(iterations);
    for it in 1..=iterations {
        let row = ppo.iterate();
        on_row(&row, it, iterations);
        rows.push(row);
        if e.checkpoint_every > 0 && it % e.checkpoint_every == 0 {
            ppo.policy.save(&paths.policy(), meta())?;
            write_curve(&paths, &rows)?;
        }
    }
    ppo.policy.save(&paths.policy(), meta())?;
    write_curve(&paths, &rows)?;
    Ok(rows)
}
