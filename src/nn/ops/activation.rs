//! Host side of `shaders/activation.wgsl`: ReLU forward and backward.

use crate::gpu::{Batch, Bind, GpuContext, Tensor};
use anyhow::{Result, bail};

const SHADER: &str = "activation";
const WG: u32 = 256;

/// Mirrors `Params` in the shader (checked by a layout test).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Params {
    pub n: u32,
    pub _pad0: u32,
    pub _pad1: u32,
    pub _pad2: u32,
}

/// Fails unless every tensor has the first one's shape.
pub(crate) fn same_shapes(ts: &[&Tensor]) -> Result<()> {
    for t in &ts[1..] {
        if t.shape != ts[0].shape {
            bail!(
                "tensor `{}` {:?} and `{}` {:?} differ in shape",
                ts[0].name,
                ts[0].shape,
                t.name,
                t.shape
            );
        }
    }
    Ok(())
}

fn run(
    ctx: &GpuContext,
    batch: &mut Batch,
    entry: &'static str,
    binds: &[(u32, Bind)],
    n: usize,
) -> Result<()> {
    let k = ctx.kernel(SHADER, entry, &[])?;
    let p = Params {
        n: u32::try_from(n)?,
        ..Params::default()
    };
    batch.dispatch(&k, Some(bytemuck::bytes_of(&p)), binds, ctx.grid_1d(n, WG))
}

/// y = max(x, 0)
pub fn relu(ctx: &GpuContext, batch: &mut Batch, x: &Tensor, y: &Tensor) -> Result<()> {
    same_shapes(&[x, y])?;
    run(
        ctx,
        batch,
        "relu",
        &[(1, x.into()), (3, y.into())],
        x.numel(),
    )
}

/// dx = dy where the forward output `y` is positive, else 0.
pub fn relu_backward(
    ctx: &GpuContext,
    batch: &mut Batch,
    y: &Tensor,
    dy: &Tensor,
    dx: &Tensor,
) -> Result<()> {
    same_shapes(&[y, dy, dx])?;
    let binds = [(1, y.into()), (2, dy.into()), (3, dx.into())];
    run(ctx, batch, "relu_backward", &binds, y.numel())
}
