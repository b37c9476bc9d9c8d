//! The diffusion stage: the U-Net trained as a DDPM over dataset windows, resumable from its
//! checkpoint.

use super::RunDir;
use crate::config::Config;
use crate::diffusion::train::{INTERRUPTED, Trainer, run as train_loop};
use crate::gpu::GpuContext;
use crate::util::progress::Progress;
use anyhow::Result;
use std::sync::atomic::Ordering;

/// Trains the run's diffusion model (continuing from its checkpoint when `resume`) on the
/// first of `lanes`, each step's odd micro-batches on the second where there is one.
pub fn train(lanes: &[&GpuContext], cfg: &Config, run: &RunDir, resume: bool) -> Result<()> {
    let ctx = *lanes
        .first()
        .ok_or_else(|| anyhow::anyhow!("diffusion: no GPU lane to train on"))?;
    let (ds, norm) = crate::data::load_for(cfg, &run.models)?;
    let paths = run.diffusion();
    let state = paths.state();
    let from = (resume && state.exists()).then_some(state.as_path());
    let mut trainer = Trainer::new(ctx, &cfg.diffusion, cfg.seed, (&ds, &norm), from)?;
    if let Some(other) = lanes.get(1) {
        trainer = trainer.beside(other)?;
    }
    std::fs::create_dir_all(&paths.dir)?;
    cfg.write_resolved(&paths.dir)?;
    // First Ctrl-C: checkpoint and stop; a second one kills as usual.
    let _ = ctrlc::set_handler(|| {
        if INTERRUPTED.swap(true, Ordering::SeqCst) {
            std::process::exit(130);
        }
    });
    let bar = Progress::new(cfg.diffusion.steps as u64, "diffusion");
    bar.set_position(trainer.step);
    let params: usize = trainer
        .net
        .cfg
        .param_shapes()
        .iter()
        .map(|(_, s)| s.iter().product::<usize>())
        .sum();
    eprintln!(
        "U-Net {} parameters, {} windows, on {}{}",
        params,
        trainer.windows.len(),
        ctx.info.name,
        match trainer.lanes() {
            1 => String::new(),
            n => format!(
                ", {} micro-batches a step over {n} lanes",
                cfg.diffusion.grad_accum
            ),
        }
    );
    let on_log = |s, loss, rate| {
        bar.set_position(s);
        bar.set_message(format!("loss {loss:.4} | {rate:.2} steps/s"));
    };
    let on_val = |v: &crate::diffusion::validate::ValRow, kept: bool| {
        bar.println(format!(
            "validation at step {}: loss {:.4}, next-state error {:.4} (nothing moves {:.4}){}",
            v.step,
            v.loss,
            v.next_state,
            v.persistence,
            if kept { ", kept" } else { "" }
        ));
    };
    train_loop(&mut trainer, &ds, &norm, &paths, on_log, on_val)?;
    bar.finish();
    println!(
        "model: {}\nstate: {}\nloss:  {}",
        paths.model().display(),
        paths.state().display(),
        paths.loss_csv().display()
    );
    if let Some(k) = &trainer.kept {
        println!(
            "kept:  the EMA weights of step {} (validation {:?}: {}), {}",
            k.step,
            cfg.diffusion.select,
            k.metric(cfg.diffusion.select).unwrap_or(f64::NAN),
            paths.val_csv().display()
        );
    }
    Ok(())
}

/// What `adaplan sample` draws and prints.
pub struct SampleRequest {
    /// Plans to draw, from the first dataset states of as many episodes.
    pub batch: usize,
    /// Print each plan's states (unnormalised).
    pub show: bool,
    /// Dataset states to score plans from against the recorded futures (0: none).
    pub fidelity: usize,
}

/// Draws a batch of plans from dataset start states and prints NFE and time (and, when asked,
/// the plans and the fidelity table).
pub fn sample(ctx: &GpuContext, cfg: &Config, run: &RunDir, req: &SampleRequest) -> Result<()> {
    use crate::plan::planner::PlanSource;
    let mut stack = crate::eval::suite::Stack::load(ctx, cfg, &run.models)?;
    let ds = crate::data::dataset::Dataset::load(&run.data().dataset())?;
    let d = ds.obs_dim;
    let n = req.batch.min(ds.n_episodes()).max(1);
    let mut s0: Vec<f32> = (0..n)
        .flat_map(|e| ds.obs(ds.episode(e).start).to_vec())
        .collect();
    stack.norm.normalize(&mut s0);
    let ids: Vec<u32> = (0..n as u32).collect();
    let t0 = std::time::Instant::now();
    let mut plans = stack.plans.plan(&s0, &ids)?;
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
    if req.fidelity > 0 {
        let f = crate::eval::fidelity::fidelity(&mut stack, &ds, cfg, req.fidelity, true)?;
        print!("\n{}", f.markdown());
    }
    if req.show {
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
