//! The DDPM fixtures without a model: `ddpm_schedule` (the cosine schedule's tables against
//! float64) and `ddpm_step` (one reverse step with CFG, clamping, 0.5 noise and the row-0
//! overwrite, run by the sampler's kernel with the fixture's noise).

use super::{FORWARD_TOL, Report, Row, SCHEDULE_TOL, meta_num, row, row64};
use crate::diffusion::schedule::{Schedule, StepCoefs};
use crate::gpu::{Batch, GpuContext, Tensor};
use crate::nn::ops::ddpm::{self, Noise};
use crate::util::safetensors::StFile;
use anyhow::{Result, bail};

/// What a guided reverse step takes besides the plan: the states, request ids (unused with
/// given noise), guidance weight w and noise scale. Both DDPM checks step through this.
pub(super) struct Guided<'a> {
    pub s0: &'a Tensor,
    pub request: &'a Tensor,
    pub w: f32,
    pub scale: f32,
}

impl Guided<'_> {
    /// `ddpm::step` on x with eps = [cond; uncond] rows.
    pub fn step(
        &self,
        ctx: &GpuContext,
        bt: &mut Batch,
        x: &Tensor,
        eps: &Tensor,
        coefs: StepCoefs,
        noise: Noise,
    ) -> Result<()> {
        let (s0, req) = (self.s0, self.request);
        let st = ddpm::Step {
            coefs,
            guidance: Some(self.w),
            noise,
            noise_scale: self.scale,
            prediction: crate::diffusion::sample::Prediction::Eps,
        };
        ddpm::step(ctx, bt, x, eps, s0, req, &st)
    }
}

/// The K values present, from the `K<k><probe>` tensor names.
fn ks(f: &StFile, probe: &str) -> Result<Vec<usize>> {
    let mut ks: Vec<usize> = f
        .names()
        .iter()
        .filter_map(|n| n.strip_prefix('K')?.strip_suffix(probe)?.parse().ok())
        .collect();
    ks.sort_unstable();
    ks.dedup();
    if ks.is_empty() {
        bail!(
            "{}: no `K<steps>{probe}` tensors (not a DDPM fixture?)",
            f.path.display()
        );
    }
    Ok(ks)
}

/// Every table of `Schedule::cosine(K)` (f64, as the host builds it) against the fixture's f64.
pub fn verify_schedule(f: &StFile) -> Result<Report> {
    let mut rows = Vec::new();
    for k in ks(f, ".f64.betas")? {
        if k == 0 {
            bail!("{}: a schedule with K = 0", f.path.display());
        }
        let s = Schedule::cosine(k);
        for (name, ours) in s.named() {
            let key = format!("K{k}.f64.{name}");
            rows.push(row64(&key, ours, &f.f64(&key)?.data, 0.0, SCHEDULE_TOL)?);
        }
    }
    Ok(Report {
        rows,
        f64_param_grads: true,
    })
}

/// For each K: every row of `x_t` stepped from its own t (each as a batch of one, since the
/// kernel takes one t per dispatch), compared as a whole with `f64.x_prev_cond`; and the
/// per-row noise std the host derives from the schedule against `f64.std`.
pub fn verify_step(ctx: &GpuContext, f: &StFile) -> Result<Report> {
    let w: f32 = meta_num(f, "w")?;
    let scale: f32 = meta_num(f, "noise_scale")?;
    let mut rows = Vec::new();
    for k in ks(f, ".input.x_t")? {
        let key = |s: &str| format!("K{k}.{s}");
        let x_t = f.f32(&key("input.x_t"))?;
        let [b, h, d] = x_t.shape[..] else {
            bail!(
                "{}: `{}` has shape {:?}, expected [B, H, D]",
                f.path.display(),
                key("input.x_t"),
                x_t.shape
            );
        };
        let get = |s: &str, shape: &[usize]| f.f32_shaped(&key(s), shape);
        let ec = get("input.eps_cond", &[b, h, d])?;
        let eu = get("input.eps_uncond", &[b, h, d])?;
        let z = get("input.z", &[b, h, d])?;
        let s0 = get("input.s0", &[b, d])?;
        let t = f.i64(&key("input.t"))?.data;
        let sched = Schedule::cosine(k);
        if t.len() != b || t.iter().any(|&t| t < 0 || t as usize >= k) {
            bail!(
                "{}: `{}` must hold {b} timesteps in 0..{k}, got {t:?}",
                f.path.display(),
                key("input.t")
            );
        }
        let hd = h * d;
        let mut got = Vec::with_capacity(b * hd);
        let mut std = Vec::with_capacity(b);
        for (r, &tr) in t.iter().enumerate() {
            let sl = |v: &[f32]| v[r * hd..(r + 1) * hd].to_vec();
            let x = ctx.upload_f32("x_t", &[1, h, d], &sl(&x_t.data))?;
            let eps = ctx.upload_f32("eps", &[2, h, d], &[sl(&ec), sl(&eu)].concat())?;
            let zt = ctx.upload_f32("z", &[1, h, d], &sl(&z))?;
            let s0r = ctx.upload_f32("s0", &[1, d], &s0[r * d..(r + 1) * d])?;
            let req = ctx.upload_u32("request", &[1], &[0])?;
            // At t = 0 the step adds no noise, as the sampler runs it.
            let noise = if tr > 0 {
                Noise::Given(&zt)
            } else {
                Noise::None
            };
            let coefs = sched.step(tr as usize);
            std.push(coefs.std);
            let mut bt = ctx.batch("ddpm step check");
            let guided = Guided {
                s0: &s0r,
                request: &req,
                w,
                scale,
            };
            guided.step(ctx, &mut bt, &x, &eps, coefs, noise)?;
            bt.run()?;
            got.extend(ctx.read_f32(&x)?);
        }
        rows.push(step_row(f, &key("f64.x_prev_cond"), &got)?);
        rows.push(step_row(f, &key("f64.std"), &std)?);
    }
    Ok(Report {
        rows,
        f64_param_grads: true,
    })
}

fn step_row(f: &StFile, key: &str, got: &[f32]) -> Result<Row> {
    row(key, got, &f.f64(key)?.data, 0.0, FORWARD_TOL)
}
