//! Host side of `shaders/embed.wgsl`: the sinusoidal time embedding (a host-built table the
//! kernel gathers rows of), broadcasting a [B, C]
//! embedding over time and its backward, channel concat / split, and [B, R, S] transposes.

use crate::gpu::{Batch, Bind, DType, GpuContext, Tensor};
use anyhow::{Result, bail};

const SHADER: &str = "embed";
const WG: u32 = 256;
const FLAG_ACCUMULATE: u32 = 2;
const FLAG_ROWSCALE: u32 = 4;

/// Mirrors `Params` in the shader (checked by a layout test).
#[repr(C)]
#[derive(Clone, Copy, Default, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Params {
    pub b: u32,
    pub c: u32,
    pub l: u32,
    pub n: u32,
    pub dst_c: u32,
    pub dst_off: u32,
    pub src_off: u32,
    pub flags: u32,
    pub _pad: [u32; 4],
}

fn dims3(t: &Tensor) -> Result<[usize; 3]> {
    match t.shape[..] {
        [a, b, c] => Ok([a, b, c]),
        _ => bail!(
            "tensor `{}` has shape {:?}, expected [B, C, L]",
            t.name,
            t.shape
        ),
    }
}

fn go(
    ctx: &GpuContext,
    batch: &mut Batch,
    entry: &'static str,
    p: Params,
    binds: &[(u32, Bind)],
    threads: usize,
) -> Result<()> {
    let k = ctx.kernel(SHADER, entry, &[])?;
    batch.dispatch(
        &k,
        Some(bytemuck::bytes_of(&p)),
        binds,
        ctx.grid_1d(threads, WG),
    )
}

/// The dim/2 frequencies f_i = exp(-i ln(10000) / (dim/2 - 1)) in f32 as PyTorch builds them:
/// an f32 arange times the f32-rounded scale, then exp (rounded once from f64).
pub fn sinusoidal_freqs(dim: usize) -> Result<Vec<f32>> {
    if dim < 4 || !dim.is_multiple_of(2) {
        bail!("sinusoidal embedding: dim {dim} must be even and at least 4");
    }
    let neg_scale = (-(10000f64.ln()) / (dim / 2 - 1) as f64) as f32;
    Ok((0..dim / 2)
        .map(|i| ((i as f32 * neg_scale) as f64).exp() as f32)
        .collect())
}

/// Steps every U-Net's time table covers: the diffusion config refuses a larger K.
pub const TIME_STEPS_MAX: usize = 1024;

/// The sinusoidal embedding of steps 0..steps, [steps, dim], row t = [sin(a), cos(a)] with
/// a_i = f32(t) * f_i rounded to f32 as PyTorch forms it, and sin / cos taken in f64 and
/// rounded once: within half an f32 ulp of the truth of that argument.
pub fn sinusoidal_table(dim: usize, steps: usize) -> Result<Vec<f32>> {
    let freqs = sinusoidal_freqs(dim)?;
    let half = dim / 2;
    let mut out = vec![0f32; steps * dim];
    for (t, row) in out.chunks_exact_mut(dim).enumerate() {
        for (i, f) in freqs.iter().enumerate() {
            let a = (t as f32 * f) as f64;
            row[i] = a.sin() as f32;
            row[half + i] = a.cos() as f32;
        }
    }
    Ok(out)
}

/// out [B, dim] = table[t] for integer steps `t` (U32 [B]) and `table` [rows, dim] from
/// `sinusoidal_table`; a step >= rows gives NaN, so it cannot pass unnoticed.
pub fn sinusoidal(
    ctx: &GpuContext,
    batch: &mut Batch,
    t: &Tensor,
    table: &Tensor,
    out: &Tensor,
) -> Result<()> {
    if t.dtype != DType::U32 || t.shape.len() != 1 {
        bail!(
            "sinusoidal embedding: steps `{}` must be U32 [B], got {:?} {:?}",
            t.name,
            t.dtype,
            t.shape
        );
    }
    let (b, dim) = (t.shape[0], *out.shape.last().unwrap_or(&0));
    out.expect_shape(&[b, dim])?;
    let rows = table.shape.first().copied().unwrap_or(0);
    table.expect_shape(&[rows, dim])?;
    let p = Params {
        b: b as u32,
        c: dim as u32,
        l: rows as u32,
        ..Default::default()
    };
    go(
        ctx,
        batch,
        "time_rows",
        p,
        &[(2, out.into()), (3, t.into()), (4, table.into())],
        b * dim,
    )
}

/// acc[b, c, l] += e[b, c].
pub fn add_over_len(ctx: &GpuContext, batch: &mut Batch, e: &Tensor, acc: &Tensor) -> Result<()> {
    let [b, c, l] = dims3(acc)?;
    e.expect_shape(&[b, c])?;
    let p = Params {
        b: b as u32,
        c: c as u32,
        l: l as u32,
        ..Default::default()
    };
    go(
        ctx,
        batch,
        "add_over_len",
        p,
        &[(1, e.into()), (2, acc.into())],
        b * c * l,
    )
}

/// out[b, c] (+)= sum_l g[b, c, l] (the backward of `add_over_len`).
pub fn sum_over_len(
    ctx: &GpuContext,
    batch: &mut Batch,
    g: &Tensor,
    out: &Tensor,
    accumulate: bool,
) -> Result<()> {
    let [b, c, l] = dims3(g)?;
    out.expect_shape(&[b, c])?;
    let flags = if accumulate { FLAG_ACCUMULATE } else { 0 };
    let p = Params {
        b: b as u32,
        c: c as u32,
        l: l as u32,
        flags,
        ..Default::default()
    };
    go(
        ctx,
        batch,
        "sum_over_len",
        p,
        &[(1, g.into()), (2, out.into())],
        b * c,
    )
}

/// dst[:, dst_off..dst_off+n, :] (+)= src[:, src_off..src_off+n, :] for [B, C, L] tensors of
/// one B and L, each row b times `rowscale[b]` when given (the CFG mask, [B]). Concat is two
/// copies into one tensor; split is two copies out of it.
pub fn copy_channels(
    ctx: &GpuContext,
    batch: &mut Batch,
    (src, src_off): (&Tensor, usize),
    (dst, dst_off): (&Tensor, usize),
    n: usize,
    rowscale: Option<&Tensor>,
    accumulate: bool,
) -> Result<()> {
    let [b, c, l] = dims3(src)?;
    if let Some(m) = rowscale {
        m.expect_shape(&[b])?;
    }
    let [db, dc, dl] = dims3(dst)?;
    if db != b || dl != l || src_off + n > c || dst_off + n > dc {
        bail!(
            "copy_channels: channels {src_off}..{} of `{}` {:?} do not fit at {dst_off} in `{}` {:?}",
            src_off + n,
            src.name,
            src.shape,
            dst.name,
            dst.shape
        );
    }
    let flags = if accumulate { FLAG_ACCUMULATE } else { 0 }
        | if rowscale.is_some() { FLAG_ROWSCALE } else { 0 };
    let u = |v: usize| v as u32;
    let p = Params {
        b: u(b),
        c: u(c),
        l: u(l),
        n: u(n),
        dst_c: u(dc),
        dst_off: u(dst_off),
        src_off: u(src_off),
        flags,
        ..Default::default()
    };
    go(
        ctx,
        batch,
        "copy_channels",
        p,
        // without a row scale the shader never reads binding 5; src fills the slot
        &[
            (1, src.into()),
            (2, dst.into()),
            (5, rowscale.unwrap_or(src).into()),
        ],
        b * n * l,
    )
}

/// dst [B, S, R] = src [B, R, S] with the last two axes swapped.
pub fn transpose(ctx: &GpuContext, batch: &mut Batch, src: &Tensor, dst: &Tensor) -> Result<()> {
    let [b, r, s] = dims3(src)?;
    dst.expect_shape(&[b, s, r])?;
    let p = Params {
        b: b as u32,
        c: r as u32,
        l: s as u32,
        ..Default::default()
    };
    go(
        ctx,
        batch,
        "transpose",
        p,
        &[(1, src.into()), (2, dst.into())],
        b * r * s,
    )
}
