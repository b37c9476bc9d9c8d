//! Host side of `shaders/mish.wgsl`: Mish forward and backward.

use crate::gpu::{Batch, GpuContext, Tensor};
use anyhow::Result;

const SHADER: &str = "mish";
const WG: u32 = 256;

/// Mirrors `Params` in the shader (checked by a layout test).
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Params {
    pub n: u32,
    pub _pad: [u32; 3],
}

fn dispatch(
    ctx: &GpuContext,
    batch: &mut Batch,
    entry: &'static str,
    binds: &[(u32, &Tensor)],
) -> Result<()> {
    let n = binds[0].1.numel();
    for (_, t) in &binds[1..] {
        t.expect_shape(&binds[0].1.shape)?;
    }
    let p = Params {
        n: n as u32,
        _pad: [0; 3],
    };
    let k = ctx.kernel(SHADER, entry, &[])?;
    let binds: Vec<_> = binds.iter().map(|(i, t)| (*i, (*t).into())).collect();
    batch.dispatch(&k, Some(bytemuck::bytes_of(&p)), &binds, ctx.grid_1d(n, WG))
}

/// y = x * tanh(softplus(x)); y has x's shape.
pub fn forward(ctx: &GpuContext, batch: &mut Batch, x: &Tensor, y: &Tensor) -> Result<()> {
    dispatch(ctx, batch, "forward", &[(1, x), (2, y)])
}

/// gx = gy * mish'(x), from the forward input x.
pub fn backward(
    ctx: &GpuContext,
    batch: &mut Batch,
    x: &Tensor,
    gy: &Tensor,
    gx: &Tensor,
) -> Result<()> {
    dispatch(ctx, batch, "backward", &[(1, x), (3, gy), (4, gx)])
}
