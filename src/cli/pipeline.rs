//! `adaplan run`: every stage in order (expert -> dataset -> diffusion -> ensemble -> eval ->
//! sweep -> report). A stage is skipped only when its marker records the same key: the config
//! sections it depends on, the content digests of its input folders and the stage format. The
//! markers live in the run folder (`runs/<name>/stages/`, never committed), so results committed
//! from another machine are a record and never make a fresh clone skip its own evaluation;
//! `results/<name>/{eval,sweep}/stage.json` keep the key they were made with, for the record.
//! Diffusion training resumes from its checkpoint.

use super::evaluate::{EvalArgs, eval_stage, sweep_stage};
use crate::config::Config;
use crate::util::digest;
use anyhow::Result;
use serde_json::{Map, Value, json};
use std::path::{Path, PathBuf};

/// Bumped when what a stage writes changes shape, so old markers stop matching.
const STAGE_FORMAT: u32 = 2;

fn read_json(path: &Path) -> Option<Value> {
    std::fs::read_to_string(path)
        .ok()
        .and_then(|s| serde_json::from_str::<Value>(&s).ok())
}

fn write_json(path: &Path, v: &Value) -> Result<()> {
    if let Some(d) = path.parent() {
        std::fs::create_dir_all(d)?;
    }
    crate::util::fsx::write_atomic(path, serde_json::to_string_pretty(v)?.as_bytes())
}

/// The content digest of a finished stage's folder, for the keys of the stages that read it.
fn contents(dir: &Path) -> Result<Value> {
    Ok(json!(digest::stage(dir)?))
}

/// One `adaplan run`: where its markers go and how long each stage took.
struct Stages {
    markers: PathBuf,
    times: Map<String, Value>,
}

impl Stages {
    /// Runs `f` unless the marker of `short` records `key`; `dir` is the stage's folder (its
    /// `stage.json` is written as a record of the key).
    fn stage(
        &mut self,
        (short, name): (&str, &str),
        dir: &Path,
        key: Value,
        f: impl FnOnce() -> Result<()>,
    ) -> Result<()> {
        let key = json!({"format": STAGE_FORMAT, "stage": short, "key": key});
        let marker = self.markers.join(format!("{short}.json"));
        if read_json(&marker).is_some_and(|v| v == key) {
            eprintln!("== {name}: up to date ({}), skipped", dir.display());
            self.times.insert(short.to_string(), Value::Null);
            return Ok(());
        }
        eprintln!("== {name}");
        // A partial result made under another key (e.g. a half-trained model) is dropped, not
        // resumed; one made under this key is resumed by the stage itself.
        let started = dir.join("stage.started.json");
        if dir.exists() && read_json(&started).is_none_or(|v| v != key) {
            std::fs::remove_dir_all(dir)?;
        }
        std::fs::create_dir_all(dir)?;
        let _ = std::fs::remove_file(&marker);
        write_json(&started, &key)?;
        let t0 = std::time::Instant::now();
        f()?;
        write_json(&dir.join("stage.json"), &key)?;
        write_json(&marker, &key)?;
        let secs = t0.elapsed().as_secs_f64();
        eprintln!("== {name}: done in {secs:.1} s");
        self.times.insert(short.to_string(), json!(secs));
        Ok(())
    }
}

pub fn run(a: &EvalArgs) -> Result<()> {
    let cfg: Config = a.run.cfg.load()?;
    let dir = a.run.run_dir(&cfg);
    let results = a.results_dir(&cfg);
    let t0 = std::time::Instant::now();
    let mut st = Stages {
        markers: dir.join("stages"),
        times: Map::new(),
    };
    let k_expert = json!({"seed": cfg.seed, "env": cfg.env, "expert": cfg.expert});
    st.stage(
        ("expert", "expert (PPO)"),
        &dir.join("expert"),
        k_expert.clone(),
        || super::expert::train(&a.run),
    )?;
    let k_data = json!({"expert": k_expert, "data": cfg.data});
    let expert = contents(&dir.join("expert"))?;
    st.stage(
        ("dataset", "dataset"),
        &dir.join("data"),
        json!({"config": k_data, "expert": expert}),
        || super::data::gen_stage(&cfg, &dir, None),
    )?;
    let data = contents(&dir.join("data"))?;
    st.stage(
        ("diffusion", "diffusion training"),
        &dir.join("diffusion"),
        json!({"config": {"data": k_data, "diffusion": cfg.diffusion}, "data": data}),
        || super::diffusion::train_stage(&cfg, &dir, true),
    )?;
    st.stage(
        ("ensemble", "ensemble training"),
        &dir.join("ensemble"),
        json!({"config": {"data": k_data, "ensemble": cfg.ensemble}, "data": data}),
        || super::ensemble::train_stage(&cfg, &dir),
    )?;
    let episodes = a.episodes.unwrap_or(cfg.eval.episodes);
    let sweep_n = if cfg.eval.sweep_episodes > 0 {
        cfg.eval.sweep_episodes
    } else {
        episodes
    };
    // The evaluation reads the models by content: retrained models are always evaluated.
    let k_eval = json!({
        "config": {"data": k_data, "diffusion": cfg.diffusion, "ensemble": cfg.ensemble,
                   "plan": cfg.plan, "eval": cfg.eval},
        "models": {"data": data, "diffusion": contents(&dir.join("diffusion"))?,
                   "ensemble": contents(&dir.join("ensemble"))?},
        "results": results,
    });
    st.stage(
        ("evaluation", "evaluation"),
        &results.join("eval"),
        json!({"eval": k_eval, "episodes": episodes}),
        || eval_stage(&cfg, &dir, &results, episodes, None),
    )?;
    st.stage(
        ("sweep", "sweep"),
        &results.join("sweep"),
        json!({"eval": k_eval, "episodes": sweep_n}),
        || sweep_stage(&cfg, &dir, &results, sweep_n, None),
    )?;
    let secs = st.times;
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
    // The newcomer sees the result without opening a file.
    let table = std::fs::read_to_string(results.join("table.md"))?;
    println!(
        "\nTable 1 of `{}` ({}):\n\n{}",
        cfg.name,
        results.display(),
        table1_rows(&table)
    );
    Ok(())
}

/// The Table 1 block of a table.md: from its header row to the first line that is not a row.
fn table1_rows(md: &str) -> String {
    md.lines()
        .skip_while(|l| !l.starts_with("| Model | Mean Trajectory Length"))
        .take_while(|l| l.starts_with('|'))
        .map(|l| format!("{l}\n"))
        .collect()
}

#[cfg(test)]
mod tests {
    #[test]
    fn table1_rows_are_cut_from_the_report() {
        let md = "# Table 1\n\n| measure | plan |\n|---|---|\n| x | 1 |\n\n| Model | Mean Trajectory Length | n |\n|---|---|---|\n| continuous | 25.9 | 3 |\n\n### Where the time went\n\n| Model | sim s |\n";
        assert_eq!(
            super::table1_rows(md),
            "| Model | Mean Trajectory Length | n |\n|---|---|---|\n| continuous | 25.9 | 3 |\n"
        );
    }
}
