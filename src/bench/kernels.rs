//! `adaplan bench kernels`: where the GPU time of the planner goes, kernel by kernel, against
//! the adapter's own ceiling. One U-Net forward + backward + Adam step and one K-step CFG
//! sampling call are timed with every dispatch profiled (timestamp queries where the adapter
//! has them) after a warm-up pass that pays shader compilation, and again unprofiled (wall
//! clock, best of a few). Both phases run for two sides, alternated, best of two rounds each:
//! with the conv kernels the tuner (or the default) chooses, and a baseline on a second device
//! whose shaders carry wgpu's loop counters, with the first conv kernels
//! (`conv1d::Variant::Direct`) and the U-Net blocks split (`conv_norm::Variant::Split`).
//! Each family's rate is set against the adapter's FMA rate with an operand fed from a uniform
//! window and from storage (`bench::probe`).

use super::flops;
use super::probe::FmaRates;
use crate::diffusion::denoiser::UnetDenoiser;
use crate::diffusion::init::init_values;
use crate::diffusion::sample::{SamplerKind, SamplerSpec, sample};
use crate::diffusion::schedule::Schedule;
use crate::gpu::tune;
use crate::gpu::{GpuContext, Tensor};
use crate::nn::ops::optim::Adam;
use crate::nn::ops::{conv_norm, conv1d};
use crate::nn::unet::{Inputs, TemporalUnet, UnetConfig};
use anyhow::Result;
use std::time::Instant;

/// Sizes of the run.
pub struct KernelBench {
    pub unet: UnetConfig,
    pub batch: usize,
    pub k: usize,
    /// Measure the baseline side too (the first conv kernels with loop counters).
    pub baseline: bool,
}

/// Constant inputs of `rows` rows for the U-Net: x [rows, H, obs], t [rows], returns [rows, 1]
/// and the keep-mask [rows].
fn inputs(ctx: &GpuContext, c: &UnetConfig, rows: usize) -> Result<[Tensor; 4]> {
    let n = rows * c.horizon * c.obs_dim;
    Ok([
        ctx.upload_f32("x", &[rows, c.horizon, c.obs_dim], &vec![0.1; n])?,
        ctx.upload_u32("t", &[rows], &vec![3; rows])?,
        ctx.upload_f32("r", &[rows, 1], &vec![0.5; rows])?,
        ctx.upload_f32("m", &[rows], &vec![1.0; rows])?,
    ])
}

/// One training step; returns how many dispatches its forward recorded.
fn train_step(ctx: &GpuContext, net: &mut TemporalUnet, b: usize) -> Result<usize> {
    let c = net.cfg.clone();
    let [x, t, r, m] = inputs(ctx, &c, b)?;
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
    let forward = batch.len();
    net.record_backward(ctx, &mut batch, &gy)?;
    net.record_adam(ctx, &mut batch, &Adam::default())?;
    batch.run()?;
    Ok(forward)
}

/// Dispatches of one sampling step's forward: the U-Net on rows of an embedding table that
/// the sampling call records once for all its steps (`Denoiser::prepare`).
fn sampling_forward_dispatches(
    ctx: &GpuContext,
    net: &mut TemporalUnet,
    b: usize,
) -> Result<usize> {
    let c = net.cfg.clone();
    let rows = if c.returns_condition { 2 * b } else { b };
    let [x, t, r, m] = inputs(ctx, &c, rows)?;
    let mut batch = ctx.batch("bench kernels: sampling forward");
    let cond = c.returns_condition.then_some((&r, Some(&m)));
    net.record_embedding(ctx, &mut batch, &t, cond)?;
    let before = batch.len();
    net.record_forward_from_table(ctx, &mut batch, &x, 0)?;
    let n = batch.len() - before;
    batch.run()?;
    Ok(n)
}

/// One configuration's measurements (chosen variants or the baseline).
struct Side {
    train_s: f64,
    train_wall_s: f64,
    train_table: String,
    sample_s: f64,
    sample_wall_s: f64,
    sample_table: String,
    nfe: usize,
    families: Vec<(&'static str, f64)>,
    dispatches_per_forward: usize,
    sampling_dispatches_per_forward: usize,
}

impl Side {
    /// The better of two rounds of the same side: the least time and the highest rate per
    /// entry (noise on a shared machine only adds time); tables from the faster round.
    fn best(self, o: Side) -> Side {
        let fam = self
            .families
            .iter()
            .map(|(n, g)| {
                let h = o.families.iter().find(|f| f.0 == *n).map_or(*g, |f| f.1);
                (*n, g.max(h))
            })
            .collect();
        let (train_table, sample_table) = (
            if self.train_s <= o.train_s {
                self.train_table
            } else {
                o.train_table
            },
            if self.sample_s <= o.sample_s {
                self.sample_table
            } else {
                o.sample_table
            },
        );
        Side {
            train_s: self.train_s.min(o.train_s),
            train_wall_s: self.train_wall_s.min(o.train_wall_s),
            train_table,
            sample_s: self.sample_s.min(o.sample_s),
            sample_wall_s: self.sample_wall_s.min(o.sample_wall_s),
            sample_table,
            nfe: self.nfe,
            families: fam,
            dispatches_per_forward: self.dispatches_per_forward,
            sampling_dispatches_per_forward: self.sampling_dispatches_per_forward,
        }
    }
}

/// Rounds of each side, alternated (now, baseline, now, baseline) so that slow spells of a
/// shared machine fall on both.
const ROUNDS: usize = 2;

fn best_wall(reps: usize, mut f: impl FnMut() -> Result<()>) -> Result<f64> {
    let mut best = f64::INFINITY;
    for _ in 0..reps {
        let t0 = Instant::now();
        f()?;
        best = best.min(t0.elapsed().as_secs_f64());
    }
    Ok(best)
}

fn measure(ctx: &GpuContext, kb: &KernelBench) -> Result<Side> {
    let cfg = &kb.unet;
    let mut net = TemporalUnet::new(ctx, cfg.clone(), &init_values(cfg, 0))?;
    let dispatches_per_forward = train_step(ctx, &mut net, kb.batch)?; // warm-up, tuning
    let sampling_dispatches_per_forward = sampling_forward_dispatches(ctx, &mut net, kb.batch)?;
    let (_, train_s) = ctx.profiled(|| train_step(ctx, &mut net, kb.batch))?;
    let train_table = ctx.kernel_table();
    let mut families: Vec<(&'static str, f64)> = Vec::new();
    let add_families = |families: &mut Vec<(&'static str, f64)>| {
        for (name, st) in ctx.family_stats() {
            if let Some(g) = st.gflops() {
                families.push((name, g));
            }
        }
    };
    add_families(&mut families);
    let train_wall_s = best_wall(3, || train_step(ctx, &mut net, kb.batch).map(|_| ()))?;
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
    let mut call = || sample(ctx, &mut den, &schedule, &spec, &s0, &req, cond);
    call()?; // warm-up
    let ((_, stats), sample_s) = ctx.profiled(&mut call)?;
    let sample_table = ctx.kernel_table();
    // the sampling call's forward-only families, named apart from the training step's
    let mut sample_families = Vec::new();
    add_families(&mut sample_families);
    for (name, g) in sample_families {
        match name {
            "conv1d::forward" => families.push(("sample:conv1d::forward", g)),
            conv_norm::FAMILY => families.push(("sample:conv_norm::forward", g)),
            _ => {}
        }
    }
    let sample_wall_s = best_wall(2, || call().map(|_| ()))?;
    Ok(Side {
        train_s,
        train_wall_s,
        train_table,
        sample_s,
        sample_wall_s,
        sample_table,
        nfe: stats.nfe,
        families,
        dispatches_per_forward,
        sampling_dispatches_per_forward,
    })
}

/// Runs both phases with the chosen and the baseline conv kernels; returns the report
/// (markdown) whose last line is its JSON summary.
pub fn run(ctx: &GpuContext, kb: &KernelBench) -> Result<String> {
    let cfg = &kb.unet;
    let fma = super::probe::measure(ctx)?;
    let (chosen, base) = measure_rounds(ctx, kb)?;
    let flops = (
        flops::unet_train(cfg, kb.batch),
        flops::unet_sample(cfg, kb.batch, kb.k),
    );
    let mut out = header(ctx, kb, &fma);
    if let Some(base) = &base {
        out += &speedup_table(base, &chosen);
    }
    out += &family_table(&chosen, base.as_ref(), &fma);
    out += &phase_sections(kb, &chosen, flops);
    let json = json_summary(ctx, &fma, &chosen, base.as_ref(), flops);
    out += &format!("\n{json}\n");
    Ok(out)
}

/// `ROUNDS` alternated rounds of the chosen side on `ctx` and (with `kb.baseline`) of the
/// baseline side on a loop-bounded second device, each the best of its rounds.
fn measure_rounds(ctx: &GpuContext, kb: &KernelBench) -> Result<(Side, Option<Side>)> {
    let old = GpuContext::new(&crate::gpu::GpuOptions {
        loop_bounding: true,
        ..Default::default()
    })?;
    let baseline = || {
        use crate::gpu::tune::Variant as _;
        let _forced = tune::force(conv1d::FAMILY, conv1d::Variant::Direct.label());
        // the blocks as they ran before the fused kernel: Direct conv, then GroupNorm's act
        let _split = tune::force(conv_norm::FAMILY, conv_norm::Variant::Split.label());
        measure(&old, kb)
    };
    let mut chosen = measure(ctx, kb)?;
    let mut base = kb.baseline.then(&baseline).transpose()?;
    for _ in 1..ROUNDS {
        chosen = chosen.best(measure(ctx, kb)?);
        if let Some(b) = base.take() {
            base = Some(b.best(baseline()?));
        }
    }
    Ok((chosen, base))
}

/// The report's title line (adapter, sizes, timer, conv variants) and the FMA rates.
fn header(ctx: &GpuContext, kb: &KernelBench, fma: &FmaRates) -> String {
    let cfg = &kb.unet;
    let mut out = format!(
        "# Kernel benchmark on {} ({:?}, {:?})\n\nU-Net obs {} dim {} mults {:?} H {} (returns MLP: {}), batch {}, K {}; times from {}; conv variants {}.\n",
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
        },
        if ctx.tuner.enabled() {
            "tuned on this adapter (gpu::tune)"
        } else {
            "at their fixed default (tuning off)"
        }
    );
    out += &format!("\n## Ceiling\n\n{}", fma.markdown());
    out
}

/// The baseline against the chosen side: kernel and wall time of both phases, and speed-ups.
fn speedup_table(base: &Side, chosen: &Side) -> String {
    let row =
        |what: &str, b: f64, c: f64| format!("| {what} | {b:.4} | {c:.4} | {:.2}x |\n", b / c);
    let mut out = format!(
        "\n## Against the first kernels, same run\n\nbaseline: the first conv kernels (direct) with each block's conv and GroupNorm -> Mish as two dispatches, shaders with wgpu's loop counters; both sides share the rest (the GroupNorm epilogues, the Linear -> Mish GEMMs, the embeddings once per sampling call, one compute pass per batch, shared bind groups); best of {ROUNDS} alternated rounds per side\n\n| seconds | baseline | now | speed-up |\n|---|---:|---:|---:|\n"
    );
    out += &row("training step, kernel time", base.train_s, chosen.train_s);
    out += &row(
        "training step, wall (unprofiled)",
        base.train_wall_s,
        chosen.train_wall_s,
    );
    out += &row("sampling call, kernel time", base.sample_s, chosen.sample_s);
    out += &row(
        "sampling call, wall (unprofiled)",
        base.sample_wall_s,
        chosen.sample_wall_s,
    );
    out
}

/// GFLOP/s per kernel family, as shares of the uniform-fed and storage-fed FMA rates, beside
/// the baseline's (NaN without).
fn family_table(chosen: &Side, base: Option<&Side>, fma: &FmaRates) -> String {
    let mut out = String::from(
        "\n| family | now GFLOP/s | of uniform-fed FMA | of storage-fed FMA | baseline GFLOP/s |\n|---|---:|---:|---:|---:|\n",
    );
    for (name, g) in &chosen.families {
        let b = base
            .and_then(|b| b.families.iter().find(|f| f.0 == *name))
            .map_or(f64::NAN, |f| f.1);
        out += &format!(
            "| {name} | {g:.2} | {:.0} % | {:.0} % | {b:.2} |\n",
            100.0 * g / fma.uniform,
            100.0 * g / fma.storage
        );
    }
    out
}

/// Dispatches per forward, then the training step's and the sampling call's times, rates over
/// their (train, sample) FLOPs and kernel tables.
fn phase_sections(kb: &KernelBench, chosen: &Side, (train_fl, sample_fl): (f64, f64)) -> String {
    let mut out = format!(
        "\nDispatches per U-Net forward: {} in training, {} per step of a sampling call (its \
         time and return embeddings recorded once per call).\n",
        chosen.dispatches_per_forward, chosen.sampling_dispatches_per_forward
    );
    out += &format!(
        "\n## One training step (forward + backward + Adam), batch {}\n\nkernel time {:.3} s, {:.2} GFLOP/s over the conv and linear FLOPs ({:.2} GFLOP); wall {:.3} s unprofiled\n\n{}",
        kb.batch,
        chosen.train_s,
        train_fl / chosen.train_s / 1e9,
        train_fl / 1e9,
        chosen.train_wall_s,
        chosen.train_table
    );
    out += &format!(
        "\n## One sampling call: {} plans, K {} DDPM{}\n\nkernel time {:.3} s ({:.2} ms per NFE, {} NFE), {:.2} GFLOP/s; wall {:.3} s unprofiled\n\n{}",
        kb.batch,
        kb.k,
        if kb.unet.returns_condition {
            " with CFG (2B rows per forward)"
        } else {
            ""
        },
        chosen.sample_s,
        1e3 * chosen.sample_s / chosen.nfe.max(1) as f64,
        chosen.nfe,
        sample_fl / chosen.sample_s / 1e9,
        chosen.sample_wall_s,
        chosen.sample_table
    );
    out
}

/// The report's last line: ceiling, both sides' times and family rates as JSON.
fn json_summary(
    ctx: &GpuContext,
    fma: &FmaRates,
    chosen: &Side,
    base: Option<&Side>,
    (train_fl, sample_fl): (f64, f64),
) -> serde_json::Value {
    let fam = |side: &Side| {
        side.families
            .iter()
            .map(|(n, g)| serde_json::json!({"name": n, "gflops": g, "of_uniform_fma": g / fma.uniform}))
            .collect::<Vec<_>>()
    };
    serde_json::json!({
        "adapter": ctx.info.name,
        "fma_gflops": fma,
        "train_step_s": chosen.train_s,
        "train_step_gflops": train_fl / chosen.train_s / 1e9,
        "sample_call_s": chosen.sample_s,
        "sample_call_gflops": sample_fl / chosen.sample_s / 1e9,
        "dispatches_per_forward": chosen.dispatches_per_forward,
        "sampling_dispatches_per_forward": chosen.sampling_dispatches_per_forward,
        "families": fam(chosen),
        "wall": {"train_step_s": chosen.train_wall_s, "sample_call_s": chosen.sample_wall_s},
        "baseline": base.map(|base| serde_json::json!({
            "conv": "direct",
            "loop_bounding": true,
            "train_step_s": base.train_s,
            "sample_call_s": base.sample_s,
            "wall": {"train_step_s": base.train_wall_s, "sample_call_s": base.sample_wall_s},
            "families": fam(base),
        })),
    })
}
