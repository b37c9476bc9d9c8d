//! Host side of `shaders/elementwise.wgsl`.

use crate::gpu::{Batch, Bind, GpuContext, Tensor};
use anyhow::{Result, bail};

const SHADER: &str = "elementwise";
const WG: u32 = 256;

/// Mirrors `Params` in the shader (checked by a layout test).
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Params {
    pub n: u32,
    pub alpha: f32,
    pub _pad0: u32,
    pub _pad1: u32,
}

fn same_len(a: &Tensor, b: &Tensor) -> Result<()> {
    if a.numel() != b.numel() {
        bail!(
            "tensor `{}` {:?} and `{}` {:?} differ in size",
            a.name,
            a.shape,
            b.name,
            b.shape
        );
    }
    Ok(())
}

fn params(n: usize, alpha: f32) -> Params {
    Params {
        n: n as u32,
        alpha,
        _pad0: 0,
        _pad1: 0,
    }
}

/// out = a + b
pub fn add(
    ctx: &GpuContext,
    batch: &mut Batch,
    a: &Tensor,
    b: &Tensor,
    out: &Tensor,
) -> Result<()> {
    same_len(a, b)?;
    same_len(a, out)?;
    let k = ctx.kernel(SHADER, "add", &[])?;
    let p = params(a.numel(), 0.0);
    batch.dispatch(
        &k,
        Some(bytemuck::bytes_of(&p)),
        &[(1, a.into()), (2, b.into()), (3, out.into())],
        ctx.grid_1d(a.numel(), WG),
    )
}

/// out = alpha * a
pub fn scale(
    ctx: &GpuContext,
    batch: &mut Batch,
    a: &Tensor,
    alpha: f32,
    out: &Tensor,
) -> Result<()> {
    same_len(a, out)?;
    let k = ctx.kernel(SHADER, "scale", &[])?;
    let p = params(a.numel(), alpha);
    batch.dispatch(
        &k,
        Some(bytemuck::bytes_of(&p)),
        &[(1, a.into()), (3, out.into())],
        ctx.grid_1d(a.numel(), WG),
    )
}

/// acc += alpha * b
pub fn axpy(
    ctx: &GpuContext,
    batch: &mut Batch,
    acc: &Tensor,
    alpha: f32,
    b: &Tensor,
) -> Result<()> {
    same_len(acc, b)?;
    let k = ctx.kernel(SHADER, "axpy", &[])?;
    let p = params(acc.numel(), alpha);
    let binds: [(u32, Bind); 2] = [(2, b.into()), (4, acc.into())];
    batch.dispatch(
        &k,
        Some(bytemuck::bytes_of(&p)),
        &binds,
        ctx.grid_1d(acc.numel(), WG),
    )
}
