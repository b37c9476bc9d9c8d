//! Host side of `shaders/group_norm.wgsl`: GroupNorm forward (saving per-group mean and rstd)
//! and backward (input, gamma and beta gradients).

use crate::gpu::{Batch, GpuContext, Tensor};
use anyhow::{Result, bail};

const SHADER: &str = "group_norm";
const WG: u32 = 64;
/// PyTorch's default, used by every GroupNorm in the U-Net.
pub const EPS: f32 = 1e-5;

/// Mirrors `Params` in the shader (checked by a layout test).
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Params {
    pub b: u32,
    pub c: u32,
    pub l: u32,
    pub g: u32,
    pub eps: f32,
    pub flags: u32,
    pub _pad: [u32; 2],
}

/// Shape of the saved statistics for x [B, C, L]: [B, G, 2] (mean, rstd).
pub fn stats_shape(b: usize, groups: usize) -> [usize; 3] {
    [b, groups, 2]
}

fn params(x: &Tensor, gamma: &Tensor, groups: usize, others: &[&Tensor]) -> Result<Params> {
    let [b, c, l] = match x.shape[..] {
        [b, c, l] => [b, c, l],
        _ => bail!(
            "group_norm: `{}` has shape {:?}, expected [B, C, L]",
            x.name,
            x.shape
        ),
    };
    if groups == 0 || !c.is_multiple_of(groups) {
        bail!(
            "group_norm: `{}` has {c} channels, not divisible into {groups} groups",
            x.name
        );
    }
    gamma.expect_shape(&[c])?;
    for t in others {
        if t.shape.len() == 1 {
            t.expect_shape(&[c])?;
        } else if t.shape.len() == 3 && t.shape[2] == 2 && t.shape[..2] == [b, groups] {
            continue;
        } else {
            t.expect_shape(&x.shape)?;
        }
    }
    Ok(Params {
        b: b as u32,
        c: c as u32,
        l: l as u32,
        g: groups as u32,
        eps: EPS,
        flags: 0,
        _pad: [0; 2],
    })
}

fn group_grid(ctx: &GpuContext, p: &Params) -> [u32; 3] {
    // one workgroup per (b, g): fold into 2-D like grid_1d, with a group size of 1
    ctx.grid_1d((p.b * p.g) as usize, 1)
}

/// y = groupnorm(x) * gamma + beta; writes `stats` [B, G, 2] for `backward`.
#[allow(clippy::too_many_arguments)]
pub fn forward(
    ctx: &GpuContext,
    batch: &mut Batch,
    x: &Tensor,
    gamma: &Tensor,
    beta: &Tensor,
    groups: usize,
    y: &Tensor,
    stats: &Tensor,
) -> Result<()> {
    let p = params(x, gamma, groups, &[beta, y, stats])?;
    stats.expect_shape(&stats_shape(p.b as usize, groups))?;
    let k = ctx.kernel(SHADER, "forward", &[("WG", WG as f64)])?;
    batch.dispatch(
        &k,
        Some(bytemuck::bytes_of(&p)),
        &[
            (1, x.into()),
            (2, gamma.into()),
            (3, beta.into()),
            (4, y.into()),
            (5, stats.into()),
        ],
        group_grid(ctx, &p),
    )
}

/// Gradients from gy: gx [B, C, L], ggamma and gbeta [C]. `x` and `stats` are the forward's;
/// `accumulate_affine` adds into ggamma / gbeta (gx is always overwritten).
#[allow(clippy::too_many_arguments)]
pub fn backward(
    ctx: &GpuContext,
    batch: &mut Batch,
    x: &Tensor,
    gamma: &Tensor,
    stats: &Tensor,
    groups: usize,
    gy: &Tensor,
    gx: &Tensor,
    ggamma: &Tensor,
    gbeta: &Tensor,
    accumulate_affine: bool,
) -> Result<()> {
    let mut p = params(x, gamma, groups, &[gy, gx, ggamma, gbeta, stats])?;
    stats.expect_shape(&stats_shape(p.b as usize, groups))?;
    let pb = bytemuck::bytes_of(&p);
    let k = ctx.kernel(SHADER, "backward_x", &[("WG", WG as f64)])?;
    batch.dispatch(
        &k,
        Some(pb),
        &[
            (1, x.into()),
            (2, gamma.into()),
            (6, gy.into()),
            (7, gx.into()),
            (8, stats.into()),
        ],
        group_grid(ctx, &p),
    )?;
    let k = ctx.kernel(SHADER, "backward_affine", &[("WG", WG as f64)])?;
    p.flags = if accumulate_affine { 2 } else { 0 };
    batch.dispatch(
        &k,
        Some(bytemuck::bytes_of(&p)),
        &[
            (1, x.into()),
            (6, gy.into()),
            (8, stats.into()),
            (9, ggamma.into()),
            (10, gbeta.into()),
        ],
        ctx.grid_1d(p.c as usize, WG),
    )
}
