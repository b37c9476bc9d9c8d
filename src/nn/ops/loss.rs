//! Host side of `shaders/loss.wgsl`: the diffusion loss, a weighted mean squared error.

use crate::gpu::{Batch, GpuContext, Tensor};
use anyhow::{Result, bail};

const SHADER: &str = "loss";
const WG: u32 = 256;

/// Mirrors `Params` in the shader (checked by a layout test).
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Params {
    pub n: u32,
    pub wn: u32,
    pub scale: f32,
    pub _pad0: u32,
}

/// pred and target [B, ...rest]; weights has the shape `rest` (broadcast over the batch) or
/// pred's own (a weight per value).
fn params(pred: &Tensor, target: &Tensor, weights: &Tensor, scale: f32) -> Result<Params> {
    target.expect_shape(&pred.shape)?;
    let fits = weights.shape == pred.shape || weights.shape[..] == pred.shape[1..];
    if pred.shape.len() < 2 || !fits {
        bail!(
            "weighted mse: weights `{}` {:?} must match `{}` {:?}, with or without its batch axis",
            weights.name,
            weights.shape,
            pred.name,
            pred.shape
        );
    }
    Ok(Params {
        n: pred.numel() as u32,
        wn: weights.numel() as u32,
        scale,
        _pad0: 0,
    })
}

/// loss [1] = mean(weights * (pred - target)^2).
pub fn mse_forward(
    ctx: &GpuContext,
    batch: &mut Batch,
    pred: &Tensor,
    target: &Tensor,
    weights: &Tensor,
    loss: &Tensor,
) -> Result<()> {
    let p = params(pred, target, weights, 1.0)?;
    loss.expect_shape(&[1])?;
    let k = ctx.kernel(SHADER, "mse_forward", &[("WG", WG as f64)])?;
    batch.dispatch(
        &k,
        Some(bytemuck::bytes_of(&p)),
        &[
            (1, pred.into()),
            (2, target.into()),
            (3, weights.into()),
            (4, loss.into()),
        ],
        [1, 1, 1],
    )
}

/// gpred = scale * dloss/dpred (the target's gradient is its negative).
pub fn mse_grad(
    ctx: &GpuContext,
    batch: &mut Batch,
    pred: &Tensor,
    target: &Tensor,
    weights: &Tensor,
    scale: f32,
    gpred: &Tensor,
) -> Result<()> {
    let p = params(pred, target, weights, scale)?;
    gpred.expect_shape(&pred.shape)?;
    let k = ctx.kernel(SHADER, "mse_grad", &[("WG", WG as f64)])?;
    batch.dispatch(
        &k,
        Some(bytemuck::bytes_of(&p)),
        &[
            (1, pred.into()),
            (2, target.into()),
            (3, weights.into()),
            (4, gpred.into()),
        ],
        ctx.grid_1d(pred.numel(), WG),
    )
}
