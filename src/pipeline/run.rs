//! `adaplan run`: every stage in order (expert -> dataset -> diffusion, with ensemble -> bc
//! beside it -> evaluation -> sweep -> report), skipping the up-to-date ones, on the run's GPU
//! lanes (src/gpu/lanes.rs).

use super::stage::{Markers, Stage, contents};
use super::{RunDir, bc, dataset, diffusion, ensemble, evaluate, expert};
use crate::config::Config;
use anyhow::Result;
use serde_json::json;

/// Bumped when the evaluation's or the sweep's reports change shape (3: paired statistics and
/// the n-plan fidelity table; 4: the fidelity's action mix), so only those two stages rerun.
const REPORT_FORMAT: u32 = 4;

/// Runs the pipeline; `episodes` overrides `eval.episodes` for the evaluation (the sweep keeps
/// `eval.sweep_episodes` when set). Returns the report's Table 1 rows.
pub fn run(cfg: &Config, run: &RunDir, episodes: Option<u64>) -> Result<String> {
    let t0 = std::time::Instant::now();
    let gpu = cfg.gpu.lanes();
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
    let diffusion = Stage {
        id: "diffusion",
        name: "diffusion training",
        output: run.diffusion().dir,
        key: json!({"config": {"data": k_data, "diffusion": cfg.diffusion.training_key()},
                    "data": data}),
    };
    let k_models = json!({"config": {"data": k_data, "ensemble": cfg.ensemble}, "data": data});
    let ensemble = Stage {
        id: "ensemble",
        name: "ensemble training",
        output: run.ensemble().dir,
        key: k_models.clone(),
    };
    let bc = Stage {
        id: "bc",
        name: "bc training",
        output: run.bc().dir,
        key: k_models,
    };
    // The ensemble and bc trainings run beside the diffusion one where there is a second lane
    // (src/gpu/lanes.rs), sharing it with the diffusion's odd micro-batches; with one lane they
    // run after it. Each stage's marker and time are its own.
    let mut side = Markers::new(run.markers());
    let todo = !st.up_to_date(&diffusion) || !side.up_to_date(&ensemble) || !side.up_to_date(&bc);
    if todo && gpu.count()? > 1 {
        std::thread::scope(|s| -> Result<()> {
            let small = s.spawn(|| -> Result<()> {
                side.run(ensemble, || ensemble::train(gpu.lane(1)?, cfg, run))?;
                side.run(bc, || bc::train(gpu.lane(1)?, cfg, run))
            });
            let big = st.run(diffusion, || diffusion::train(&gpu.all()?, cfg, run, true));
            let small = small
                .join()
                .unwrap_or_else(|p| std::panic::resume_unwind(p));
            big.and(small)
        })?;
    } else {
        st.run(diffusion, || diffusion::train(&gpu.all()?, cfg, run, true))?;
        side.run(ensemble, || ensemble::train(gpu.get()?, cfg, run))?;
        side.run(bc, || bc::train(gpu.get()?, cfg, run))?;
    }
    st.absorb(side);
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
        || evaluate::evaluate(&gpu.all()?, cfg, run, episodes, None),
    )?;
    st.run(
        Stage {
            id: "sweep",
            name: "sweep",
            output: run.sweep_record(),
            key: json!({"eval": k_eval, "episodes": sweep_n}),
        },
        || evaluate::sweep(&gpu.all()?, cfg, run, sweep_n, None),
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
