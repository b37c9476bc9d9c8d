//! Host side of `shaders/ddpm.wgsl`: the DDPM updates around each U-Net call.

use crate::diffusion::sample::Prediction;
use crate::diffusion::schedule::StepCoefs;
use crate::gpu::{Batch, Bind, DType, GpuContext, Tensor};
use anyhow::{Result, bail};

const SHADER: &str = "ddpm";
const WG: u32 = 256;

/// Mirrors `Params` in the shader (checked by a layout test).
#[repr(C)]
#[derive(Clone, Copy, Default, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Params {
    pub n: u32,
    pub row: u32,
    pub dim: u32,
    pub seed: u32,
    pub step: u32,
    pub noise_mode: u32,
    pub cfg: u32,
    pub x0_plus_s0: u32,
    pub sqrt_recip_ac: f32,
    pub sqrt_recipm1_ac: f32,
    pub c1: f32,
    pub c2: f32,
    pub noise_scale: f32,
    pub guidance: f32,
    /// x0 is clamped to [-clip, clip]: 1 in state space (the normaliser's range).
    pub clip: f32,
    pub _pad2: f32,
}

/// Where a step's Gaussian noise comes from.
#[derive(Clone, Copy)]
pub enum Noise<'a> {
    /// No noise (the last step, t = 0).
    None,
    /// Counter-based: normal(seed, request[b], step, element).
    Counter { seed: u32, step: u32 },
    /// Read from a tensor of x's shape (tests against fixtures with their given noise).
    Given(&'a Tensor),
}

/// [B, H, D] of a trajectory tensor, with named errors.
fn dims(x: &Tensor) -> Result<(usize, usize, usize)> {
    match x.shape[..] {
        [b, h, d] if b > 0 && h > 0 && d > 0 => Ok((b, h, d)),
        _ => bail!(
            "tensor `{}` has shape {:?}, expected [B, H, D]",
            x.name,
            x.shape
        ),
    }
}

fn base(x: &Tensor, noise: Noise, x_shape_check: bool) -> Result<Params> {
    let (b, h, d) = dims(x)?;
    let mut p = Params {
        n: (b * h * d) as u32,
        row: (h * d) as u32,
        dim: d as u32,
        ..Default::default()
    };
    match noise {
        Noise::None => {}
        Noise::Counter { seed, step } => {
            p.noise_mode = 1;
            p.seed = seed;
            p.step = step;
        }
        Noise::Given(z) => {
            if x_shape_check {
                z.expect_shape(&x.shape)?;
            }
            p.noise_mode = 2;
        }
    }
    Ok(p)
}

/// Bindings shared by `init` and `step`; `z` falls back to a read-only tensor that is never
/// read when the noise is not given (the layout needs every statically used binding).
/// Dispatches `entry` with one invocation per element of the [B, H, D] buffer (`p.n`).
fn run(
    ctx: &GpuContext,
    batch: &mut Batch,
    entry: &'static str,
    p: &Params,
    binds: &[(u32, Bind)],
) -> Result<()> {
    let k = ctx.kernel(SHADER, entry, &[])?;
    batch.dispatch(
        &k,
        Some(bytemuck::bytes_of(p)),
        binds,
        ctx.grid_1d(p.n as usize, WG),
    )
}

fn common_binds(
    noise: Noise,
    fallback_z: &Tensor,
    request: &Tensor,
    s0: &Tensor,
    x: &Tensor,
) -> Vec<(u32, Bind)> {
    let z = match noise {
        Noise::Given(z) => z,
        _ => fallback_z,
    };
    vec![
        (2, request.into()),
        (3, s0.into()),
        (4, z.into()),
        (5, x.into()),
    ]
}

fn check_rows(x: &Tensor, s0: &Tensor, request: &Tensor) -> Result<()> {
    let (b, _, d) = dims(x)?;
    s0.expect_shape(&[b, d])?;
    request.expect_shape(&[b])?;
    if request.dtype != DType::U32 {
        bail!("tensor `{}` must hold u32 request ids", request.name);
    }
    Ok(())
}

/// x := scale * noise, row 0 := s0 (the start of the reverse chain).
pub fn init(
    ctx: &GpuContext,
    batch: &mut Batch,
    x: &Tensor,
    s0: &Tensor,
    request: &Tensor,
    noise: Noise,
    scale: f32,
) -> Result<()> {
    check_rows(x, s0, request)?;
    let mut p = base(x, noise, true)?;
    p.noise_scale = scale;
    let binds = common_binds(noise, s0, request, s0, x);
    run(ctx, batch, "init", &p, &binds)
}

/// How one reverse step mixes and perturbs: the schedule's (eps-form) coefficients at t and
/// what the model predicts, the CFG weight
/// (with one, eps holds [2B, H, D]: conditional rows then unconditional), the noise and its
/// scale (the noise is multiplied by `noise_scale * std`).
#[derive(Clone, Copy)]
pub struct Step<'a> {
    pub coefs: StepCoefs,
    pub guidance: Option<f32>,
    pub noise: Noise<'a>,
    pub noise_scale: f32,
    /// What the model output is: the step turns it into x0 (eps through the schedule's
    /// coefficients, x0 as is, a residual plus s0 at every plan step).
    pub prediction: Prediction,
}

/// One reverse step in place on x [B, H, D]; `eps` is [B, H, D], or [2B, H, D] with guidance.
pub fn step(
    ctx: &GpuContext,
    batch: &mut Batch,
    x: &Tensor,
    eps: &Tensor,
    s0: &Tensor,
    request: &Tensor,
    st: &Step,
) -> Result<()> {
    let Step {
        coefs,
        guidance,
        noise,
        noise_scale,
        prediction,
    } = *st;
    let coefs = coefs.for_prediction(prediction);
    check_rows(x, s0, request)?;
    let (b, h, d) = dims(x)?;
    let rows = if guidance.is_some() { 2 * b } else { b };
    eps.expect_shape(&[rows, h, d])?;
    let mut p = base(x, noise, true)?;
    p.cfg = guidance.is_some() as u32;
    p.x0_plus_s0 = (prediction == Prediction::Residual) as u32;
    // Change-space plans are clamped in state space once decoded (diffusion::change).
    p.clip = match prediction {
        Prediction::Change => f32::MAX,
        _ => 1.0,
    };
    p.guidance = guidance.unwrap_or(1.0);
    p.sqrt_recip_ac = coefs.sqrt_recip_ac;
    p.sqrt_recipm1_ac = coefs.sqrt_recipm1_ac;
    p.c1 = coefs.c1;
    p.c2 = coefs.c2;
    p.noise_scale = noise_scale * coefs.std;
    let mut binds = common_binds(noise, eps, request, s0, x);
    binds.push((1, eps.into()));
    run(ctx, batch, "step", &p, &binds)
}

/// x2 = [x; x] along the batch axis.
pub fn fan_out(ctx: &GpuContext, batch: &mut Batch, x: &Tensor, x2: &Tensor) -> Result<()> {
    let (b, h, d) = dims(x)?;
    x2.expect_shape(&[2 * b, h, d])?;
    let p = base(x, Noise::None, false)?;
    let binds = [(5, x.into()), (6, x2.into())];
    run(ctx, batch, "fan_out", &p, &binds)
}

/// Training input: `noise_out` := the noise, `x_noisy` := coef[b,0] x0 + coef[b,1] noise,
/// row 0 kept from x0. `coef` is [B, 2] = (sqrt(acp[t_b]), sqrt(1 - acp[t_b])). Training draws
/// `Noise::Counter`; `Noise::Given` replays a fixture's noise (copied into `noise_out`),
/// `Noise::None` leaves `coef[b,0] x0`.
pub fn q_sample(
    ctx: &GpuContext,
    batch: &mut Batch,
    x0: &Tensor,
    coef: &Tensor,
    request: &Tensor,
    noise: Noise,
    (noise_out, x_noisy): (&Tensor, &Tensor),
) -> Result<()> {
    let (b, _, _) = dims(x0)?;
    coef.expect_shape(&[b, 2])?;
    request.expect_shape(&[b])?;
    noise_out.expect_shape(&x0.shape)?;
    x_noisy.expect_shape(&x0.shape)?;
    let p = base(x0, noise, true)?;
    let z = match noise {
        Noise::Given(z) => z,
        _ => x0,
    };
    let binds = [
        (2, request.into()),
        (4, z.into()),
        (5, x_noisy.into()),
        (7, x0.into()),
        (8, coef.into()),
        (9, noise_out.into()),
    ];
    run(ctx, batch, "q_sample", &p, &binds)
}
