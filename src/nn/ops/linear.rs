//! Host side of `shaders/linear.wgsl`: linear layers `y = x W^T + b`, forward and backward,
//! optionally batched over a leading axis with separate weights per batch entry (an ensemble's
//! M members in one dispatch).
//!
//! Shapes (M = batch entries, N = rows, `in`/`out` = features):
//! - `w`: `[out, in]` shared by every entry, or `[M, out, in]`;
//! - `x`: `[N, in]` shared by every entry, or `[M, N, in]`;
//! - `b`: none, `[out]` shared, or `[M, out]`;
//! - `y`, `dy`: `[M, N, out]` when `x` or `w` has the batch axis, else `[N, out]`.
//!
//! Every output element is a sum in a fixed order, so results repeat bit for bit.

use crate::gpu::pipeline_cache::UNIFORM_WINDOW_FLOATS;
use crate::gpu::tune;
use crate::gpu::{Batch, Bind, DType, GpuContext, Kernel, Tensor};
use anyhow::{Result, bail};
use std::sync::Arc;

const SHADER: &str = "linear";
/// Outputs per invocation along rows and columns (constants in the shader).
const TM: usize = 4;
const TN: usize = 4;
const COLSUM_WG: usize = 64;
const ACCUMULATE: u32 = 1;
const BIAS: u32 = 2;
const MISH: u32 = 4;

/// Mirrors `Params` in the shader (checked by a layout test).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Params {
    pub rows: u32,
    pub cols: u32,
    pub depth: u32,
    pub flags: u32,
    pub a_batch: u32,
    pub a_row: u32,
    pub a_k: u32,
    pub bias_batch: u32,
    pub b_batch: u32,
    pub b_k: u32,
    pub b_col: u32,
    pub c_batch: u32,
    pub c_row: u32,
    pub a_off: u32,
    pub b_off: u32,
    pub c_off: u32,
    /// The uniform mode's first batch entry of a dispatch (see [`Mode`]).
    pub z0: u32,
    pub _pad: [u32; 3],
}

/// A matrix read (or written) through element strides inside a tensor's buffer.
#[derive(Clone, Copy, Debug)]
pub struct Operand<'a> {
    pub t: &'a Tensor,
    /// Element offset of entry 0's first element.
    pub offset: usize,
    /// Between batch entries; 0 shares the operand across the batch.
    pub batch: usize,
    /// Between rows (for B: between steps of the shared dimension).
    pub outer: usize,
    /// Between columns (for A: between steps of the shared dimension). Must be 1 for C.
    pub inner: usize,
}

impl<'a> Operand<'a> {
    pub fn new(t: &'a Tensor, batch: usize, outer: usize, inner: usize) -> Self {
        Operand {
            t,
            offset: 0,
            batch,
            outer,
            inner,
        }
    }

    pub fn at(self, offset: usize) -> Self {
        Operand { offset, ..self }
    }

    /// Fails unless every index reached over `nb` entries of `outer_n` x `inner_n` lies inside.
    fn check(&self, nb: usize, outer_n: usize, inner_n: usize) -> Result<()> {
        if nb == 0 || outer_n == 0 || inner_n == 0 {
            return Ok(());
        }
        let last = self.offset
            + (nb - 1) * self.batch
            + (outer_n - 1) * self.outer
            + (inner_n - 1) * self.inner;
        if last >= self.t.numel() {
            bail!(
                "tensor `{}` {:?}: the product reaches index {last}, past its {} elements",
                self.t.name,
                self.t.shape,
                self.t.numel()
            );
        }
        Ok(())
    }
}

/// One batched product `c[z] (+)= a[z] b[z] (+ bias[z])` for z in 0..batch, where `a[z]` is
/// rows x depth and `b[z]` is depth x cols.
pub struct Gemm<'a> {
    pub a: Operand<'a>,
    pub b: Operand<'a>,
    pub c: Operand<'a>,
    /// Bias added per column, and its batch stride.
    pub bias: Option<(&'a Tensor, usize)>,
    pub batch: usize,
    pub rows: usize,
    pub cols: usize,
    pub depth: usize,
    /// Add into `c` instead of overwriting it.
    pub accumulate: bool,
    /// Also write mish(c) here, laid out as `c` (an MLP's activation, without a second pass).
    pub act: Option<&'a Tensor>,
}

fn u32_of(what: &str, v: usize) -> Result<u32> {
    u32::try_from(v).map_err(|_| anyhow::anyhow!("{what} = {v} does not fit in u32"))
}

/// Workgroup shape: small on a CPU adapter (work stays in registers), 16x16 on a GPU.
fn tiling(ctx: &GpuContext) -> (usize, usize) {
    if ctx.is_software() { (8, 8) } else { (16, 16) }
}

fn check_groups(ctx: &GpuContext, groups: [usize; 3], what: &str) -> Result<[u32; 3]> {
    let max = ctx.limits.max_compute_workgroups_per_dimension as usize;
    if groups.iter().any(|g| *g > max) {
        bail!("{what}: grid {groups:?} exceeds the adapter's {max} workgroups per dimension");
    }
    Ok(groups.map(|g| g as u32))
}

/// Records one batched strided product (see [`Gemm`]).
pub fn gemm(ctx: &GpuContext, batch: &mut Batch, g: &Gemm) -> Result<()> {
    if g.batch == 0 || g.rows == 0 || g.cols == 0 {
        return Ok(());
    }
    if g.c.inner != 1 {
        bail!("output `{}`: column stride must be 1", g.c.t.name);
    }
    g.a.check(g.batch, g.rows, g.depth)?;
    g.b.check(g.batch, g.depth, g.cols)?;
    g.c.check(g.batch, g.rows, g.cols)?;
    if let Some((bias, bb)) = g.bias {
        Operand::new(bias, bb, 0, 1).check(g.batch, 1, g.cols)?;
    }
    let mut flags = if g.accumulate { ACCUMULATE } else { 0 };
    if g.bias.is_some() {
        flags |= BIAS;
    }
    if let Some(act) = g.act {
        Operand { t: act, ..g.c }.check(g.batch, g.rows, g.cols)?;
        flags |= MISH;
    }
    let p = Params {
        rows: u32_of("rows", g.rows)?,
        cols: u32_of("cols", g.cols)?,
        depth: u32_of("depth", g.depth)?,
        flags,
        a_batch: u32_of("a batch stride", g.a.batch)?,
        a_row: u32_of("a row stride", g.a.outer)?,
        a_k: u32_of("a depth stride", g.a.inner)?,
        bias_batch: u32_of("bias batch stride", g.bias.map_or(0, |b| b.1))?,
        b_batch: u32_of("b batch stride", g.b.batch)?,
        b_k: u32_of("b depth stride", g.b.outer)?,
        b_col: u32_of("b column stride", g.b.inner)?,
        c_batch: u32_of("c batch stride", g.c.batch)?,
        c_row: u32_of("c row stride", g.c.outer)?,
        a_off: u32_of("a offset", g.a.offset)?,
        b_off: u32_of("b offset", g.b.offset)?,
        c_off: u32_of("c offset", g.c.offset)?,
        ..Params::default()
    };
    let v = Variant::for_gemm(g);
    let mode = mode(ctx, g, &p, v)?;
    record(batch, plan(ctx, g, &p, v, mode, (g.c.t, g.act))?)
}

/// Records a product's dispatches, each counted with its multiply-adds.
fn record(batch: &mut Batch, plan: Vec<Launch>) -> Result<()> {
    for l in plan {
        batch.dispatch(
            &l.kernel,
            Some(bytemuck::bytes_of(&l.params)),
            &l.binds,
            l.groups,
        )?;
        batch.count("linear::gemm", 2.0 * l.macs);
    }
    Ok(())
}

/// The tuner's name for the product's memory path.
pub const FAMILY: &str = "linear";

/// Where `gemm` reads A and B from: storage, or 64 KiB uniform windows (the shader's `UNIFORM`
/// override: the same entry and the same sums in the same order, so the two agree bit for bit;
/// on lavapipe a storage load runs lane by lane, docs/kernels.md). Measured per product shape
/// (`gpu::tune`); storage with tuning off, and where a window cannot hold one batch entry's
/// operands.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mode {
    Storage,
    Uniform,
}

impl tune::Variant for Mode {
    fn label(&self) -> String {
        match self {
            Mode::Storage => "storage".into(),
            Mode::Uniform => "uniform".into(),
        }
    }
}

const MODES: [Mode; 2] = [Mode::Storage, Mode::Uniform];

/// One dispatch of a product: pipeline, parameters, bindings and grid.
struct Launch {
    kernel: Arc<Kernel>,
    params: Params,
    binds: Vec<(u32, Bind)>,
    groups: [u32; 3],
    /// Multiply-adds it does, for the profile.
    macs: f64,
}

/// One dispatch of the uniform mode: batch entries z0 .. z0 + nz and rows r0 .. r0 + nr, with A
/// and B read through windows starting at elements `a` and `b`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Chunk {
    pub z0: usize,
    pub nz: usize,
    pub r0: usize,
    pub nr: usize,
    pub a: usize,
    pub b: usize,
}

/// The largest of `n`, or of the multiples of `step` below it, for which `fits` holds (`fits`
/// holds for every smaller count where it holds for one); None if not even `step` fits.
fn most(n: usize, step: usize, fits: impl Fn(usize) -> bool) -> Option<usize> {
    if fits(n) {
        return Some(n);
    }
    let (mut lo, mut hi) = (0, (n - 1) / step);
    while lo < hi {
        let mid = (lo + hi).div_ceil(2);
        if fits(mid * step) {
            lo = mid
        } else {
            hi = mid - 1
        }
    }
    (lo > 0).then_some(lo * step)
}

/// The uniform mode's dispatches: as many batch entries a dispatch as both windows hold, and
/// an entry too big for one cut along its rows (whole blocks of TM rows, so the vec4 entries
/// stay aligned); None where a window cannot hold B for one entry or A for TM rows.
pub fn uniform_plan(g: &Gemm, align: usize) -> Option<Vec<Chunk>> {
    if [g.batch, g.rows, g.cols, g.depth].contains(&0) {
        return None;
    }
    // window starts are whole vec4s too: the vec4 entries index A and B by offset / 4
    let align = align.max(4);
    let window = |o: &Operand, first: usize, n: usize, outer_n: usize, inner_n: usize| {
        let last = first + (n - 1) * o.batch + (outer_n - 1) * o.outer + (inner_n - 1) * o.inner;
        let start = first / align * align;
        (last - start < UNIFORM_WINDOW_FLOATS).then_some(start)
    };
    let chunk = |z0: usize, nz: usize, r0: usize, nr: usize| {
        let a_first = g.a.offset + z0 * g.a.batch + r0 * g.a.outer;
        let a = window(&g.a, a_first, nz, nr, g.depth)?;
        let b = window(&g.b, g.b.offset + z0 * g.b.batch, nz, g.depth, g.cols)?;
        Some(Chunk {
            z0,
            nz,
            r0,
            nr,
            a,
            b,
        })
    };
    let mut out = Vec::new();
    let mut z0 = 0;
    while z0 < g.batch {
        if let Some(nz) = most(g.batch - z0, 1, |n| chunk(z0, n, 0, g.rows).is_some()) {
            out.push(chunk(z0, nz, 0, g.rows)?);
            z0 += nz;
            continue;
        }
        let mut r0 = 0;
        while r0 < g.rows {
            let nr = most(g.rows - r0, TM, |n| chunk(z0, 1, r0, n).is_some())?;
            out.push(chunk(z0, 1, r0, nr)?);
            r0 += nr;
        }
        z0 += 1;
    }
    Some(out)
}

/// The dispatches of `g` (parameters `p`, entry `v`) in `mode`, writing into `c` (and mish(c)
/// into `act`).
fn plan(
    ctx: &GpuContext,
    g: &Gemm,
    p: &Params,
    v: Variant,
    mode: Mode,
    (c, act): (&Tensor, Option<&Tensor>),
) -> Result<Vec<Launch>> {
    let (wgx, wgy) = tiling(ctx);
    let mut consts = vec![("WGX", wgx as f64), ("WGY", wgy as f64)];
    if mode == Mode::Uniform {
        consts.push(("UNIFORM", 1.0));
    }
    let shader = match (mode, act.is_some()) {
        (Mode::Storage, false) => SHADER,
        (Mode::Uniform, false) => "linear_uniform",
        (Mode::Storage, true) => "linear_act",
        (Mode::Uniform, true) => "linear_uniform_act",
    };
    let kernel = ctx.kernel(shader, v.entry_point(), &consts)?;
    let grid = |rows: usize, entries: usize| {
        check_groups(
            ctx,
            [g.cols.div_ceil(TN * wgx), rows.div_ceil(TM * wgy), entries],
            &format!("product into `{}`", g.c.t.name),
        )
    };
    let macs = |rows: usize, entries: usize| (entries * rows * g.cols * g.depth) as f64;
    // Without a bias the shader never reads binding 3; `a` stands in (read-only aliasing is fine).
    let bias = g.bias.map_or(g.a.t, |b| b.0);
    let (ia, ib) = v.operand_bindings();
    let window = |t: &Tensor, at: usize| {
        Bind::from(t).uniform_window(at, ctx).ok_or_else(|| {
            anyhow::anyhow!("tensor `{}`: no uniform window at element {at}", t.name)
        })
    };
    let mut storage: Vec<(u32, Bind)> = vec![
        (ia, g.a.t.into()),
        (ib, g.b.t.into()),
        (3, bias.into()),
        (4, c.into()),
    ];
    storage.extend(act.map(|t| (9, t.into())));
    let binds = |wa: Bind, wb: Bind| -> Vec<(u32, Bind)> {
        // the storage bindings stay: the path the override compiles away still names them
        let mut b = storage.clone();
        b.extend([(7, wa), (8, wb)]);
        b
    };
    if mode == Mode::Storage {
        return Ok(vec![Launch {
            kernel,
            params: *p,
            binds: storage.clone(),
            groups: grid(g.rows, g.batch)?,
            macs: macs(g.rows, g.batch),
        }]);
    }
    let align = (ctx.limits.min_uniform_buffer_offset_alignment / 4) as usize;
    let Some(chunks) = uniform_plan(g, align) else {
        bail!(
            "product into `{}`: its operands do not fit uniform windows",
            g.c.t.name
        );
    };
    chunks
        .into_iter()
        .map(|ch| {
            let mut q = *p;
            q.z0 = ch.z0 as u32;
            q.rows = ch.nr as u32;
            q.a_off = (g.a.offset + ch.z0 * g.a.batch + ch.r0 * g.a.outer - ch.a) as u32;
            q.b_off = (g.b.offset + ch.z0 * g.b.batch - ch.b) as u32;
            q.c_off = (g.c.offset + ch.r0 * g.c.outer) as u32;
            Ok(Launch {
                kernel: kernel.clone(),
                params: q,
                binds: binds(window(g.a.t, ch.a)?, window(g.b.t, ch.b)?),
                groups: grid(ch.nr, ch.nz)?,
                macs: macs(ch.nr, ch.nz),
            })
        })
        .collect()
}

/// Whether the uniform mode can run `g` here: it plans, and every planned window can be bound
/// (`Bind::uniform_window`: the adapter's limits, the alignment, the buffer's spare room).
fn usable_windows(ctx: &GpuContext, g: &Gemm, align: usize) -> bool {
    let (a, b) = (Bind::from(g.a.t), Bind::from(g.b.t));
    uniform_plan(g, align).is_some_and(|chunks| {
        chunks
            .iter()
            .all(|c| a.uniform_window(c.a, ctx).is_some() && b.uniform_window(c.b, ctx).is_some())
    })
}

/// The memory path for `g`: forced, cached, measured on a scratch output, or storage.
fn mode(ctx: &GpuContext, g: &Gemm, p: &Params, v: Variant) -> Result<Mode> {
    let align = (ctx.limits.min_uniform_buffer_offset_alignment / 4) as usize;
    // planned only if asked (a resolved storage choice never plans the windows)
    let windows = std::cell::OnceCell::new();
    // the key leaves the epilogue out: it is timed without it (below), both modes write it alike
    let q = Params {
        flags: p.flags & !MISH,
        ..*p
    };
    // the layout (`v`) and sizes, rows by their bucket: the strides follow from them, and the
    // row counts an evaluation meets (pairs of the envs still driving) share one tuning
    let shape = || {
        let rows = tune::rows(q.rows);
        let (z, c, d, f) = (g.batch, q.cols, q.depth, q.flags);
        format!("{v:?} z{z} {rows} cols{c} depth{d} f{f}")
    };
    let mut scratch = None;
    tune::choose(
        ctx,
        FAMILY,
        shape,
        &MODES,
        |m| m == Mode::Storage || *windows.get_or_init(|| usable_windows(ctx, g, align)),
        Mode::Storage,
        |m| {
            if scratch.is_none() {
                scratch = Some(ctx.zeros("linear tuning output", &g.c.t.shape, DType::F32)?);
            }
            let out = scratch.as_ref().expect("made above");
            let mut batch = ctx.batch("linear tuning");
            record(&mut batch, plan(ctx, g, &q, v, m, (out, None))?)?;
            Ok(batch)
        },
    )
}

/// The shader entry [`gemm`] runs, by which operand runs contiguously where, each only when
/// every offset and stride involved is a whole number of vec4s.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Variant {
    /// A and B both along the shared dimension (forward, `x W^T`).
    KDot,
    /// A along its rows and B along its columns (`dW = dy^T x`).
    Outer,
    /// A along the shared dimension and B along its columns (`dx = dy W`).
    KVec,
    /// B along its columns, any A.
    BVec,
    /// Scalar loads through any strides.
    Scalar,
}

impl Variant {
    pub fn for_gemm(g: &Gemm) -> Variant {
        let v4 = |n: usize| n.is_multiple_of(4);
        let aligned = |o: &Operand| v4(o.offset) && v4(o.batch) && v4(o.t.numel());
        let (a, b) = (&g.a, &g.b);
        let a_along_k = a.inner == 1 && v4(g.depth) && v4(a.outer) && aligned(a);
        let a_along_rows = a.outer == 1 && v4(g.rows) && v4(a.inner) && aligned(a);
        let b_along_k = b.outer == 1 && v4(g.depth) && v4(b.inner) && aligned(b);
        let b_along_cols = b.inner == 1 && v4(g.cols) && v4(b.outer) && aligned(b);
        if a_along_k && b_along_k {
            Variant::KDot
        } else if a_along_rows && b_along_cols {
            Variant::Outer
        } else if a_along_k && b_along_cols {
            Variant::KVec
        } else if b_along_cols {
            Variant::BVec
        } else {
            Variant::Scalar
        }
    }

    pub fn entry_point(self) -> &'static str {
        match self {
            Variant::KDot => "gemm_kdot",
            Variant::Outer => "gemm_outer",
            Variant::KVec => "gemm_kvec",
            Variant::BVec => "gemm_bvec",
            Variant::Scalar => "gemm",
        }
    }

    /// The bindings A and B are read through: the vec4 views (5, 6) or the scalar ones (1, 2).
    fn operand_bindings(self) -> (u32, u32) {
        match self {
            Variant::KDot | Variant::Outer | Variant::KVec => (5, 6),
            Variant::BVec => (1, 6),
            Variant::Scalar => (1, 2),
        }
    }
}

/// `out[z, col] (+)= sum_r a[z * batch_stride + r * cols + col]` over `rows` rows, in order.
fn colsum(
    ctx: &GpuContext,
    batch: &mut Batch,
    a: &Tensor,
    (nb, batch_stride, rows, cols): (usize, usize, usize, usize),
    out: &Tensor,
    accumulate: bool,
) -> Result<()> {
    if nb == 0 || cols == 0 {
        return Ok(());
    }
    Operand::new(a, batch_stride, cols, 1).check(nb, rows, cols)?;
    Operand::new(out, cols, 0, 1).check(nb, 1, cols)?;
    let p = Params {
        rows: u32_of("rows", rows)?,
        cols: u32_of("cols", cols)?,
        flags: if accumulate { ACCUMULATE } else { 0 },
        a_batch: u32_of("batch stride", batch_stride)?,
        a_row: u32_of("cols", cols)?,
        c_batch: u32_of("cols", cols)?,
        ..Params::default()
    };
    let k = ctx.kernel(SHADER, "colsum", &[])?;
    let groups = check_groups(
        ctx,
        [cols.div_ceil(COLSUM_WG), nb, 1],
        &format!("column sum into `{}`", out.name),
    )?;
    let binds: [(u32, Bind); 2] = [(1, a.into()), (4, out.into())];
    batch.dispatch(&k, Some(bytemuck::bytes_of(&p)), &binds, groups)
}

/// Sizes of one linear layer call, checked against every tensor's shape.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Dims {
    /// Batch entries (1 when nothing is batched).
    pub m: usize,
    pub n: usize,
    pub inp: usize,
    pub out: usize,
    /// The input has no batch axis: every entry sees the same `x`.
    pub x_shared: bool,
    /// The weight has no batch axis.
    pub w_shared: bool,
}

fn rank_err(t: &Tensor, want: &str) -> anyhow::Error {
    anyhow::anyhow!(
        "tensor `{}` has shape {:?}, expected {want}",
        t.name,
        t.shape
    )
}

/// Reads M, N, in, out from `x` and `w` and checks `y` (or `dy`) and `b` against them.
pub fn dims(x: &Tensor, w: &Tensor, b: Option<&Tensor>, y: &Tensor) -> Result<Dims> {
    let (wm, out, inp) = match w.shape[..] {
        [o, i] => (None, o, i),
        [m, o, i] => (Some(m), o, i),
        _ => return Err(rank_err(w, "[out, in] or [M, out, in]")),
    };
    let (xm, n) = match x.shape[..] {
        [n, i] if i == inp => (None, n),
        [m, n, i] if i == inp => (Some(m), n),
        _ => return Err(rank_err(x, &format!("[N, {inp}] or [M, N, {inp}]"))),
    };
    let m = match (xm, wm) {
        (Some(a), Some(b)) if a != b => bail!(
            "tensor `{}` {:?} and `{}` {:?} disagree on the batch size",
            x.name,
            x.shape,
            w.name,
            w.shape
        ),
        (Some(a), _) | (None, Some(a)) => Some(a),
        (None, None) => None,
    };
    match m {
        Some(m) => y.expect_shape(&[m, n, out])?,
        None => y.expect_shape(&[n, out])?,
    }
    if let Some(b) = b {
        let ok = b.shape == [out] || (m.is_some() && b.shape == [m.unwrap_or(1), out]);
        if !ok {
            return Err(rank_err(b, &format!("[{out}] or [M, {out}]")));
        }
    }
    Ok(Dims {
        m: m.unwrap_or(1),
        n,
        inp,
        out,
        x_shared: xm.is_none(),
        w_shared: wm.is_none(),
    })
}

impl Dims {
    fn x_batch(&self) -> usize {
        if self.x_shared { 0 } else { self.n * self.inp }
    }

    fn w_batch(&self) -> usize {
        if self.w_shared {
            0
        } else {
            self.out * self.inp
        }
    }
}

/// `y = x W^T + b` (see the module doc for shapes); `b` may be omitted.
pub fn forward(
    ctx: &GpuContext,
    batch: &mut Batch,
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    y: &Tensor,
) -> Result<()> {
    record_forward(ctx, batch, (x, w, b), y, None)
}

/// `forward`, and mish(y) into `act` in the same dispatch (the values `mish::forward` of y
/// would write).
pub fn forward_act(
    ctx: &GpuContext,
    batch: &mut Batch,
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    y: &Tensor,
    act: &Tensor,
) -> Result<()> {
    act.expect_shape(&y.shape)?;
    record_forward(ctx, batch, (x, w, b), y, Some(act))
}

/// `y = x W^T + b` (and its Mish into `act`) as one product.
fn record_forward(
    ctx: &GpuContext,
    batch: &mut Batch,
    (x, w, b): (&Tensor, &Tensor, Option<&Tensor>),
    y: &Tensor,
    act: Option<&Tensor>,
) -> Result<()> {
    let d = dims(x, w, b, y)?;
    let bias_batch = |b: &Tensor| if b.shape.len() == 2 { d.out } else { 0 };
    gemm(
        ctx,
        batch,
        &Gemm {
            a: Operand::new(x, d.x_batch(), d.inp, 1),
            b: Operand::new(w, d.w_batch(), 1, d.inp),
            c: Operand::new(y, d.n * d.out, d.out, 1),
            bias: b.map(|b| (b, bias_batch(b))),
            batch: d.m,
            rows: d.n,
            cols: d.out,
            depth: d.inp,
            accumulate: false,
            act,
        },
    )
}

/// Which gradients [`backward`] writes; each is optional and has its parameter's shape.
#[derive(Default)]
pub struct Grads<'a> {
    /// dL/dx, shape of `x`. With a shared `x` and M > 1 it is the sum over the M entries.
    pub dx: Option<&'a Tensor>,
    /// dL/dW, shape of `w`. With a shared `w` it is the sum over the M entries.
    pub dw: Option<&'a Tensor>,
    /// dL/db, `[out]` or `[M, out]` (a `[out]` bias gradient sums over the entries).
    pub db: Option<&'a Tensor>,
    /// Add into the gradient tensors instead of overwriting them (gradient accumulation, or a
    /// tensor that feeds several layers).
    pub accumulate: bool,
}

/// Gradients of a loss L through `y = x W^T + b`, given `dy` = dL/dy.
pub fn backward(
    ctx: &GpuContext,
    batch: &mut Batch,
    x: &Tensor,
    w: &Tensor,
    dy: &Tensor,
    grads: &Grads,
) -> Result<()> {
    let d = dims(x, w, grads.db, dy)?;
    let dy_batch = d.n * d.out;
    if let Some(dx) = grads.dx {
        dx.expect_shape(&x.shape)?;
        // A shared input receives every entry's contribution, added in entry order.
        let per_entry = d.x_shared && d.m > 1;
        let (rounds, nb) = if per_entry { (d.m, 1) } else { (1, d.m) };
        for z in 0..rounds {
            gemm(
                ctx,
                batch,
                &Gemm {
                    a: Operand::new(dy, dy_batch, d.out, 1).at(z * dy_batch),
                    b: Operand::new(w, d.w_batch(), d.inp, 1).at(z * d.w_batch()),
                    c: Operand::new(dx, d.x_batch(), d.inp, 1),
                    bias: None,
                    batch: nb,
                    rows: d.n,
                    cols: d.inp,
                    depth: d.out,
                    accumulate: grads.accumulate || z > 0,
                    act: None,
                },
            )?;
        }
    }
    if let Some(dw) = grads.dw {
        dw.expect_shape(&w.shape)?;
        // A shared weight sums over entries and rows: with x and dy batched that is one product
        // over M * N rows, since their batch and row axes are contiguous. With a shared x too,
        // M is 1.
        let (nb, rows) = if d.w_shared {
            (1, d.m * d.n)
        } else {
            (d.m, d.n)
        };
        gemm(
            ctx,
            batch,
            &Gemm {
                a: Operand::new(dy, dy_batch, 1, d.out),
                b: Operand::new(x, d.x_batch(), d.inp, 1),
                c: Operand::new(dw, d.out * d.inp, d.inp, 1),
                bias: None,
                batch: nb,
                rows: d.out,
                cols: d.inp,
                depth: rows,
                accumulate: grads.accumulate,
                act: None,
            },
        )?;
    }
    if let Some(db) = grads.db {
        // A shared [out] bias sums over every entry's rows, which are contiguous in dy.
        let shape = if db.shape.len() == 2 {
            (d.m, dy_batch, d.n)
        } else {
            (1, 0, d.m * d.n)
        };
        colsum(
            ctx,
            batch,
            dy,
            (shape.0, shape.1, shape.2, d.out),
            db,
            grads.accumulate,
        )?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::most;

    #[test]
    fn most_finds_the_largest_count_that_fits() {
        assert_eq!(most(10, 1, |n| n <= 10), Some(10));
        assert_eq!(most(10, 1, |n| n <= 7), Some(7));
        // whole steps of 4 below n, or n itself
        assert_eq!(most(10, 4, |n| n <= 7), Some(4));
        assert_eq!(most(10, 4, |n| n <= 9), Some(8));
        assert_eq!(most(10, 4, |n| n <= 3), None);
        assert_eq!(most(1, 4, |n| n <= 1), Some(1));
        assert_eq!(most(1, 1, |_| false), None);
    }
}
