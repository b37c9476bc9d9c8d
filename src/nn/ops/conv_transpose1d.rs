//! ConvTranspose1d on the kernels of `shaders/conv1d.wgsl`: its forward is Conv1d's input
//! gradient and its input gradient is Conv1d's forward, with weight [C_in, C_out, k] read as a
//! Conv1d weight from the output side to the input side.
//!
//! y[b,o,l*stride + j - pad] += x[b,i,l] * w[i,o,j]; output length (L-1)*stride - 2 pad + k.

use super::conv1d::{Apply, Dir, Geom, dispatch_weight_grad, geometry};
use crate::gpu::{Batch, GpuContext, Tensor};
use anyhow::Result;

/// y = conv_transpose1d(x, w) + bias; x [B, C_in, L], w [C_in, C_out, k], y [B, C_out, L_out].
pub fn forward(
    ctx: &GpuContext,
    batch: &mut Batch,
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    y: &Tensor,
    g: Geom,
) -> Result<()> {
    Apply::new(Dir::Transposed, x, w, y)
        .with_bias(bias)
        .run(ctx, batch, g)
}

/// gx (+)= dL/dx [B, C_in, L] from gy [B, C_out, L_out].
pub fn input_grad(
    ctx: &GpuContext,
    batch: &mut Batch,
    gy: &Tensor,
    w: &Tensor,
    gx: &Tensor,
    g: Geom,
    accumulate: bool,
) -> Result<()> {
    Apply::new(Dir::Forward, gy, w, gx)
        .accumulating(accumulate)
        .run(ctx, batch, g)
}

/// gw (+)= dL/dw [C_in, C_out, k] from gy and the forward input x. The bias gradient is
/// `conv1d::bias_grad(gy)`.
pub fn weight_grad(
    ctx: &GpuContext,
    batch: &mut Batch,
    gy: &Tensor,
    x: &Tensor,
    gw: &Tensor,
    g: Geom,
    accumulate: bool,
) -> Result<()> {
    let p = geometry(gy, gw, x, g)?;
    dispatch_weight_grad(ctx, batch, p, x, gy, gw, accumulate)
}
