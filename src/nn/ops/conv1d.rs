//! Host side of `shaders/conv1d.wgsl`: Conv1d forward and its gradients. ConvTranspose1d
//! (`conv_transpose1d.rs`) runs on the same kernels with the roles of the two sides swapped.

use crate::gpu::pipeline_cache::UNIFORM_WINDOW_FLOATS;
use crate::gpu::tune::{self, Variant as _};
use crate::gpu::{Batch, Bind, DType, GpuContext, Kernel, Tensor};
use anyhow::{Result, bail};
use std::sync::Arc;

const SHADER: &str = "conv1d";
/// The tuner's name for this family (one choice per entry and shape).
pub const FAMILY: &str = "conv1d";
const WG: u32 = 64;
/// The Direct variant's register block: channels per workgroup x columns per thread.
const RB: u32 = 4;
const LB: u32 = 4;
const FLAG_BIAS: u32 = 1;
const FLAG_ACCUMULATE: u32 = 2;
/// A uniform-window chunk starts from the running sums the previous one wrote ...
const FLAG_RESUME: u32 = 4;
/// ... and writes its own raw for the next (`*_uniform` in shaders/conv1d.wgsl).
const FLAG_PARTIAL: u32 = 8;

/// Mirrors `Params` in the shader (checked by a layout test).
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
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
    /// The uniform-window variant's chunk: first batch row (`b` is then the chunk's rows) and
    /// channel range [c0, c1) (see [`Variant::Uniform`]).
    pub b0: u32,
    pub c0: u32,
    pub c1: u32,
    /// Read by the fused block entries only (`conv_norm.rs`): output groups, groups per
    /// workgroup, epilogue flags, GroupNorm's eps and the epilogue's placement.
    pub g: u32,
    pub gpw: u32,
    pub nflags: u32,
    pub eps: f32,
    pub emb_row0: u32,
    pub copy_c: u32,
    pub copy_off: u32,
    pub _pad: u32,
}

/// Stride and padding of one convolution.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Geom {
    pub stride: usize,
    pub pad: usize,
}

impl Geom {
    pub fn new(stride: usize, pad: usize) -> Geom {
        Geom { stride, pad }
    }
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
pub(crate) fn geometry(xs: &Tensor, w: &Tensor, ys: &Tensor, g: Geom) -> Result<Params> {
    let Geom { stride, pad } = g;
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
        ..bytemuck::Zeroable::zeroed()
    })
}

fn check_bias(bias: &Tensor, c: u32) -> Result<()> {
    bias.expect_shape(&[c as usize])
}

/// Which of the file's three sums a dispatch runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Entry {
    /// y side from x side (Conv1d forward, ConvTranspose1d input gradient).
    Forward,
    /// x side from y side (Conv1d input gradient, ConvTranspose1d forward).
    Transposed,
    /// gw [CY, CX, K] from both sides.
    WeightGrad,
}

impl Entry {
    /// The profile's family name, whatever variant runs the entry.
    pub fn family(self) -> &'static str {
        match self {
            Entry::Forward => "conv1d::forward",
            Entry::Transposed => "conv1d::transposed",
            Entry::WeightGrad => "conv1d::weight_grad",
        }
    }

    /// Output channels (split over workgroups) and columns (split over invocations).
    fn extent(self, p: &Params) -> (u32, usize) {
        match self {
            Entry::Forward => (p.cy, p.b as usize * p.ly as usize),
            Entry::Transposed => (p.cx, p.b as usize * p.lx as usize),
            Entry::WeightGrad => (p.cy, (p.cx * p.k) as usize),
        }
    }
}

/// How an entry spreads its work over invocations (shaders/conv1d.wgsl). The variants the tuner
/// picks among ([`Variant::tuned`]) sum each output in the same order with the same fused
/// multiply-adds, so they agree bit for bit (tested); which one runs is measured per shape
/// (`gpu::tune`) or [`Variant::default_for`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Variant {
    /// The first kernels: an RB x LB block per invocation indexed through one array, the
    /// workgroup just wide enough for the columns, taps outside the channel loop. Kept as the
    /// baseline the benchmark beats (forced only; the tuner never picks it).
    Direct,
    /// `br` channels x 4 columns (`wg` apart) per invocation in vec4 registers, `wg`
    /// invocations per workgroup (the `*_blocked` entries).
    Blocked { br: u32, wg: u32 },
    /// `br` channels x 4 neighbouring positions per invocation, each channel's inputs loaded as
    /// three aligned vec4s shared by every tap (`forward_window`, `transposed_window`; stride 1,
    /// lengths a multiple of 4, see [`Variant::applies`]).
    Window { br: u32, wg: u32 },
    /// `Window` with the weights first rearranged (one small dispatch) so that 4 neighbouring
    /// output channels of a (summed channel, tap) are one vec4: BR/4 vector loads where
    /// `Window` makes BR scalar ones (`*_window_wt`; `br` and the block's channel count
    /// multiples of 4).
    WindowT { br: u32, wg: u32 },
    /// `Blocked`'s work split and summation order with both operands read through 64 KiB
    /// uniform windows (the `*_uniform` entries), one dispatch per chunk of batch rows and
    /// channels that fits them ([`uniform_chunks`]). On lavapipe a storage load runs lane by
    /// lane and a uniform one as a vector gather (docs/kernels.md). One chunk agrees with
    /// `Blocked` bit for bit; a later chunk of summed channels or batch rows adds its partial sum.
    Uniform { br: u32, wg: u32 },
    /// `Uniform`'s windows and chunks with whole rows of positions (4 LQ, LQ <= 4; stride 1,
    /// same length in and out): the forward and transposed entries hold a row x `br` channels
    /// per invocation, so each weight they gather feeds the row's positions instead of 4
    /// (`forward_rows`, `transposed_rows`); the weight gradient holds one summed channel x
    /// `br` output channels x every tap, so each gy value it gathers feeds k sums
    /// (`weight_grad_rows`).
    Rows { br: u32, wg: u32 },
    /// 64 output channels x 64 columns per workgroup of 256 invocations, each input-channel
    /// chunk staged in workgroup memory (`forward_tiled`; the forward entry, k <= 5): the GPU
    /// form. On a CPU adapter its barriers cost more than the reuse saves, which the tuner
    /// measures.
    Tiled,
}

/// Taps the blocked and window entries hold per invocation (the shader's MAX_K).
pub(crate) const MAX_K: u32 = 8;
/// Vec4s of positions a `Rows` invocation holds (the shader's MAX_LQ).
const MAX_LQ: u32 = 4;
/// Taps the tiled entry's workgroup tiles hold (the shader's TILE_K), and its tile edge.
const TILE_K: u32 = 5;
const TILE: u32 = 64;

impl crate::gpu::tune::Variant for Variant {
    fn label(&self) -> String {
        match self {
            Variant::Direct => "direct".into(),
            Variant::Blocked { br, wg } => format!("blocked-br{br}-wg{wg}"),
            Variant::Window { br, wg } => format!("window-br{br}-wg{wg}"),
            Variant::WindowT { br, wg } => format!("window-wt-br{br}-wg{wg}"),
            Variant::Uniform { br, wg } => format!("uniform-br{br}-wg{wg}"),
            Variant::Rows { br, wg } => format!("rows-br{br}-wg{wg}"),
            Variant::Tiled => "tiled".into(),
        }
    }

    fn tuned(&self) -> bool {
        *self != Variant::Direct
    }
}

impl Variant {
    /// Every variant: the baseline and each block shape of the blocked and window entries.
    pub fn all() -> &'static [Variant] {
        static ALL: std::sync::OnceLock<Vec<Variant>> = std::sync::OnceLock::new();
        ALL.get_or_init(|| {
            let mut v = vec![Variant::Direct, Variant::Tiled];
            for wg in [8, 32, 64] {
                for br in [4, 8, 16] {
                    v.push(Variant::Blocked { br, wg });
                    v.push(Variant::Window { br, wg });
                    v.push(Variant::Uniform { br, wg });
                    v.push(Variant::WindowT { br, wg });
                }
                // a row of up to 16 positions x br channels: past 32 sums an invocation spills
                for br in [2, 4, 8] {
                    v.push(Variant::Rows { br, wg });
                }
            }
            v
        })
    }

    /// Whether this variant can run entry `e` on geometry `p`.
    pub fn applies(self, e: Entry, p: &Params) -> bool {
        match self {
            Variant::Direct => true,
            Variant::Blocked { .. } | Variant::Uniform { .. } => {
                e == Entry::WeightGrad || p.k <= MAX_K
            }
            Variant::Window { .. } => e != Entry::WeightGrad && aligned_taps(p),
            Variant::WindowT { br, wg } => {
                let blocked = match e {
                    Entry::Forward => p.cy,
                    Entry::Transposed => p.cx,
                    Entry::WeightGrad => return false,
                };
                br.is_multiple_of(4)
                    && blocked.is_multiple_of(4)
                    && Variant::Window { br, wg }.applies(e, p)
            }
            // whole rows of up to 4 MAX_LQ positions in registers
            Variant::Rows { .. } => p.lx <= 4 * MAX_LQ && aligned_taps(p),
            Variant::Tiled => e == Entry::Forward && p.k <= TILE_K,
        }
    }

    /// The variant that runs with tuning off: blocked, 8 channels, 32 invocations.
    pub fn default_for(e: Entry, p: &Params) -> Variant {
        let v = Variant::Blocked { br: 8, wg: 32 };
        if v.applies(e, p) { v } else { Variant::Direct }
    }

    fn entry_point(self, e: Entry) -> &'static str {
        match (self, e) {
            (Variant::Direct, Entry::Forward) => "forward",
            (Variant::Direct, Entry::Transposed) => "transposed",
            (Variant::Direct, Entry::WeightGrad) => "weight_grad",
            (Variant::Blocked { .. }, Entry::Forward) => "forward_blocked",
            (Variant::Blocked { .. }, Entry::Transposed) => "transposed_blocked",
            (Variant::Blocked { .. }, Entry::WeightGrad) => "weight_grad_blocked",
            (Variant::Window { .. }, Entry::Forward) => "forward_window",
            (Variant::WindowT { .. }, Entry::Forward) => "forward_window_wt",
            (Variant::Uniform { .. }, Entry::Forward) => "forward_uniform",
            (Variant::Uniform { .. }, Entry::Transposed) => "transposed_uniform",
            (Variant::Uniform { .. }, Entry::WeightGrad) => "weight_grad_uniform",
            (Variant::Rows { .. }, Entry::Forward) => "forward_rows",
            (Variant::Rows { .. }, Entry::Transposed) => "transposed_rows",
            (Variant::Rows { .. }, Entry::WeightGrad) => "weight_grad_rows",
            // not applicable (`applies`); never launched
            (Variant::Window { .. }, _) => "transposed_window",
            (Variant::WindowT { .. }, _) => "transposed_window_wt",
            (Variant::Tiled, _) => "forward_tiled",
        }
    }

    /// The binding the shader reads the source through: the window entries read it as vec4s.
    fn source_binding(self) -> u32 {
        match self {
            Variant::Window { .. } | Variant::WindowT { .. } => 6,
            _ => 1,
        }
    }

    /// The pipeline and the workgroup grid for entry `e` on geometry `p`.
    fn launch(self, ctx: &GpuContext, e: Entry, p: &Params) -> Result<(Arc<Kernel>, [u32; 3])> {
        if !self.applies(e, p) {
            bail!("conv1d: variant {self:?} does not apply to {e:?} on {p:?}");
        }
        let (mut channels, ncol) = e.extent(p);
        if let (Variant::Uniform { .. } | Variant::Rows { .. }, Entry::Forward) = (self, e) {
            channels = p.c1 - p.c0;
        }
        let taps = |c: &mut Vec<(&'static str, f64)>| {
            if e != Entry::WeightGrad {
                c.push(("KT", p.k as f64));
            }
        };
        let (consts, per_group, rows) = match self {
            Variant::Direct => {
                let (wg, lb) = direct_shape(ctx, ncol);
                let c = vec![("WG", wg as f64), ("RB", RB as f64), ("LB", lb as f64)];
                (c, wg * lb, RB)
            }
            Variant::Blocked { br, wg } | Variant::Uniform { br, wg } => {
                let mut c = vec![("WG", wg as f64), ("BR", br as f64)];
                taps(&mut c);
                (c, wg * 4, br)
            }
            Variant::Window { br, wg } | Variant::WindowT { br, wg } => {
                let mut c = vec![("WG", wg as f64), ("BR", br as f64), ("PT", p.pad as f64)];
                taps(&mut c);
                (c, wg * 4, br)
            }
            Variant::Tiled => {
                let mut c = Vec::new();
                taps(&mut c);
                (c, TILE, TILE)
            }
            Variant::Rows { br, wg } => {
                let lq = (p.ly / 4) as f64;
                let mut c = vec![("WG", wg as f64), ("BR", br as f64), ("PT", p.pad as f64)];
                taps(&mut c);
                c.push(("LQ", lq));
                if e == Entry::WeightGrad {
                    c.push(("KT", p.k as f64));
                }
                // one invocation per row (ncol / ly of them), or per summed channel and its
                // k taps for the weight gradient
                let per = if e == Entry::WeightGrad { p.k } else { p.ly };
                (c, wg * per, br)
            }
        };
        let x = ncol.div_ceil(per_group as usize);
        let y = channels.div_ceil(rows) as usize;
        let max = ctx.limits.max_compute_workgroups_per_dimension as usize;
        if x > max || y > max {
            bail!(
                "conv1d: {ncol} columns x {channels} channels need more than {max} workgroups per dimension"
            );
        }
        Ok((
            ctx.kernel(SHADER, self.entry_point(e), &consts)?,
            [x as u32, y as u32, 1],
        ))
    }

    /// `binds` as this variant's entry reads them.
    fn bindings(self, binds: &[(u32, Bind)]) -> Vec<(u32, Bind)> {
        let src = self.source_binding();
        binds
            .iter()
            .map(|(i, b)| (if *i == 1 { src } else { *i }, b.clone()))
            .collect()
    }
}

/// Where the window and row entries apply: stride 1, the same length in and out, a multiple of
/// 4, and every tap of a vec4 of positions within the vec4s either side of it (pad <= 4,
/// k - 1 - pad <= 4).
fn aligned_taps(p: &Params) -> bool {
    p.stride == 1 && p.lx == p.ly && p.lx.is_multiple_of(4) && p.pad <= 4 && p.k <= p.pad + 5
}

/// One dispatch of a variant: its pipeline, parameters, bindings and grid.
struct Launch {
    kernel: Arc<Kernel>,
    params: Params,
    binds: Vec<(u32, Bind)>,
    groups: [u32; 3],
    /// Whether it does the entry's multiply-adds (`WindowT`'s weight rearrangement does none).
    sums: bool,
}

impl Variant {
    /// The dispatches that run entry `e` on geometry `p` with `binds`: one, or for `Uniform`
    /// one per chunk; None where `Uniform`'s windows cannot hold the operands.
    fn plan(
        self,
        ctx: &GpuContext,
        e: Entry,
        p: &Params,
        binds: &[(u32, Bind)],
    ) -> Result<Option<Vec<Launch>>> {
        let one = |params: Params, binds: Vec<(u32, Bind)>| -> Result<Launch> {
            let (kernel, groups) = self.launch(ctx, e, &params)?;
            Ok(Launch {
                kernel,
                params,
                binds,
                groups,
                sums: true,
            })
        };
        if let Variant::WindowT { .. } = self {
            return self.plan_wt(ctx, e, p, binds, one).map(Some);
        }
        if !matches!(self, Variant::Uniform { .. } | Variant::Rows { .. }) {
            return Ok(Some(vec![one(*p, self.bindings(binds))?]));
        }
        let Some(windows) = uniform_windows(ctx, e, p, binds)? else {
            return Ok(None);
        };
        let mut out = Vec::with_capacity(windows.len());
        for (ch, sw, ow) in windows {
            let mut q = *p;
            q.b = ch.rows as u32;
            (q.b0, q.c0, q.c1) = (ch.b0 as u32, ch.c0 as u32, ch.c1 as u32);
            if ch.resumes {
                q.flags |= FLAG_RESUME;
            }
            if ch.partial {
                q.flags = (q.flags & FLAG_RESUME) | FLAG_PARTIAL;
            }
            let mut b: Vec<(u32, Bind)> = binds
                .iter()
                .filter(|(i, _)| *i == 3 || *i == 4)
                .cloned()
                .collect();
            b.extend([(7, sw), (8, ow)]);
            out.push(one(q, b)?);
        }
        Ok(Some(out))
    }
}

impl Variant {
    /// `WindowT`'s two dispatches: the weights (binding 2) rearranged into a scratch buffer,
    /// then the window entry reading them from there (binding 9).
    fn plan_wt(
        self,
        ctx: &GpuContext,
        e: Entry,
        p: &Params,
        binds: &[(u32, Bind)],
        one: impl Fn(Params, Vec<(u32, Bind)>) -> Result<Launch>,
    ) -> Result<Vec<Launch>> {
        let Some((_, w)) = binds.iter().find(|(i, _)| *i == 2) else {
            bail!("conv1d: {e:?} has no weight binding");
        };
        let n = (p.cy * p.cx * p.k) as usize;
        let wt = ctx.zeros("conv1d weights, rearranged", &[n], DType::F32)?;
        let entry = match e {
            Entry::Forward => "weights_ci_k_co",
            _ => "weights_co_k_ci",
        };
        let rearrange = Launch {
            kernel: ctx.kernel(SHADER, entry, &[])?,
            params: *p,
            binds: vec![(2, w.clone()), (4, (&wt).into())],
            groups: ctx.grid_1d(n, 64),
            sums: false,
        };
        let mut b: Vec<(u32, Bind)> = self
            .bindings(binds)
            .into_iter()
            .filter(|(i, _)| *i != 2)
            .collect();
        b.push((9, (&wt).into()));
        Ok(vec![rearrange, one(*p, b)?])
    }
}

/// `Uniform`'s chunks of entry `e` with their two windows (binding 7: the source side's
/// rows; binding 8: the weight rows, or for `weight_grad` the x side's rows); None where the
/// operands do not fit or a window would leave its buffer or the offset alignment.
fn uniform_windows(
    ctx: &GpuContext,
    e: Entry,
    p: &Params,
    binds: &[(u32, Bind)],
) -> Result<Option<Vec<(Chunk, Bind, Bind)>>> {
    let align = (ctx.limits.min_uniform_buffer_offset_alignment / 4) as usize;
    let Some(chunks) = uniform_chunks(e, p, align) else {
        return Ok(None);
    };
    let bind = |i: u32| binds.iter().find(|(j, _)| *j == i).map(|(_, b)| b);
    let (side, other) = match e {
        Entry::WeightGrad => (bind(1), bind(5)),
        _ => (bind(1), bind(2)),
    };
    let (Some(side), Some(other)) = (side, other) else {
        bail!("conv1d: {e:?} dispatched without its source bindings");
    };
    let u = |v: u32| v as usize;
    let side_row = match e {
        Entry::Forward => u(p.cx * p.lx),
        _ => u(p.cy * p.ly),
    };
    let mut out = Vec::with_capacity(chunks.len());
    for ch in chunks {
        let other_at = match e {
            Entry::WeightGrad => ch.b0 * u(p.cx * p.lx),
            _ => ch.c0 * u(p.cx * p.k),
        };
        let sw = side.uniform_window(ch.b0 * side_row, ctx);
        match sw.zip(other.uniform_window(other_at, ctx)) {
            Some((sw, ow)) => out.push((ch, sw, ow)),
            None => return Ok(None),
        }
    }
    Ok(Some(out))
}

/// One chunk of a `Uniform` dispatch: batch rows b0 .. b0 + rows and channels c0 .. c1 (the
/// forward's output channels, the transposed entry's summed ones; all for `weight_grad`).
/// Where the sum is cut, a chunk `resumes` the running sums an earlier one wrote and, unless it
/// is the last, leaves its own `partial` for the next.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Chunk {
    pub b0: usize,
    pub rows: usize,
    pub c0: usize,
    pub c1: usize,
    pub resumes: bool,
    pub partial: bool,
}

/// The most of `n` items of `sizes` floats each (one size per window) that fit every window,
/// where a run of them spans a whole number of `align` floats (so each chunk's window starts
/// on the adapter's uniform offset alignment); None if not even one fits.
pub(crate) fn per_window(n: usize, sizes: &[usize], align: usize) -> Option<usize> {
    let fit = sizes
        .iter()
        .map(|s| UNIFORM_WINDOW_FLOATS / s.max(&1))
        .min()?;
    if fit >= n {
        return Some(n);
    }
    (1..=fit)
        .rev()
        .find(|m| sizes.iter().all(|s| (m * s).is_multiple_of(align)))
}

/// How a `Uniform` dispatch of entry `e` on geometry `p` is cut so that each chunk's operands
/// fit one 64 KiB window each, with window offsets a multiple of `align` floats. None where
/// they cannot be, or where the sum is cut and the output accumulates (a resumed chain cannot
/// keep the earlier value apart, so the bits would differ from the other variants').
pub fn uniform_chunks(e: Entry, p: &Params, align: usize) -> Option<Vec<Chunk>> {
    let u = |v: u32| v as usize;
    if [p.b, p.cx, p.lx, p.cy, p.ly, p.k].contains(&0) {
        return None;
    }
    let weight_row = u(p.cx * p.k);
    // (batch rows' sizes in each window, channels, per-channel weight floats or 0)
    let (rows, channels, per_channel) = match e {
        Entry::Forward => (vec![u(p.cx * p.lx)], u(p.cy), weight_row),
        Entry::Transposed => (vec![u(p.cy * p.ly)], u(p.cy), weight_row),
        Entry::WeightGrad => (vec![u(p.cy * p.ly), u(p.cx * p.lx)], u(p.cy), 0),
    };
    let nb = per_window(u(p.b), &rows, align)?;
    let nc = if per_channel == 0 {
        channels
    } else {
        per_window(channels, &[per_channel], align)?
    };
    let cuts_sum = match e {
        Entry::Forward => false,
        Entry::Transposed => nc < channels,
        Entry::WeightGrad => nb < u(p.b),
    };
    if cuts_sum && (p.flags & FLAG_ACCUMULATE) != 0 {
        return None;
    }
    let mut out = Vec::new();
    for c0 in (0..channels).step_by(nc) {
        for b0 in (0..u(p.b)).step_by(nb) {
            let c1 = (c0 + nc).min(channels);
            let rows = nb.min(u(p.b) - b0);
            // the position along the cut sum: (first?, last?)
            let (first, last) = match e {
                Entry::Forward => (true, true),
                Entry::Transposed => (c0 == 0, c1 == channels),
                Entry::WeightGrad => (b0 == 0, b0 + rows == u(p.b)),
            };
            out.push(Chunk {
                b0,
                rows,
                c0,
                c1,
                resumes: !first,
                partial: !last,
            });
        }
    }
    Some(out)
}

/// The Direct variant's workgroup width and columns per invocation: LB columns unless that
/// leaves fewer invocations than one SIMD vector of a CPU adapter (8) or a GPU warp (32); then
/// a workgroup just wide enough, up to WG.
fn direct_shape(ctx: &GpuContext, ncol: usize) -> (u32, u32) {
    let min = if ctx.is_software() { 8 } else { 32 };
    let mut lb = LB;
    while lb > 1 && ncol.div_ceil(lb as usize) < min as usize {
        lb /= 2;
    }
    let wg = (ncol.div_ceil(lb as usize).next_power_of_two() as u32).clamp(min, WG);
    (wg, lb)
}

/// The variant for entry `e` on geometry `p`: forced, cached, measured on scratch outputs of
/// the same shape, or the default.
fn variant(ctx: &GpuContext, e: Entry, p: &Params, binds: &[(u32, Bind)]) -> Result<Variant> {
    // the flags too: whether the output accumulates decides where `Uniform` applies
    let shape = || {
        format!(
            "{e:?} {} cx{} lx{} cy{} ly{} k{} s{} p{} f{}",
            tune::rows(p.b),
            p.cx,
            p.lx,
            p.cy,
            p.ly,
            p.k,
            p.stride,
            p.pad,
            p.flags
        )
    };
    let out_len = match e {
        Entry::Forward => p.b * p.cy * p.ly,
        Entry::Transposed => p.b * p.cx * p.lx,
        Entry::WeightGrad => p.cy * p.cx * p.k,
    };
    let mut scratch = None;
    // the window entries read the source as vec4s: its binding must hold whole ones
    let vec4_source = binds
        .iter()
        .any(|(i, b)| *i == 1 && b.byte_len().is_multiple_of(16));
    // Uniform's windows must fit the operands and lie inside their buffers; planned only if
    // asked (a resolved shape whose choice is not Uniform never plans them)
    let windows = std::cell::OnceCell::new();
    let applies = |v: Variant| {
        v.applies(e, p)
            && (vec4_source || !matches!(v, Variant::Window { .. } | Variant::WindowT { .. }))
            && (!matches!(v, Variant::Uniform { .. } | Variant::Rows { .. })
                || *windows
                    .get_or_init(|| matches!(uniform_windows(ctx, e, p, binds), Ok(Some(_)))))
    };
    let default = Variant::default_for(e, p);
    tune::choose(ctx, FAMILY, shape, Variant::all(), applies, default, |v| {
        if scratch.is_none() {
            scratch = Some(ctx.zeros("conv1d tuning output", &[out_len as usize], DType::F32)?);
        }
        let out = scratch.as_ref().expect("made above");
        let mut b = binds.to_vec();
        for (i, bind) in b.iter_mut() {
            if *i == 4 {
                *bind = out.into();
            }
        }
        let mut batch = ctx.batch("conv1d tuning");
        record(&mut batch, v, e, &v.plan(ctx, e, p, &b)?)?;
        Ok(batch)
    })
}

/// Records entry `e` with `binds` (binding 4 is the output) in the chosen variant.
fn dispatch(
    ctx: &GpuContext,
    batch: &mut Batch,
    e: Entry,
    p: &Params,
    binds: &[(u32, Bind)],
) -> Result<()> {
    let v = variant(ctx, e, p, binds)?;
    record(batch, v, e, &v.plan(ctx, e, p, binds)?)
}

/// Records a variant's planned dispatches, each counted under the entry's family with its
/// share of the multiply-adds.
fn record(batch: &mut Batch, v: Variant, e: Entry, plan: &Option<Vec<Launch>>) -> Result<()> {
    let Some(plan) = plan else {
        bail!(
            "conv1d: variant {} cannot hold {e:?}'s operands in its windows",
            v.label()
        );
    };
    for l in plan {
        let q = &l.params;
        let summed = match (v, e) {
            (Variant::Uniform { .. }, Entry::Forward | Entry::Transposed) => q.c1 - q.c0,
            (Variant::Rows { .. }, Entry::Forward | Entry::Transposed) => q.c1 - q.c0,
            _ => q.cy,
        };
        batch.dispatch(&l.kernel, Some(bytemuck::bytes_of(q)), &l.binds, l.groups)?;
        let macs = q.b as f64 * summed as f64 * q.ly as f64 * q.cx as f64 * q.k as f64;
        batch.count(e.family(), if l.sums { 2.0 * macs } else { 0.0 });
    }
    Ok(())
}

/// Which way a conv entry maps: `Forward` writes the y side from the x side (bias over CY),
/// `Transposed` the x side from the y side (bias over CX).
#[derive(Clone, Copy, PartialEq, Eq)]
pub(crate) enum Dir {
    Forward,
    Transposed,
}

/// One `forward` or `transposed` dispatch: `dst` (+)= conv of `src` with `w` (+ bias).
pub(crate) struct Apply<'a> {
    pub dir: Dir,
    pub src: &'a Tensor,
    pub w: &'a Tensor,
    pub bias: Option<&'a Tensor>,
    pub dst: &'a Tensor,
    /// Add into `dst` instead of overwriting it.
    pub accumulate: bool,
}

impl<'a> Apply<'a> {
    pub fn new(dir: Dir, src: &'a Tensor, w: &'a Tensor, dst: &'a Tensor) -> Apply<'a> {
        Apply {
            dir,
            src,
            w,
            bias: None,
            dst,
            accumulate: false,
        }
    }

    pub fn with_bias(self, bias: Option<&'a Tensor>) -> Apply<'a> {
        Apply { bias, ..self }
    }

    pub fn accumulating(self, accumulate: bool) -> Apply<'a> {
        Apply { accumulate, ..self }
    }

    /// Checks the shapes and dispatches. The geometry is always Conv1d's (long input side,
    /// weight, output side): the source is the input side going forward, the output side
    /// going transposed.
    pub fn run(&self, ctx: &GpuContext, batch: &mut Batch, g: Geom) -> Result<()> {
        let p = match self.dir {
            Dir::Forward => geometry(self.src, self.w, self.dst, g)?,
            Dir::Transposed => geometry(self.dst, self.w, self.src, g)?,
        };
        dispatch_apply(ctx, batch, p, self)
    }
}

pub(crate) fn dispatch_apply(
    ctx: &GpuContext,
    batch: &mut Batch,
    mut p: Params,
    a: &Apply,
) -> Result<()> {
    let (e, c) = match a.dir {
        Dir::Forward => (Entry::Forward, p.cy),
        Dir::Transposed => (Entry::Transposed, p.cx),
    };
    if let Some(bt) = a.bias {
        check_bias(bt, c)?;
    }
    p.flags = flags(a.bias.is_some(), a.accumulate);
    // Without a bias the shader never reads binding 3; any read-only buffer fills the slot.
    let bias = a.bias.unwrap_or(a.w);
    let binds = [
        (1, a.src.into()),
        (2, a.w.into()),
        (3, bias.into()),
        (4, a.dst.into()),
    ];
    dispatch(ctx, batch, e, &p, &binds)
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
    let binds = [(1, ys.into()), (4, gw.into()), (5, xs.into())];
    dispatch(ctx, batch, Entry::WeightGrad, &p, &binds)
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
    let wg = ctx.serial_wg();
    let k = ctx.kernel(SHADER, "bias_grad", &[("WG", wg as f64)])?;
    batch.dispatch(
        &k,
        Some(bytemuck::bytes_of(&p)),
        &[(1, g.into()), (4, gb.into())],
        ctx.grid_1d(c, wg),
    )
}

fn flags(bias: bool, accumulate: bool) -> u32 {
    (if bias { FLAG_BIAS } else { 0 }) | (if accumulate { FLAG_ACCUMULATE } else { 0 })
}

/// y = conv1d(x, w) + bias; x [B, C_in, L], w [C_out, C_in, k], y [B, C_out, L_out].
pub fn forward(
    ctx: &GpuContext,
    batch: &mut Batch,
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    y: &Tensor,
    g: Geom,
) -> Result<()> {
    Apply::new(Dir::Forward, x, w, y)
        .with_bias(bias)
        .run(ctx, batch, g)
}

/// gx (+)= dL/dx from gy [B, C_out, L_out]; `accumulate` adds into gx instead of overwriting.
pub fn input_grad(
    ctx: &GpuContext,
    batch: &mut Batch,
    gy: &Tensor,
    w: &Tensor,
    gx: &Tensor,
    g: Geom,
    accumulate: bool,
) -> Result<()> {
    Apply::new(Dir::Transposed, gy, w, gx)
        .accumulating(accumulate)
        .run(ctx, batch, g)
}

/// gw (+)= dL/dw [C_out, C_in, k] from gy and the forward input x.
pub fn weight_grad(
    ctx: &GpuContext,
    batch: &mut Batch,
    gy: &Tensor,
    x: &Tensor,
    gw: &Tensor,
    g: Geom,
    accumulate: bool,
) -> Result<()> {
    let p = geometry(x, gw, gy, g)?;
    dispatch_weight_grad(ctx, batch, p, gy, x, gw, accumulate)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params(b: u32, cx: u32, lx: u32, cy: u32, k: u32) -> Params {
        Params {
            b,
            cx,
            lx,
            cy,
            ly: lx,
            k,
            stride: 1,
            pad: k / 2,
            ..bytemuck::Zeroable::zeroed()
        }
    }

    #[test]
    fn uniform_chunks_fit_the_windows_and_cover_every_row_and_channel() {
        // x rows of 48 x 16 = 768 floats: 21 a window; weight rows of 240: 68 a window
        let p = params(40, 48, 16, 80, 5);
        let f = uniform_chunks(Entry::Forward, &p, 8).unwrap();
        let spans: Vec<_> = f.iter().map(|c| (c.b0, c.rows, c.c0, c.c1)).collect();
        assert_eq!(
            spans,
            [
                (0, 21, 0, 68),
                (21, 19, 0, 68),
                (0, 21, 68, 80),
                (21, 19, 68, 80)
            ]
        );
        assert!(f.iter().all(|c| !c.resumes && !c.partial));
        // weight_grad: y rows of 80 x 16 = 1280 floats, 12 a window; the sum over rows is cut
        let g = uniform_chunks(Entry::WeightGrad, &p, 8).unwrap();
        let flags: Vec<_> = g
            .iter()
            .map(|c| (c.b0, c.rows, c.resumes, c.partial))
            .collect();
        assert_eq!(
            flags,
            [
                (0, 12, false, true),
                (12, 12, true, true),
                (24, 12, true, true),
                (36, 4, true, false)
            ]
        );
        // rows of 400 floats: 40 a window, but at an alignment of 256 floats a run must span
        // whole units, so 32 (12800 floats)
        let a = uniform_chunks(Entry::Forward, &params(80, 25, 16, 8, 5), 256).unwrap();
        let rows: Vec<_> = a.iter().map(|c| (c.b0, c.rows)).collect();
        assert_eq!(rows, [(0, 32), (32, 32), (64, 16)]);
        // an empty batch has no chunks (and no division by a zero step)
        assert!(uniform_chunks(Entry::Forward, &params(0, 8, 16, 8, 5), 8).is_none());
        // one that fits whole is one chunk
        assert_eq!(
            uniform_chunks(Entry::Forward, &params(4, 8, 16, 8, 5), 8)
                .unwrap()
                .len(),
            1
        );
    }

    #[test]
    fn uniform_chunks_refuse_what_cannot_fit_or_resume() {
        // one x row of 2048 x 16 floats is over a window
        assert!(uniform_chunks(Entry::Forward, &params(1, 2048, 16, 8, 5), 8).is_none());
        // a cut sum into an accumulating output
        let mut p = params(40, 48, 16, 80, 5);
        p.flags = FLAG_ACCUMULATE;
        assert!(uniform_chunks(Entry::Transposed, &p, 8).is_none());
        assert!(uniform_chunks(Entry::WeightGrad, &p, 8).is_none());
        assert!(uniform_chunks(Entry::Forward, &p, 8).is_some());
    }
}
