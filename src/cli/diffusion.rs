//! `adaplan train diffusion` and `adaplan sample`.

use super::RunArgs;
use crate::data::DataPaths;
use crate::data::dataset::Dataset;
use crate::diffusion::train::{DiffusionPaths, INTERRUPTED, Trainer, run};
use crate::eval::suite::Stack;
use crate::gpu::GpuContext;
use anyhow::Result;
use clap::Args;
use std::sync::atomic::Ordering;

#[derive(Args, Debug)]
pub struct TrainDiffusionArgs {
    #[command(flatten)]
    pub run: RunArgs,
    /// Continue from <run dir>/diffusion/train_state.safetensors.
    #[arg(long)]
    pub resume: bool,
}

/// Trains (or resumes) the diffusion model of a run; shared with `adaplan run`.
pub fn train_stage(cfg: &crate::config::Config, dir: &std::path::Path, resume: bool) -> Result<()> {
    let (ds, norm) = crate::data::load_for(cfg, dir)?;
    let ctx = GpuContext::new(&cfg.gpu.options())?;
    let paths = DiffusionPaths::new(dir);
    let state = paths.state();
    let from = (resume && state.exists()).then_some(state.as_path());
    let mut trainer = Trainer::new(&ctx, &cfg.diffusion, cfg.seed, &ds, from)?;
    std::fs::create_dir_all(&paths.dir)?;
    cfg.write_resolved(&paths.dir)?;
    // First Ctrl-C: checkpoint and stop; a second one kills as usual.
    let _ = ctrlc::set_handler(|| {
        if INTERRUPTED.swap(true, Ordering::SeqCst) {
            std::process::exit(130);
        }
    });
    let bar = super::progress(cfg.diffusion.steps as u64, "diffusion");
    bar.set_position(trainer.step);
    let params: usize = trainer
        .net
        .cfg
        .param_shapes()
        .iter()
        .map(|(_, s)| s.iter().product::<usize>())
        .sum();
    eprintln!(
        "U-Net {} parameters, {} windows, on {}",
        params,
        trainer.windows.len(),
        ctx.info.name
    );
    run(&mut trainer, &ds, &norm, &paths, |s, loss, rate| {
        bar.set_position(s);
        bar.set_message(format!("loss {loss:.4} | {rate:.2} steps/s"));
    })?;
    bar.finish();
    println!(
        "model: {}\nstate: {}\nloss:  {}",
        paths.model().display(),
        paths.state().display(),
        paths.loss_csv().display()
    );
    Ok(())
}

pub fn train(a: &TrainDiffusionArgs) -> Result<()> {
    let cfg = a.run.cfg.load()?;
    train_stage(&cfg, &a.run.run_dir(&cfg), a.resume)
}

#[derive(Args, Debug)]
pub struct SampleArgs {
    #[command(flatten)]
    pub run: RunArgs,
    /// Plans to draw, from the first dataset states of as many episodes.
    #[arg(long, default_value_t = 4)]
    pub batch: usize,
    /// Print each plan's states (unnormalised) as well as the summary.
    #[arg(long)]
    pub show: bool,
    /// Also score plans from this many random dataset states against the recorded futures
    /// (state error, and how often the ensemble then picks the expert's action).
    #[arg(long, default_value_t = 0)]
    pub fidelity: usize,
}

/// Draws a batch of plans from dataset start states and reports NFE and time.
pub fn sample(a: &SampleArgs) -> Result<()> {
    use crate::plan::planner::PlanSource;
    let cfg = a.run.cfg.load()?;
    let dir = a.run.run_dir(&cfg);
    let ctx = GpuContext::new(&cfg.gpu.options())?;
    let mut stack = Stack::load(&ctx, &cfg, &dir)?;
    let ds = Dataset::load(&DataPaths::new(&dir).dataset())?;
    let d = ds.obs_dim;
    let n = a.batch.min(ds.n_episodes()).max(1);
    let mut s0: Vec<f32> = (0..n)
        .flat_map(|e| ds.obs(ds.episode(e).start).to_vec())
        .collect();
    stack.norm.normalize(&mut s0);
    let req: Vec<u32> = (0..n as u32).collect();
    let t0 = std::time::Instant::now();
    let mut plans = stack.plans.plan(&s0, &req)?;
    let dt = t0.elapsed().as_secs_f64();
    let st = stack.plans.last;
    println!(
        "{n} plans of {} states in {:.3} s on {}: NFE {} (U-Net forwards over the batch; {} passes counting CFG's two halves), {:.1} ms per NFE",
        stack.plans.horizon(),
        dt,
        ctx.info.name,
        st.nfe,
        st.passes,
        1e3 * dt / st.nfe.max(1) as f64
    );
    if a.fidelity > 0 {
        let f = crate::eval::fidelity::fidelity(&mut stack, &ds, a.fidelity, cfg.seed)?;
        print!("\n{}", f.markdown());
    }
    if a.show {
        stack.norm.unnormalize(&mut plans);
        let h = stack.plans.horizon();
        for (b, p) in plans.chunks(h * d).enumerate() {
            println!("plan {b}:");
            for row in p.chunks(d) {
                let r: Vec<String> = row.iter().map(|v| format!("{v:7.3}")).collect();
                println!("  {}", r.join(" "));
            }
        }
    }
    Ok(())
}
