//! `adaplan bench kernels`: where the GPU time of the planner goes, kernel by kernel. One
//! U-Net forward + backward + Adam step and one K-step CFG sampling call are timed with every
//! dispatch profiled (timestamp queries where the adapter has them), after a warm-up pass that
//! pays shader compilation.

use super::flops;
use crate::diffusion::denoiser::UnetDenoiser;
use crate::diffusion::init::init_values;
use crate::diffusion::sample::{SamplerKind, SamplerSpec, sample};
use crate::diffusion::schedule::Schedule;
use crate::gpu::GpuContext;
use crate::nn::ops::optim::Adam;
use crate::nn::unet::{Inputs, TemporalUnet, UnetConfig};
use anyhow::Result;
use std::time::Instant;

/// Sizes of the run.
pub struct KernelBench {
    pub unet: UnetConfig,
    pub batch: usize,
    pub k: usize,
}

fn train_step(ctx: &GpuContext, net: &mut TemporalUnet, b: usize) -> Result<()> {
    let c = net.cfg.clone();
    let x = ctx.upload_f32(
        "x",
        &[b, c.horizon, c.obs_dim],
        &vec![0.1; b * c.horizon * c.obs_dim],
    )?;
    let t = ctx.upload_u32("t", &[b], &vec![3; b])?;
    let r = ctx.upload_f32("r", &[b, 1], &vec![0.5; b])?;
    let m = ctx.upload_f32("m", &[b], &vec![1.0; b])?;
    let gy = ctx.upload_f32(
        "gy",
        &[b, c.horizon, c.obs_dim],
        &vec![0.01; b * c.horizon * c.obs_dim],
    )?;
    let cond = c.returns_condition;
    let inp = Inputs {
        x: &x,
        t: &t,
        returns: cond.then_some(&r),
        mask: cond.then_some(&m),
    };
    let mut batch = ctx.batch("bench kernels: train step");
    net.record_forward(ctx, &mut batch, &inp)?;
    net.record_backward(ctx, &mut batch, &gy)?;
    net.record_adam(ctx, &mut batch, &Adam::default())?;
    batch.run()
}

/// Runs both phases and returns the report (markdown).
pub fn run(ctx: &GpuContext, kb: &KernelBench) -> Result<String> {
    let cfg = &kb.unet;
    let mut net = TemporalUnet::new(ctx, cfg.clone(), &init_values(cfg, 0))?;
    let mut out = format!(
        "# Kernel benchmark on {} ({:?}, {:?})\n\nU-Net obs {} dim {} mults {:?} H {} (returns MLP: {}), batch {}, K {}; times from {}.\n",
        ctx.info.name,
        ctx.info.backend,
        ctx.info.device_type,
        cfg.obs_dim,
        cfg.dim,
        cfg.dim_mults,
        cfg.horizon,
        cfg.returns_condition,
        kb.batch,
        kb.k,
        if ctx.has_timestamps() {
            "GPU timestamp queries"
        } else {
            "wall-clock per dispatch"
        }
    );
    train_step(ctx, &mut net, kb.batch)?; // warm-up: shader compilation
    let t0 = Instant::now();
    let ((), gpu_s) = ctx.profiled(|| train_step(ctx, &mut net, kb.batch))?;
    let wall = t0.elapsed().as_secs_f64();
    let fl = flops::unet_train(cfg, kb.batch);
    out += &format!(
        "\n## One training step (forward + backward + Adam), batch {}\n\nkernel time {:.3} s, {:.2} GFLOP/s over the conv and linear FLOPs ({:.2} GFLOP); wall {:.3} s with per-dispatch timing on\n\n{}",
        kb.batch,
        gpu_s,
        fl / gpu_s / 1e9,
        fl / 1e9,
        wall,
        ctx.kernel_table()
    );
    let mut den = UnetDenoiser::new(net);
    let spec = SamplerSpec {
        prediction: crate::diffusion::sample::Prediction::Eps,
        kind: SamplerKind::Ddpm,
        ddim_steps: kb.k,
        guidance: cfg.returns_condition.then_some(1.2),
        noise_scale: 0.5,
        seed: 0,
    };
    let schedule = Schedule::cosine(kb.k);
    let s0 = vec![0f32; kb.batch * cfg.obs_dim];
    let req: Vec<u32> = (0..kb.batch as u32).collect();
    let ret = vec![0.9f32; kb.batch];
    let cond = cfg.returns_condition.then_some(&ret[..]);
    sample(ctx, &mut den, &schedule, &spec, &s0, &req, cond)?; // warm-up
    let ((_, stats), gpu_s) =
        ctx.profiled(|| sample(ctx, &mut den, &schedule, &spec, &s0, &req, cond))?;
    let fl = flops::unet_sample(cfg, kb.batch, kb.k);
    out += &format!(
        "\n## One sampling call: {} plans, K {} DDPM{}\n\nkernel time {:.3} s ({:.2} ms per NFE, {} NFE), {:.2} GFLOP/s\n\n{}",
        kb.batch,
        kb.k,
        if cfg.returns_condition {
            " with CFG (2B rows per forward)"
        } else {
            ""
        },
        gpu_s,
        1e3 * gpu_s / stats.nfe.max(1) as f64,
        stats.nfe,
        fl / gpu_s / 1e9,
        ctx.kernel_table()
    );
    Ok(out)
}
