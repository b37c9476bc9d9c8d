//! `adaplan eval` (the planners side by side) and `adaplan sweep` (epsilon and interval grids).

use super::RunArgs;
use crate::config::Config;
use crate::data::DataPaths;
use crate::data::dataset::Dataset;
use crate::eval::fidelity::fidelity;
use crate::eval::suite::Stack;
use crate::gpu::GpuContext;
use crate::plan::gate::Uncertainty;
use crate::plan::planner::PlannerKind;
use crate::report::write::{git_revision, write_eval, write_kernels, write_sweep};
use anyhow::Result;
use clap::Args;
use std::path::{Path, PathBuf};

#[derive(Args, Debug, Clone, Default)]
pub struct EvalArgs {
    #[command(flatten)]
    pub run: RunArgs,
    /// Results folder (default: results/<name>).
    #[arg(long)]
    pub results: Option<PathBuf>,
    /// Episodes per planner (default: eval.episodes).
    #[arg(long)]
    pub episodes: Option<u64>,
}

impl EvalArgs {
    pub fn results_dir(&self, cfg: &Config) -> PathBuf {
        self.results
            .clone()
            .unwrap_or_else(|| PathBuf::from("results").join(&cfg.name))
    }
}

fn header(cfg: &Config, ctx: &GpuContext, episodes: u64, what: &str) -> String {
    format!(
        "# {what}: `{}`\n\n{episodes} episodes per planner on `{}` ({} lanes, {} vehicles, {} s), {} environments planned together; \
         U-Net dim {} mults {:?}, H {}, K {} ({:?}), ensemble M {} hidden {}; adapter {} ({:?}); git {}.",
        cfg.name,
        cfg.env.preset,
        cfg.env.lanes_count,
        cfg.env.vehicles_count,
        cfg.env.duration,
        cfg.eval.n_envs,
        cfg.diffusion.dim,
        cfg.diffusion.dim_mults,
        cfg.diffusion.horizon,
        cfg.diffusion.k,
        cfg.diffusion.sampler,
        cfg.ensemble.members,
        cfg.ensemble.hidden,
        ctx.info.name,
        ctx.info.backend,
        git_revision()
    )
}

/// Runs every configured planner and writes the Table 1 report; shared with `adaplan run`.
pub fn eval_stage(cfg: &Config, run_dir: &Path, results: &Path, episodes: u64) -> Result<()> {
    let ctx = GpuContext::new(&cfg.gpu.options())?;
    let mut stack = Stack::load(&ctx, cfg, run_dir)?;
    let kinds = cfg.plan.kinds()?;
    let bar = super::progress(episodes * kinds.len() as u64, "eval");
    let mut done_before = 0u64;
    let mut last = String::new();
    let out = stack.evaluate(cfg, &kinds, episodes, true, |label, k| {
        if label != last {
            done_before = bar.position();
            last = label.to_string();
        }
        bar.set_position(done_before + k as u64);
        bar.set_message(label.to_string());
    })?;
    bar.finish_and_clear();
    std::fs::create_dir_all(results)?;
    let mut head = header(cfg, &ctx, episodes, "Table 1");
    if cfg.eval.fidelity_states > 0 {
        let ds = Dataset::load(&DataPaths::new(run_dir).dataset())?;
        let f = fidelity(&mut stack, &ds, cfg.eval.fidelity_states, cfg.seed)?;
        crate::util::fsx::write_atomic(
            &results.join("fidelity.json"),
            serde_json::to_string_pretty(&f)?.as_bytes(),
        )?;
        head = format!("{head}\n\n{}", f.markdown());
    }
    cfg.write_resolved(results)?;
    write_eval(results, &head, &out)?;
    // Profiling runs after everything else is written: its failure costs only its own table.
    if cfg.eval.kernel_profile {
        let profile = stack.kernel_profile(cfg.eval.n_envs.min(16));
        if let Err(e) = &profile {
            eprintln!("warning: kernel profile failed (the evaluation is written): {e:#}");
        }
        write_kernels(results, &profile)?;
    }
    print!("{}", std::fs::read_to_string(results.join("table.md"))?);
    Ok(())
}

pub fn eval(a: &EvalArgs) -> Result<()> {
    let cfg = a.run.cfg.load()?;
    let n = a.episodes.unwrap_or(cfg.eval.episodes);
    eval_stage(&cfg, &a.run.run_dir(&cfg), &a.results_dir(&cfg), n)
}

/// The epsilon grid (adaptive, total entropy) and the interval grid (fixed); shared with
/// `adaptive run`.
pub fn sweep_stage(cfg: &Config, run_dir: &Path, results: &Path, episodes: u64) -> Result<()> {
    let ctx = GpuContext::new(&cfg.gpu.options())?;
    let mut stack = Stack::load(&ctx, cfg, run_dir)?;
    let e = &cfg.eval;
    let adaptive: Vec<PlannerKind> = e
        .sweep_epsilons
        .iter()
        .map(|&epsilon| PlannerKind::Adaptive {
            epsilon,
            uncertainty: Uncertainty::Total,
        })
        .collect();
    let fixed: Vec<PlannerKind> = e
        .sweep_intervals
        .iter()
        .map(|&k| PlannerKind::FixedInterval { k })
        .collect();
    let total = episodes * (adaptive.len() + fixed.len()) as u64;
    let bar = super::progress(total, "sweep");
    let mut base = 0u64;
    let mut last = String::new();
    let mut tick = |label: &str, k: usize| {
        if label != last {
            base = bar.position();
            last = label.to_string();
        }
        bar.set_position(base + k as u64);
        bar.set_message(label.to_string());
    };
    let a = stack.evaluate(cfg, &adaptive, episodes, false, &mut tick)?;
    let f = stack.evaluate(cfg, &fixed, episodes, false, &mut tick)?;
    bar.finish_and_clear();
    std::fs::create_dir_all(results)?;
    let am: Vec<_> = a.into_iter().map(|(_, m)| m).collect();
    let fm: Vec<_> = f.into_iter().map(|(_, m)| m).collect();
    write_sweep(results, &e.sweep_epsilons, &am, &fm)?;
    let head = header(cfg, &ctx, episodes, "Sweep");
    let body = std::fs::read_to_string(results.join("sweep.md"))?;
    crate::util::fsx::write_atomic(
        &results.join("sweep.md"),
        format!("{head}\n\n{body}").as_bytes(),
    )?;
    print!("{head}\n\n{body}");
    Ok(())
}

pub fn sweep(a: &EvalArgs) -> Result<()> {
    let cfg = a.run.cfg.load()?;
    let n = a.episodes.unwrap_or(if cfg.eval.sweep_episodes > 0 {
        cfg.eval.sweep_episodes
    } else {
        cfg.eval.episodes
    });
    sweep_stage(&cfg, &a.run.run_dir(&cfg), &a.results_dir(&cfg), n)
}
