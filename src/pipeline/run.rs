//! `adaplan run`: every stage in order (expert -> dataset -> diffusion -> ensemble -> bc ->
//! evaluation -> sweep -> report) on one GPU context, skipping the up-to-date ones.

use super::stage::{Markers, Stage, contents};
use super::{RunDir, bc, dataset, diffusion, ensemble, evaluate, expert};
use crate::config::Config;
use crate::gpu::GpuContext;
use anyhow::Result;
use serde_json::json;
use std::cell::OnceCell;

/// Bumped when the evaluation's or the sweep's reports change shape (3: paired statistics and
/// the n-plan fidelity table), so only those two stages rerun.
const REPORT_FORMAT: u32 = 3;

/// The one context of a run, made when the first stage that needs it runs (a run that skips
/// every stage opens no device).
struct LazyGpu<'a> {
    cfg: &'a Config,
    cell: OnceCell<GpuContext>,
}

impl LazyGpu<'_> {
    fn get(&self) -> Result<&GpuContext> {
        if self.cell.get().is_none() {
            let _ = self.cell.set(GpuContext::new(&self.cfg.gpu.options())?);
        }
        Ok(self.cell.get().expect("set above"))
    }
}

/// Runs the pipeline; `episodes` overrides `eval.episodes` for the evaluation (the sweep keeps
/// `eval.sweep_episodes` when set). Returns the report's Table 1 rows.
pub fn run(cfg: &Config, run: &RunDir, episodes: Option<u64>) -> Result<String> {
    let t0 = std::time::Instant::now();
    let gpu = LazyGpu {
        cfg,
        cell: OnceCell::new(),
    };
    let mut st = Markers::new(run.markers());
    let k_expert = json!({"seed": cfg.seed, "env": cfg.env, "expert": cfg.expert});
    st.run(
        Stage {
            id: "expert",
            name: "expert (PPO)",
            output: run.expert().dir,
            key: k_expert.clone(),
        },
        || expert::train(cfg, run),
    )?;
    let k_data = json!({"expert": k_expert, "data": cfg.data});
    st.run(
        Stage {
            id: "dataset",
            name: "dataset",
            output: run.data().dir,
            key: json!({"config": k_data, "expert": contents(&run.expert().dir)?}),
        },
        || dataset::generate_dataset(cfg, run, None),
    )?;
    let data = contents(&run.data().dir)?;
    st.run(
        Stage {
            id: "diffusion",
            name: "diffusion training",
            output: run.diffusion().dir,
            key: json!({"config": {"data": k_data, "diffusion": cfg.diffusion.training_key()},
                        "data": data}),
        },
        || diffusion::train(gpu.get()?, cfg, run, true),
    )?;
    st.run(
        Stage {
            id: "ensemble",
            name: "ensemble training",
            output: run.ensemble().dir,
            key: json!({"config": {"data": k_data, "ensemble": cfg.ensemble}, "data": data}),
        },
        || ensemble::train(gpu.get()?, cfg, run),
    )?;
    st.run(
        Stage {
            id: "bc",
            name: "bc training",
            output: run.bc().dir,
            key: json!({"config": {"data": k_data, "ensemble": cfg.ensemble}, "data": data}),
        },
        || bc::train(gpu.get()?, cfg, run),
    )?;
    let episodes = episodes.unwrap_or(cfg.eval.episodes);
    let sweep_n = cfg.eval.sweep_n(episodes);
    // The evaluation reads the models by content: retrained models are always evaluated.
    let k_eval = json!({
        "config": {"data": k_data, "diffusion": cfg.diffusion, "ensemble": cfg.ensemble,
                   "plan": cfg.plan, "eval": cfg.eval},
        "models": {"data": data, "diffusion": contents(&run.diffusion().dir)?,
                   "ensemble": contents(&run.ensemble().dir)?,
                   "bc": contents(&run.bc().dir)?},
        "results": run.results,
        "report_format": REPORT_FORMAT,
    });
    st.run(
        Stage {
            id: "evaluation",
            name: "evaluation",
            output: run.eval_record(),
            key: json!({"eval": k_eval, "episodes": episodes}),
        },
        || evaluate::evaluate(gpu.get()?, cfg, run, episodes, None),
    )?;
    st.run(
        Stage {
            id: "sweep",
            name: "sweep",
            output: run.sweep_record(),
            key: json!({"eval": k_eval, "episodes": sweep_n}),
        },
        || evaluate::sweep(gpu.get()?, cfg, run, sweep_n, None),
    )?;
    // A rerun that skipped every stage keeps the record of the run that did the work.
    if st.any_ran() || !run.run_record().exists() {
        let summary = json!({
            "name": cfg.name,
            "git": crate::report::write::git_revision(),
            "wall_s": t0.elapsed().as_secs_f64(),
            "stage_s": st.times,
            "tuning_s": st.tuning,
            "run_dir": run.models,
        });
        crate::util::fsx::write_atomic(
            &run.run_record(),
            serde_json::to_string_pretty(&summary)?.as_bytes(),
        )?;
    }
    cfg.write_resolved(&run.results)?;
    let n = crate::report::plot::rasterize_dir(&run.results)?;
    eprintln!(
        "== report: {}/table.md, sweep.md, {n} plots as *.svg and *.png",
        run.results.display()
    );
    let table = std::fs::read_to_string(run.table())?;
    Ok(table1_rows(&table))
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
