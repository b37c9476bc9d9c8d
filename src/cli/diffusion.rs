//! `adaplan train diffusion` and `adaplan sample`.

use super::RunArgs;
use crate::gpu::GpuContext;
use crate::pipeline::diffusion::SampleRequest;
use anyhow::Result;
use clap::Args;

#[derive(Args, Debug)]
pub struct TrainDiffusionArgs {
    #[command(flatten)]
    pub run: RunArgs,
    /// Continue from <run dir>/diffusion/train_state.safetensors.
    #[arg(long)]
    pub resume: bool,
}

pub fn train(a: &TrainDiffusionArgs) -> Result<()> {
    let cfg = a.run.cfg.load()?;
    let gpu = cfg.gpu.lanes();
    // a second lane only has work with two or more micro-batches a step
    let lanes = match cfg.diffusion.grad_accum > 1 {
        true => gpu.all()?,
        false => vec![gpu.get()?],
    };
    crate::pipeline::diffusion::train(&lanes, &cfg, &a.run.dirs(&cfg, None), a.resume)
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

pub fn sample(a: &SampleArgs) -> Result<()> {
    let cfg = a.run.cfg.load()?;
    let ctx = GpuContext::new(&cfg.gpu.options())?;
    let req = SampleRequest {
        batch: a.batch,
        show: a.show,
        fidelity: a.fidelity,
    };
    crate::pipeline::diffusion::sample(&ctx, &cfg, &a.run.dirs(&cfg, None), &req)
}
