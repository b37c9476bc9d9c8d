//! ConvTranspose1d on the kernels of `shaders/conv1d.wgsl`: its forward is Conv1d's input
//! gradient and its input gradient is Conv1d's forward, with weight [C_in, C_out, k] read as a
//! Conv1d weight from the output side to the input side.
//!
//! y[b,o,l*stride + j - pad] += x[b,i,l] * w[i,o,j]; output length (L-1)*stride - 2 pad + k.

use super::conv1d::{Dir, dispatch_apply, dispatch_weight_grad, geometry};
use crate::gpu::{Batch, GpuContext, Tensor};
use anyhow::Result;

/// y = conv_transpose1d(x, w) + bias; x [B, C_in, L], w [C_in, C_out, k], y [B, C_out, L_out].
#[allow(clippy::too_many_arguments)]
pub fn forward(
    ctx: &GpuContext,
    batch: &mut Batch,
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    y: &Tensor,
    stride: usize,
    pad: usize,
) -> Result<()> {
    let p = geometry(y, w, x, stride, pad)?;
    dispatch_apply(ctx, batch, Dir::Transposed, p, x, w, bias, y, false)
}

/// gx (+)= dL/dx [B, C_in, L] from gy [B, C_out, L_out].
#[allow(clippy::too_many_arguments)]
pub fn input_grad(
    ctx: &GpuContext,
    batch: &mut Batch,
    gy: &Tensor,
    w: &Tensor,
    gx: &Tensor,
    stride: usize,
    pad: usize,
    accumulate: bool,
) -> Result<()> {
    let p = geometry(gy, w, gx, stride, pad)?;
    dispatch_apply(ctx, batch, Dir::Forward, p, gy, w, None, gx, accumulate)
}

/// gw (+)= dL/dw [C_in, C_out, k] from gy and the forward input x. The bias gradient is
/// `conv1d::bias_grad(gy)`.
#[allow(clippy::too_many_arguments)]
pub fn weight_grad(
    ctx: &GpuContext,
    batch: &mut Batch,
    gy: &Tensor,
    x: &Tensor,
    gw: &Tensor,
    stride: usize,
    pad: usize,
    accumulate: bool,
) -> Result<()> {
    let p = geometry(gy, gw, x, stride, pad)?;
    dispatch_weight_grad(ctx, batch, p, x, gy, gw, accumulate)
}
