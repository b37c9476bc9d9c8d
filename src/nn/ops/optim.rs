//! Host side of `shaders/optim.wgsl`: Adam (PyTorch semantics) and an EMA of weights, each one
//! dispatch over a flat parameter tensor; the `_set` forms update a whole `ParamSet` with one
//! dispatch per flat buffer (about 80 us a dispatch on lavapipe: 150 of them were 18 ms of the
//! quick U-Net's training step, `results/bench-adam-flat/`).

use super::activation::same_shapes;
use crate::gpu::{Batch, DType, GpuContext, Tensor};
use crate::nn::checkpoint::ParamSet;
use anyhow::{Result, bail};

const SHADER: &str = "optim";
const WG: u32 = 256;

/// Mirrors `Params` in the shader (checked by a layout test).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Params {
    pub n: u32,
    pub lr_step: f32,
    pub bc2_sqrt: f32,
    pub eps: f32,
    pub beta1: f32,
    pub beta2: f32,
    pub c1: f32,
    pub c2: f32,
}

/// Adam's hyper-parameters (PyTorch's defaults except the learning rate, which is the
/// Decision-Diffuser's 2e-4). No weight decay, no amsgrad.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Adam {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
}

impl Default for Adam {
    fn default() -> Self {
        Adam {
            lr: 2e-4,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        }
    }
}

/// Adam's first and second moment estimates for one parameter tensor.
pub struct Moments {
    pub m: Tensor,
    pub v: Tensor,
}

impl Moments {
    /// Zeroed moments shaped like `param`.
    pub fn zeros(ctx: &GpuContext, param: &Tensor) -> Result<Moments> {
        Ok(Moments {
            m: ctx.zeros(&format!("{}.exp_avg", param.name), &param.shape, DType::F32)?,
            v: ctx.zeros(
                &format!("{}.exp_avg_sq", param.name),
                &param.shape,
                DType::F32,
            )?,
        })
    }
}

/// Adam's moments for every tensor of a `ParamSet`, laid out like it.
pub struct SetMoments {
    pub m: ParamSet,
    pub v: ParamSet,
}

impl SetMoments {
    /// Zeroed moments for `params`.
    pub fn zeros(ctx: &GpuContext, params: &ParamSet) -> Result<SetMoments> {
        let specs = params.specs();
        Ok(SetMoments {
            m: ParamSet::zeros(ctx, &specs, "exp_avg.")?,
            v: ParamSet::zeros(ctx, &specs, "exp_avg_sq.")?,
        })
    }

    /// Moments restored from host values (a checkpoint's), in `params`' order.
    pub fn from_host(
        ctx: &GpuContext,
        params: &ParamSet,
        m: &[Vec<f32>],
        v: &[Vec<f32>],
    ) -> Result<SetMoments> {
        let specs = params.specs();
        Ok(SetMoments {
            m: ParamSet::from_host(ctx, &specs, m, "exp_avg.")?,
            v: ParamSet::from_host(ctx, &specs, v, "exp_avg_sq.")?,
        })
    }
}

/// One Adam step of every tensor of `params` from `grads`: one dispatch per flat buffer. The
/// alignment gaps hold zero gradients and zero moments, so they stay zero.
pub fn adam_set(
    ctx: &GpuContext,
    batch: &mut Batch,
    opt: &Adam,
    step: u64,
    (params, grads): (&ParamSet, &ParamSet),
    moments: &SetMoments,
) -> Result<()> {
    for other in [grads, &moments.m, &moments.v] {
        params.expect_same_layout(other)?;
    }
    for (i, (p, g)) in params.flats.iter().zip(&grads.flats).enumerate() {
        let m = Moments {
            m: moments.m.flats[i].clone(),
            v: moments.v.flats[i].clone(),
        };
        adam(ctx, batch, opt, step, p, g, &m)?;
    }
    Ok(())
}

/// `ema` over every tensor of a set: one dispatch per flat buffer.
pub fn ema_set(
    ctx: &GpuContext,
    batch: &mut Batch,
    decay: f32,
    ema_set: &ParamSet,
    params: &ParamSet,
) -> Result<()> {
    params.expect_same_layout(ema_set)?;
    for (e, p) in ema_set.flats.iter().zip(&params.flats) {
        ema(ctx, batch, decay, e, p)?;
    }
    Ok(())
}

/// One Adam step number `step` (1 for the first) on `param` with gradient `grad`.
pub fn adam(
    ctx: &GpuContext,
    batch: &mut Batch,
    opt: &Adam,
    step: u64,
    param: &Tensor,
    grad: &Tensor,
    moments: &Moments,
) -> Result<()> {
    if step == 0 {
        bail!("adam on `{}`: steps count from 1", param.name);
    }
    same_shapes(&[param, grad, &moments.m, &moments.v])?;
    // Bias corrections in f64 on the host, as PyTorch computes them in Python floats.
    let t = step.min(i32::MAX as u64) as i32;
    let bc1 = 1.0 - opt.beta1.powi(t);
    let bc2 = 1.0 - opt.beta2.powi(t);
    let p = Params {
        n: u32::try_from(param.numel())?,
        lr_step: (opt.lr / bc1) as f32,
        bc2_sqrt: bc2.sqrt() as f32,
        eps: opt.eps as f32,
        beta1: opt.beta1 as f32,
        beta2: opt.beta2 as f32,
        c1: (1.0 - opt.beta1) as f32,
        c2: (1.0 - opt.beta2) as f32,
    };
    let k = ctx.kernel(SHADER, "adam", &[])?;
    batch.dispatch(
        &k,
        Some(bytemuck::bytes_of(&p)),
        &[
            (1, param.into()),
            (2, grad.into()),
            (3, (&moments.m).into()),
            (4, (&moments.v).into()),
        ],
        ctx.grid_1d(param.numel(), WG),
    )
}

/// ema = decay * ema + (1 - decay) * param; decay 0 copies `param` exactly.
pub fn ema(
    ctx: &GpuContext,
    batch: &mut Batch,
    decay: f32,
    ema: &Tensor,
    param: &Tensor,
) -> Result<()> {
    if !(0.0..=1.0).contains(&decay) {
        bail!("ema of `{}`: decay {decay} is outside [0, 1]", param.name);
    }
    same_shapes(&[ema, param])?;
    let p = Params {
        n: u32::try_from(param.numel())?,
        beta1: decay,
        c1: (1.0 - decay as f64) as f32,
        ..Params::default()
    };
    let k = ctx.kernel(SHADER, "ema", &[])?;
    batch.dispatch(
        &k,
        Some(bytemuck::bytes_of(&p)),
        &[(1, ema.into()), (5, param.into())],
        ctx.grid_1d(param.numel(), WG),
    )
}
