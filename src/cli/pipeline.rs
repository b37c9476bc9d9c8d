//! `adaplan run`: every stage in order (expert -> dataset -> diffusion -> ensemble -> eval ->
//! sweep -> report). A stage is skipped when its folder holds a `stage.json` whose key (the
//! config sections it depends on) matches; diffusion training resumes from its checkpoint.

use super::evaluate::{EvalArgs, eval_stage, sweep_stage};
use crate::config::Config;
use anyhow::Result;
use serde_json::{Map, Value, json};
use std::path::Path;

fn done(dir: &Path, key: &Value) -> bool {
    std::fs::read_to_string(dir.join("stage.json"))
        .ok()
        .and_then(|s| serde_json::from_str::<Value>(&s).ok())
        .is_some_and(|v| &v == key)
}

fn mark(dir: &Path, key: &Value) -> Result<()> {
    crate::util::fsx::write_atomic(
        &dir.join("stage.json"),
        serde_json::to_string_pretty(key)?.as_bytes(),
    )
}

/// Runs `f` unless `dir/stage.json` already records `key`, and records in `times` under
/// `short` its seconds (null when skipped).
fn stage(
    times: &mut Map<String, Value>,
    (short, name): (&str, &str),
    dir: &Path,
    key: &Value,
    f: impl FnOnce() -> Result<()>,
) -> Result<()> {
    if done(dir, key) {
        eprintln!("== {name}: up to date ({}), skipped", dir.display());
        times.insert(short.to_string(), Value::Null);
        return Ok(());
    }
    eprintln!("== {name}");
    // A partial result made under another config (e.g. a half-trained model) is dropped, not
    // resumed; one made under this config is resumed by the stage itself.
    let started = dir.join("stage.started.json");
    let same_start = std::fs::read_to_string(&started)
        .ok()
        .and_then(|s| serde_json::from_str::<Value>(&s).ok())
        .is_some_and(|v| &v == key);
    if dir.exists() && !same_start {
        std::fs::remove_dir_all(dir)?;
    }
    std::fs::create_dir_all(dir)?;
    crate::util::fsx::write_atomic(&started, serde_json::to_string_pretty(key)?.as_bytes())?;
    let t0 = std::time::Instant::now();
    f()?;
    std::fs::create_dir_all(dir)?;
    mark(dir, key)?;
    let secs = t0.elapsed().as_secs_f64();
    eprintln!("== {name}: done in {secs:.1} s");
    times.insert(short.to_string(), json!(secs));
    Ok(())
}

pub fn run(a: &EvalArgs) -> Result<()> {
    let cfg: Config = a.run.cfg.load()?;
    let dir = a.run.run_dir(&cfg);
    let results = a.results_dir(&cfg);
    let t0 = std::time::Instant::now();
    let k_expert = json!({"seed": cfg.seed, "env": cfg.env, "expert": cfg.expert});
    let k_data = json!({"expert": k_expert, "data": cfg.data});
    let k_diff = json!({"data": k_data, "diffusion": cfg.diffusion});
    let k_ens = json!({"data": k_data, "ensemble": cfg.ensemble});
    let k_eval =
        json!({"diffusion": k_diff, "ensemble": k_ens, "plan": cfg.plan, "eval": cfg.eval});
    let mut secs = Map::new();
    stage(
        &mut secs,
        ("expert", "expert (PPO)"),
        &dir.join("expert"),
        &k_expert,
        || super::expert::train(&a.run),
    )?;
    stage(
        &mut secs,
        ("dataset", "dataset"),
        &dir.join("data"),
        &k_data,
        || super::data::gen_stage(&cfg, &dir, None),
    )?;
    stage(
        &mut secs,
        ("diffusion", "diffusion training"),
        &dir.join("diffusion"),
        &k_diff,
        || super::diffusion::train_stage(&cfg, &dir, true),
    )?;
    stage(
        &mut secs,
        ("ensemble", "ensemble training"),
        &dir.join("ensemble"),
        &k_ens,
        || super::ensemble::train_stage(&cfg, &dir),
    )?;
    let episodes = a.episodes.unwrap_or(cfg.eval.episodes);
    let sweep_n = if cfg.eval.sweep_episodes > 0 {
        cfg.eval.sweep_episodes
    } else {
        episodes
    };
    stage(
        &mut secs,
        ("evaluation", "evaluation"),
        &results.join("eval"),
        &json!({"key": k_eval, "episodes": episodes}),
        || eval_stage(&cfg, &dir, &results, episodes),
    )?;
    stage(
        &mut secs,
        ("sweep", "sweep"),
        &results.join("sweep"),
        &json!({"key": k_eval, "episodes": sweep_n}),
        || sweep_stage(&cfg, &dir, &results, sweep_n),
    )?;
    // A rerun that skipped every stage keeps the record of the run that did the work.
    let ran = secs.values().any(|v| !v.is_null());
    if ran || !results.join("run.json").exists() {
        let summary = json!({
            "name": cfg.name,
            "git": crate::report::write::git_revision(),
            "wall_s": t0.elapsed().as_secs_f64(),
            "stage_s": secs,
            "run_dir": dir,
        });
        crate::util::fsx::write_atomic(
            &results.join("run.json"),
            serde_json::to_string_pretty(&summary)?.as_bytes(),
        )?;
    }
    cfg.write_resolved(&results)?;
    let n = crate::report::plot::rasterize_dir(&results)?;
    eprintln!(
        "== report: {}/table.md, sweep.md, {n} plots as *.svg and *.png",
        results.display()
    );
    Ok(())
}
