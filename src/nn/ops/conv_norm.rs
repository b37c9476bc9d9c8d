//! Host side of `shaders/conv_norm.wgsl`: the U-Net block, Conv1d -> GroupNorm -> Mish (->
//! epilogue), as one dispatch, or as `conv1d::forward` followed by `group_norm::forward_act`
//! (`Variant::Split`). Every variant writes the same bits (tested), so the tuner picks by time.

use super::conv1d::{self, Geom, Params};
use super::group_norm::{self, Epilogue, Norm};
use crate::gpu::tune::{self, Variant as _};
use crate::gpu::{Batch, Bind, DType, GpuContext, Kernel, Tensor};
use anyhow::{Result, bail};
use std::sync::Arc;

const SHADER: &str = "conv_norm";
/// The tuner's name for this family, and the profile's.
pub const FAMILY: &str = "conv_norm::forward";
/// Groups a workgroup holds at most (the shader's MAX_GPW).
const MAX_GPW: usize = 64;
/// Channels an invocation holds (conv1d.wgsl's MAX_BR).
const MAX_BR: u32 = 16;
/// Storage buffers the storage entry binds (the window entries bind two fewer: x and w come
/// through uniform windows).
const STORAGE_BUFFERS: u32 = 12;
const FLAG_BIAS: u32 = 1;

/// How a block runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Variant {
    /// `conv1d::forward` (itself tuned) and `group_norm::forward_act`: two dispatches, or more
    /// where the conv runs in uniform-window chunks.
    Split,
    /// `forward_norm`: one dispatch; `br` channels x 4 positions per invocation, `wg`
    /// invocations per workgroup, x and w read from storage.
    Fused { br: u32, wg: u32 },
    /// `forward_norm_uniform`: x and w through 64 KiB uniform windows, one dispatch per chunk
    /// of batch rows and whole groups that fits them.
    FusedUniform { br: u32, wg: u32 },
    /// `forward_norm_serial` (meant for CPU adapters): `FusedUniform`'s windows and chunks, one
    /// invocation per (batch row, group) doing its whole block, no barriers; its register block
    /// is the group's channels (in blocks of up to 16), so at up to 16 channels a group no row
    /// of it is wasted.
    FusedSerial { wg: u32 },
    /// `forward_norm_rows`: `FusedSerial` with each invocation summing `br` of its group's
    /// channels over the whole row at a time (`conv1d::Variant::Rows`' sums: rows of up to 16
    /// positions, a multiple of 4), so each weight it gathers feeds the row, not 4 positions.
    FusedRows { br: u32, wg: u32 },
}

impl tune::Variant for Variant {
    fn label(&self) -> String {
        match self {
            Variant::Split => "split".into(),
            Variant::Fused { br, wg } => format!("fused-br{br}-wg{wg}"),
            Variant::FusedUniform { br, wg } => format!("fused-uniform-br{br}-wg{wg}"),
            Variant::FusedSerial { wg } => format!("fused-serial-wg{wg}"),
            Variant::FusedRows { br, wg } => format!("fused-rows-br{br}-wg{wg}"),
        }
    }
}

impl Variant {
    pub fn all() -> &'static [Variant] {
        static ALL: std::sync::OnceLock<Vec<Variant>> = std::sync::OnceLock::new();
        ALL.get_or_init(|| {
            let mut v = vec![Variant::Split];
            for br in [4, 8] {
                for wg in [16, 64] {
                    v.push(Variant::Fused { br, wg });
                    v.push(Variant::FusedUniform { br, wg });
                }
            }
            for wg in [8, 32] {
                v.push(Variant::FusedSerial { wg });
                for br in [2, 4] {
                    v.push(Variant::FusedRows { br, wg });
                }
            }
            v
        })
    }

    /// (channels per invocation, invocations per workgroup) on geometry `p`; None for Split.
    fn shape(self, p: &Params) -> Option<(u32, u32)> {
        match self {
            Variant::Split => None,
            Variant::Fused { br, wg }
            | Variant::FusedUniform { br, wg }
            | Variant::FusedRows { br, wg } => Some((br, wg)),
            Variant::FusedSerial { wg } => Some(((p.cy / p.g).min(MAX_BR), wg)),
        }
    }
}

/// One block: z = conv(x, w) + bias (k odd, stride 1, same length) into `norm.x`, then
/// GroupNorm of z (`norm.y`, `norm.stats`) and act = mish(y) + `post`.
pub struct Block<'a> {
    pub x: &'a Tensor,
    pub w: &'a Tensor,
    pub bias: &'a Tensor,
    pub norm: Norm<'a>,
    pub act: &'a Tensor,
    pub post: Epilogue<'a>,
}

impl Block<'_> {
    /// The same block writing into other outputs (the tuner's scratch).
    fn with_outputs<'b>(&'b self, out: &'b Outputs) -> Block<'b> {
        let mut norm = self.norm;
        (norm.x, norm.y, norm.stats) = (&out.z, &out.y, &out.stats);
        let mut post = self.post;
        post.copy = match (post.copy, &out.copy) {
            (Some((_, off)), Some(c)) => Some((c, off)),
            _ => None,
        };
        Block {
            x: self.x,
            w: self.w,
            bias: self.bias,
            norm,
            act: &out.act,
            post,
        }
    }
}

/// Scratch outputs of a block's shape.
struct Outputs {
    z: Tensor,
    y: Tensor,
    stats: Tensor,
    act: Tensor,
    copy: Option<Tensor>,
}

impl Outputs {
    fn like(ctx: &GpuContext, blk: &Block) -> Result<Outputs> {
        let zeros = |t: &Tensor| ctx.zeros("conv_norm tuning output", &t.shape, DType::F32);
        Ok(Outputs {
            z: zeros(blk.norm.x)?,
            y: zeros(blk.norm.y)?,
            stats: zeros(blk.norm.stats)?,
            act: zeros(blk.act)?,
            copy: blk.post.copy.map(|c| zeros(c.0)).transpose()?,
        })
    }
}

/// Checks the block and returns the conv's geometry with the fused entries' fields filled.
fn params(blk: &Block) -> Result<Params> {
    let n = &blk.norm;
    let k = match blk.w.shape[..] {
        [_, _, k] if k % 2 == 1 => k,
        _ => bail!(
            "conv_norm: weight `{}` {:?} must be [C_out, C_in, k] with k odd (a same-length conv)",
            blk.w.name,
            blk.w.shape
        ),
    };
    let mut p = conv1d::geometry(blk.x, blk.w, n.x, Geom::new(1, k / 2))?;
    if [p.b, p.cx, p.lx, p.cy].contains(&0) {
        bail!("conv_norm: `{}` {:?} is empty", blk.x.name, blk.x.shape);
    }
    blk.bias.expect_shape(&[p.cy as usize])?;
    let g = group_norm::params(n.x, n.gamma, n.groups, &[n.beta, n.y, n.stats, blk.act])?;
    n.stats
        .expect_shape(&group_norm::stats_shape(g.b as usize, n.groups))?;
    let f = blk.post.fields(g.b as usize, g.c as usize, g.l as usize)?;
    p.flags = FLAG_BIAS;
    (p.g, p.eps, p.nflags) = (g.g, g.eps, f.flags);
    (p.emb_row0, p.copy_c, p.copy_off) = (f.emb_row0, f.copy_c, f.copy_off);
    (p.c0, p.c1) = (0, p.cy);
    Ok(p)
}

/// Groups per workgroup for `br` x `wg` invocations: the most whose tasks (BR channels x 4
/// positions each) fit one workgroup; 0 if not even one group's do.
fn groups_per_workgroup(p: &Params, br: u32, wg: u32) -> u32 {
    let cpg = (p.cy / p.g) as usize;
    let nl = (p.ly as usize).div_ceil(4);
    let most = (p.g as usize).min(wg as usize).min(MAX_GPW);
    (1..=most)
        .rev()
        .find(|n| (n * cpg).div_ceil(br as usize) * nl <= wg as usize)
        .unwrap_or(0) as u32
}

/// One dispatch of a fused variant.
struct Launch {
    params: Params,
    binds: Vec<(u32, Bind)>,
    groups: [u32; 3],
}

/// The fused variant's dispatches (None where it does not apply to this block).
fn plan(ctx: &GpuContext, v: Variant, p: &Params, blk: &Block) -> Result<Option<Vec<Launch>>> {
    let Some((br, wg)) = v.shape(p) else {
        return Ok(None);
    };
    // the GroupNorm the split pair would run must be the serial sums the kernel repeats
    let by_size = || group_norm::Variant::for_shape(p.cy as usize, p.ly as usize, p.g as usize);
    let serial = blk.norm.variant.unwrap_or_else(by_size) == group_norm::Variant::Serial;
    let buffers = ctx.limits.max_storage_buffers_per_shader_stage;
    let needs = match v {
        Variant::Fused { .. } => STORAGE_BUFFERS,
        _ => STORAGE_BUFFERS - 2,
    };
    let serial_entry = matches!(v, Variant::FusedSerial { .. } | Variant::FusedRows { .. });
    // the row entry sums as conv1d's row variant does, where that applies
    if let Variant::FusedRows { br, wg } = v {
        let rows = conv1d::Variant::Rows { br, wg };
        if !rows.applies(conv1d::Entry::Forward, p) {
            return Ok(None);
        }
    }
    // the serial entry's invocations each take a whole group: no workgroup to fill
    let gpw = if serial_entry {
        1
    } else {
        groups_per_workgroup(p, br, wg)
    };
    let fits = p.k <= conv1d::MAX_K && buffers >= needs && gpw > 0;
    if !serial || !fits {
        return Ok(None);
    }
    let n = &blk.norm;
    let [emb, res, copy] = blk.post.binds(ctx, n.gamma)?;
    let mut common: Vec<(u32, Bind)> = vec![
        (3, blk.bias.into()),
        (4, n.x.into()),
        (9, n.gamma.into()),
        (10, n.beta.into()),
        (11, n.y.into()),
        (12, n.stats.into()),
        (13, blk.act.into()),
        (14, emb),
        (15, res),
        (16, copy),
    ];
    let max = ctx.limits.max_compute_workgroups_per_dimension;
    let grid = |q: &Params| -> Result<[u32; 3]> {
        let groups = (q.c1 - q.c0) / (q.cy / q.g);
        let g = if serial_entry {
            [(q.b * groups).div_ceil(wg), 1, 1]
        } else {
            [groups.div_ceil(gpw), q.b, 1]
        };
        if g.iter().any(|&n| n > max) {
            bail!(
                "conv_norm: {} batch rows x {groups} groups need more than {max} workgroups per dimension",
                q.b
            );
        }
        Ok(g)
    };
    let mut q = *p;
    q.gpw = gpw;
    if let Variant::Fused { .. } = v {
        common.extend([(1, blk.x.into()), (2, blk.w.into())]);
        return Ok(Some(vec![Launch {
            params: q,
            binds: common,
            groups: grid(&q)?,
        }]));
    }
    // the window entries: chunks of batch rows x whole groups, each window on the uniform
    // alignment
    let u = |v: u32| v as usize;
    let align = (ctx.limits.min_uniform_buffer_offset_alignment / 4) as usize;
    let cpg = u(p.cy / p.g);
    let (x_row, w_group) = (u(p.cx * p.lx), cpg * u(p.cx * p.k));
    let (Some(nb), Some(ng)) = (
        conv1d::per_window(u(p.b), &[x_row], align),
        conv1d::per_window(u(p.g), &[w_group], align),
    ) else {
        return Ok(None);
    };
    let (xb, wb) = (Bind::from(blk.x), Bind::from(blk.w));
    let mut out = Vec::new();
    for g0 in (0..u(p.g)).step_by(ng) {
        for b0 in (0..u(p.b)).step_by(nb) {
            let (su, wu) = match (
                xb.uniform_window(b0 * x_row, ctx),
                wb.uniform_window(g0 * w_group, ctx),
            ) {
                (Some(su), Some(wu)) => (su, wu),
                _ => return Ok(None),
            };
            let mut c = q;
            (c.b0, c.b) = (b0 as u32, nb.min(u(p.b) - b0) as u32);
            (c.c0, c.c1) = ((g0 * cpg) as u32, ((g0 + ng).min(u(p.g)) * cpg) as u32);
            let mut binds = common.clone();
            binds.extend([(7, su), (8, wu)]);
            out.push(Launch {
                params: c,
                binds,
                groups: grid(&c)?,
            });
        }
    }
    Ok(Some(out))
}

fn kernel(ctx: &GpuContext, v: Variant, p: &Params) -> Result<Arc<Kernel>> {
    let entry = match v {
        Variant::Fused { .. } => "forward_norm",
        Variant::FusedUniform { .. } => "forward_norm_uniform",
        Variant::FusedSerial { .. } => "forward_norm_serial",
        Variant::FusedRows { .. } => "forward_norm_rows",
        Variant::Split => bail!("conv_norm: the split variant has no kernel of its own"),
    };
    let (br, wg) = v.shape(p).expect("a fused variant");
    let mut consts = vec![("WG", wg as f64), ("BR", br as f64), ("KT", p.k as f64)];
    if let Variant::FusedRows { .. } = v {
        consts.extend([("LQ", (p.ly / 4) as f64), ("PT", p.pad as f64)]);
    }
    ctx.kernel(SHADER, entry, &consts)
}

/// Records the block in variant `v`, planned as `plan` (None for `Split`).
fn record(
    ctx: &GpuContext,
    batch: &mut Batch,
    v: Variant,
    (blk, p): (&Block, &Params),
    planned: Option<Vec<Launch>>,
) -> Result<()> {
    let Some(launches) = planned else {
        if v != Variant::Split {
            bail!("conv_norm: variant {} does not apply here", v.label());
        }
        let g = Geom::new(1, p.pad as usize);
        conv1d::forward(ctx, batch, blk.x, blk.w, Some(blk.bias), blk.norm.x, g)?;
        return group_norm::forward_act(ctx, batch, &blk.norm, blk.act, blk.post);
    };
    for l in launches {
        let k = kernel(ctx, v, &l.params)?;
        let q = &l.params;
        batch.dispatch(&k, Some(bytemuck::bytes_of(q)), &l.binds, l.groups)?;
        let macs = q.b as f64 * (q.c1 - q.c0) as f64 * q.ly as f64 * q.cx as f64 * q.k as f64;
        batch.count(FAMILY, 2.0 * macs);
    }
    Ok(())
}

/// Records one block: conv, GroupNorm, Mish and the epilogue, in the variant measured fastest
/// for its shape (or the default, `Fused { br: 8, wg: 64 }` where it applies).
pub fn forward(ctx: &GpuContext, batch: &mut Batch, blk: &Block) -> Result<()> {
    let p = params(blk)?;
    // the epilogue's flags are left out: they decide no variant's applicability, and blocks
    // that differ only in them share one timing
    let shape = || {
        let rows = tune::rows(p.b);
        format!("{rows} cx{} l{} cy{} k{} g{}", p.cx, p.lx, p.cy, p.k, p.g)
    };
    // each variant's plan made once: asking whether it applies plans it, and the chosen one's
    // plan is then recorded as it is (this runs for every block of every sampling step)
    let plans = std::cell::RefCell::new(Vec::<(Variant, Option<Vec<Launch>>)>::new());
    let applies = |v: Variant| {
        if v == Variant::Split {
            return true;
        }
        if let Some((_, l)) = plans.borrow().iter().find(|(u, _)| *u == v) {
            return l.is_some();
        }
        let l = plan(ctx, v, &p, blk).ok().flatten();
        let ok = l.is_some();
        plans.borrow_mut().push((v, l));
        ok
    };
    let fused = Variant::Fused { br: 8, wg: 64 };
    let default = if applies(fused) {
        fused
    } else {
        Variant::Split
    };
    let mut scratch = None;
    let v = tune::choose(ctx, FAMILY, shape, Variant::all(), applies, default, |v| {
        if scratch.is_none() {
            scratch = Some(Outputs::like(ctx, blk)?);
        }
        let out = scratch.as_ref().expect("made above");
        let b = blk.with_outputs(out);
        let mut tb = ctx.batch("conv_norm tuning");
        record(ctx, &mut tb, v, (&b, &p), plan(ctx, v, &p, &b)?)?;
        Ok(tb)
    })?;
    let planned = plans
        .borrow_mut()
        .iter_mut()
        .find(|(u, _)| *u == v)
        .map(|(_, l)| l.take());
    let planned = match planned {
        Some(l) => l,
        None => plan(ctx, v, &p, blk)?,
    };
    record(ctx, batch, v, (blk, &p), planned)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params(b: u32, cy: u32, g: u32, l: u32) -> Params {
        Params {
            b,
            cx: 8,
            lx: l,
            cy,
            ly: l,
            k: 5,
            stride: 1,
            pad: 2,
            g,
            ..bytemuck::Zeroable::zeroed()
        }
    }

    #[test]
    fn groups_per_workgroup_fill_the_workgroup_and_no_more() {
        // 6 channels a group, length 16 (4 position blocks): 8 groups x 6 = 48 channels in
        // blocks of 8 = 6 x 4 = 24 tasks
        assert_eq!(groups_per_workgroup(&params(2, 48, 8, 16), 8, 64), 8);
        // 5 groups: 30 channels, 4 blocks (one straddles two groups), 16 tasks
        assert_eq!(groups_per_workgroup(&params(2, 48, 8, 16), 8, 16), 5);
        // one group's tasks (64 channels in blocks of 4, 16 x 4 = 64) exactly fill 64
        assert_eq!(groups_per_workgroup(&params(2, 512, 8, 16), 4, 64), 1);
        assert_eq!(groups_per_workgroup(&params(2, 512, 8, 16), 4, 16), 0);
        // never more groups than invocations (one per group's sums)
        assert_eq!(groups_per_workgroup(&params(2, 32, 32, 4), 8, 16), 16);
    }
}
