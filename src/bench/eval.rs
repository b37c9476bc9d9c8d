//! End to end: `adaplan run` on configs/ci.toml (every stage at toy sizes: expert, dataset,
//! diffusion, ensemble, then the planners' evaluation), and the wall-clock per planner per 1000
//! env steps that the evaluation measured itself (`metrics.json`: simulation, gate, sampling
//! and the rest of the loop). adaplan only: nothing in Python runs this whole loop.

use super::ab::Timing;
use super::report::{Row, Side};
use anyhow::{Context, Result, bail};
use std::path::Path;

/// Rows from an evaluation's `metrics.json` (`{"planners": [...], "paired": [...]}`, each
/// planner with `planner` and `wall_ms_per_step`).
pub fn rows_from_metrics(json: &str, what: &str, config: &str) -> Result<Vec<Row>> {
    let v: serde_json::Value =
        serde_json::from_str(json).with_context(|| format!("{what}: not JSON"))?;
    let Some(list) = v["planners"].as_array().filter(|l| !l.is_empty()) else {
        bail!("{what}: expected a non-empty array of planner metrics under `planners`");
    };
    list.iter()
        .map(|m| {
            let (Some(p), Some(ms)) = (m["planner"].as_str(), m["wall_ms_per_step"].as_f64())
            else {
                bail!("{what}: an entry without `planner` / `wall_ms_per_step`: {m}");
            };
            Ok(Row {
                family: "end to end".into(),
                case: format!("`adaplan eval`, planner {p} ({config}, one evaluation)"),
                unit: "env steps".into(),
                flops_per_unit: None,
                // ms per step x 1000 steps = seconds per 1000 steps
                adaplan: Side {
                    timing: Timing::from_samples(vec![ms])?,
                    work: 1000.0,
                },
                reference: None,
                check: None,
            })
        })
        .collect()
}

/// Runs the pipeline on `config` into `work` and reads its evaluation's timings.
pub fn rows(work: &Path, config: &Path) -> Result<Vec<Row>> {
    if !config.exists() {
        bail!(
            "{}: no such config (run from the checkout)",
            config.display()
        );
    }
    let cfg = crate::config::Config::load(Some(config), &[])?;
    let run = crate::pipeline::RunDir::new(work.join("e2e-run"), work.join("e2e-results"));
    crate::pipeline::run(&cfg, &run, None).context("end to end: the pipeline on its config")?;
    let arg = |p: &Path| p.display().to_string();
    let path = run.results.join("metrics.json");
    let json =
        std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    rows_from_metrics(&json, &arg(&path), &arg(config))
}
