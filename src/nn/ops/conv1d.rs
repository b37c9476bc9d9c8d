//! Host side of `shaders/conv1d.wgsl`: Conv1d forward and its gradients. ConvTranspose1d
//! (`conv_transpose1d.rs`) runs on the same kernels with the roles of the two sides swapped.

use crate::gpu::{Batch, GpuContext, Kernel, Tensor};
use anyhow::{Result, bail};
use std::sync::Arc;

const SHADER: &str = "conv1d";
const WG: u32 = 64;
/// Register block: channels per workgroup x columns per thread. Small blocks suit a CPU
/// adapter; a real GPU can take up to 16 x 4 (the shader's MAX_RB / MAX_LB).
const RB: u32 = 4;
const LB: u32 = 4;
const FLAG_BIAS: u32 = 1;
const FLAG_ACCUMULATE: u32 = 2;

/// Mirrors `Params` in the shader (checked by a layout test).
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Params {
    pub b: u32,
    pub cx: u32,
    pub lx: u32,
    pub cy: u32,
    pub ly: u32,
    pub k: u32,
    pub stride: u32,
    pub pad: u32,
    pub flags: u32,
    pub _pad: [u32; 3],
}

/// Output length of a Conv1d: floor((L + 2 pad - k) / stride) + 1.
pub fn out_len(l: usize, k: usize, stride: usize, pad: usize) -> Result<usize> {
    if stride == 0 {
        bail!("conv1d: stride must be at least 1");
    }
    if l + 2 * pad < k {
        bail!("conv1d: length {l} with padding {pad} is shorter than the kernel {k}");
    }
    Ok((l + 2 * pad - k) / stride + 1)
}

fn dims3(t: &Tensor) -> Result<[usize; 3]> {
    match t.shape[..] {
        [a, b, c] => Ok([a, b, c]),
        _ => bail!(
            "tensor `{}` has shape {:?}, expected 3 dims",
            t.name,
            t.shape
        ),
    }
}

/// The geometry shared by every entry: x side [B, CX, LX], y side [B, CY, LY], w [CY, CX, K].
/// Checks that the three tensors agree and that LY is the conv output length of LX.
pub(crate) fn geometry(
    xs: &Tensor,
    w: &Tensor,
    ys: &Tensor,
    stride: usize,
    pad: usize,
) -> Result<Params> {
    let [b, cx, lx] = dims3(xs)?;
    let [cy, wcx, k] = dims3(w)?;
    let [yb, ycy, ly] = dims3(ys)?;
    if wcx != cx || ycy != cy || yb != b {
        bail!(
            "conv1d: weight `{}` {:?} does not connect `{}` {:?} and `{}` {:?}",
            w.name,
            w.shape,
            xs.name,
            xs.shape,
            ys.name,
            ys.shape
        );
    }
    let want = out_len(lx, k, stride, pad)?;
    if ly != want {
        bail!(
            "conv1d: `{}` has length {ly}, but k {k} stride {stride} pad {pad} maps length {lx} of `{}` to {want}",
            ys.name,
            xs.name
        );
    }
    let u = |v: usize| v as u32;
    Ok(Params {
        b: u(b),
        cx: u(cx),
        lx: u(lx),
        cy: u(cy),
        ly: u(ly),
        k: u(k),
        stride: u(stride),
        pad: u(pad),
        flags: 0,
        _pad: [0; 3],
    })
}

fn check_bias(bias: &Tensor, c: u32) -> Result<()> {
    bias.expect_shape(&[c as usize])
}

/// Workgroup width and columns per invocation for one dispatch over `ncol` columns.
#[derive(Clone, Copy)]
struct Launch {
    wg: u32,
    lb: u32,
}

impl Launch {
    /// LB columns per invocation unless that leaves fewer invocations than one SIMD vector of a
    /// CPU adapter (8) or a GPU warp (32); then a workgroup just wide enough, up to WG. Idle
    /// lanes would run the whole loop for nothing.
    fn new(ctx: &GpuContext, ncol: usize) -> Launch {
        let min = if ctx.is_software() { 8 } else { 32 };
        let mut lb = LB;
        while lb > 1 && ncol.div_ceil(lb as usize) < min as usize {
            lb /= 2;
        }
        let wg = (ncol.div_ceil(lb as usize).next_power_of_two() as u32).clamp(min, WG);
        Launch { wg, lb }
    }

    fn kernel(self, ctx: &GpuContext, entry: &'static str) -> Result<Arc<Kernel>> {
        let c = [
            ("WG", self.wg as f64),
            ("RB", RB as f64),
            ("LB", self.lb as f64),
        ];
        ctx.kernel(SHADER, entry, &c)
    }

    /// Workgroups for `ncol` columns by `channels` (RB per workgroup).
    fn grid(self, ctx: &GpuContext, ncol: usize, channels: u32) -> Result<[u32; 3]> {
        let x = ncol.div_ceil((self.wg * self.lb) as usize);
        let y = channels.div_ceil(RB) as usize;
        let max = ctx.limits.max_compute_workgroups_per_dimension as usize;
        if x > max || y > max {
            bail!(
                "conv1d: {ncol} columns x {channels} channels need more than {max} workgroups per dimension"
            );
        }
        Ok([x as u32, y as u32, 1])
    }
}

/// Which way a conv entry maps: `Forward` writes the y side from the x side (bias over CY),
/// `Transposed` the x side from the y side (bias over CX).
#[derive(Clone, Copy, PartialEq, Eq)]
pub(crate) enum Dir {
    Forward,
    Transposed,
}

/// The `forward` or `transposed` entry; `accumulate` adds into `dst` instead of overwriting.
#[allow(clippy::too_many_arguments)]
pub(crate) fn dispatch_apply(
    ctx: &GpuContext,
    batch: &mut Batch,
    dir: Dir,
    mut p: Params,
    src: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    dst: &Tensor,
    accumulate: bool,
) -> Result<()> {
    let (entry, c, l) = match dir {
        Dir::Forward => ("forward", p.cy, p.ly),
        Dir::Transposed => ("transposed", p.cx, p.lx),
    };
    if let Some(bt) = bias {
        check_bias(bt, c)?;
    }
    p.flags = flags(bias.is_some(), accumulate);
    let ncol = p.b as usize * l as usize;
    let launch = Launch::new(ctx, ncol);
    let (k, groups) = (launch.kernel(ctx, entry)?, launch.grid(ctx, ncol, c)?);
    // Without a bias the shader never reads binding 3; any read-only buffer fills the slot.
    let bias = bias.unwrap_or(w);
    batch.dispatch(
        &k,
        Some(bytemuck::bytes_of(&p)),
        &[
            (1, src.into()),
            (2, w.into()),
            (3, bias.into()),
            (4, dst.into()),
        ],
        groups,
    )
}

/// `weight_grad` entry: gw [CY, CX, K] from the y side `ys` and the x side `xs`.
pub(crate) fn dispatch_weight_grad(
    ctx: &GpuContext,
    batch: &mut Batch,
    mut p: Params,
    ys: &Tensor,
    xs: &Tensor,
    gw: &Tensor,
    accumulate: bool,
) -> Result<()> {
    gw.expect_shape(&[p.cy as usize, p.cx as usize, p.k as usize])?;
    p.flags = flags(false, accumulate);
    let ncol = (p.cx * p.k) as usize;
    let launch = Launch::new(ctx, ncol);
    let (k, groups) = (
        launch.kernel(ctx, "weight_grad")?,
        launch.grid(ctx, ncol, p.cy)?,
    );
    batch.dispatch(
        &k,
        Some(bytemuck::bytes_of(&p)),
        &[(1, ys.into()), (4, gw.into()), (5, xs.into())],
        groups,
    )
}

/// gb[c] (+)= sum over batch and length of g [B, C, L] (the bias gradient of any conv).
pub fn bias_grad(
    ctx: &GpuContext,
    batch: &mut Batch,
    g: &Tensor,
    gb: &Tensor,
    accumulate: bool,
) -> Result<()> {
    let [b, c, l] = dims3(g)?;
    gb.expect_shape(&[c])?;
    let p = Params {
        b: b as u32,
        cy: c as u32,
        ly: l as u32,
        flags: flags(false, accumulate),
        ..bytemuck::Zeroable::zeroed()
    };
    let k = Launch { wg: WG, lb: 1 }.kernel(ctx, "bias_grad")?;
    batch.dispatch(
        &k,
        Some(bytemuck::bytes_of(&p)),
        &[(1, g.into()), (4, gb.into())],
        ctx.grid_1d(c, WG),
    )
}

fn flags(bias: bool, accumulate: bool) -> u32 {
    (if bias { FLAG_BIAS } else { 0 }) | (if accumulate { FLAG_ACCUMULATE } else { 0 })
}

/// y = conv1d(x, w) + bias; x [B, C_in, L], w [C_out, C_in, k], y [B, C_out, L_out].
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
    let p = geometry(x, w, y, stride, pad)?;
    dispatch_apply(ctx, batch, Dir::Forward, p, x, w, bias, y, false)
}

/// gx (+)= dL/dx from gy [B, C_out, L_out]; `accumulate` adds into gx instead of overwriting.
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
    let p = geometry(gx, w, gy, stride, pad)?;
    dispatch_apply(ctx, batch, Dir::Transposed, p, gy, w, None, gx, accumulate)
}

/// gw (+)= dL/dw [C_out, C_in, k] from gy and the forward input x.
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
    let p = geometry(x, gw, gy, stride, pad)?;
    dispatch_weight_grad(ctx, batch, p, gy, x, gw, accumulate)
}
