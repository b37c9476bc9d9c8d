//! Host side of `shaders/group_norm.wgsl`: GroupNorm forward (saving per-group mean and rstd)
//! and backward (input, gamma and beta gradients).

use crate::gpu::{Batch, Bind, GpuContext, Tensor};
use anyhow::{Result, bail};

const SHADER: &str = "group_norm";
const WG: u32 = 64;
/// PyTorch's default, used by every GroupNorm in the U-Net.
pub const EPS: f32 = 1e-5;
/// Groups of at most this many values take the serial variant (see the shader's header).
/// Measured on lavapipe at n = 32: the serial forward is ~10x faster than the tree.
pub const SERIAL_MAX_N: usize = 256;

/// How the per-group sums are split (the shader's two variants).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Variant {
    /// One workgroup per (b, g), tree reduction in workgroup memory.
    Workgroup,
    /// One invocation per (b, g), plain loop.
    Serial,
}

impl Variant {
    /// The variant for x [B, C, L] in `groups` groups: by the group size C/G * L.
    pub fn for_shape(c: usize, l: usize, groups: usize) -> Variant {
        if (c / groups.max(1)) * l <= SERIAL_MAX_N {
            Variant::Serial
        } else {
            Variant::Workgroup
        }
    }

    fn forward_entry(self) -> &'static str {
        match self {
            Variant::Workgroup => "forward",
            Variant::Serial => "forward_serial",
        }
    }

    fn forward_act_entry(self) -> &'static str {
        match self {
            Variant::Workgroup => "forward_act",
            Variant::Serial => "forward_serial_act",
        }
    }

    fn backward_x_entry(self) -> &'static str {
        match self {
            Variant::Workgroup => "backward_x",
            Variant::Serial => "backward_x_serial",
        }
    }

    fn grid(self, ctx: &GpuContext, p: &Params) -> [u32; 3] {
        match self {
            // one workgroup per (b, g): folded into 2-D like grid_1d, with a group size of 1
            Variant::Workgroup => ctx.grid_1d((p.b * p.g) as usize, 1),
            Variant::Serial => ctx.grid_1d((p.b * p.g) as usize, WG),
        }
    }
}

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
    pub emb_row0: u32,
    pub copy_c: u32,
    pub copy_off: u32,
    pub _pad: [u32; 2],
}

/// Shape of the saved statistics for x [B, C, L]: [B, G, 2] (mean, rstd).
pub fn stats_shape(b: usize, groups: usize) -> [usize; 3] {
    [b, groups, 2]
}

pub(crate) fn params(
    x: &Tensor,
    gamma: &Tensor,
    groups: usize,
    others: &[&Tensor],
) -> Result<Params> {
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
        emb_row0: 0,
        copy_c: 0,
        copy_off: 0,
        _pad: [0; 2],
    })
}

fn auto(p: &Params) -> Variant {
    Variant::for_shape(p.c as usize, p.l as usize, p.g as usize)
}

/// The tensors of one GroupNorm forward: y = groupnorm(x) * gamma + beta over `groups`
/// groups, with the per-group (mean, rstd) saved to `stats` [B, G, 2].
#[derive(Clone, Copy)]
pub struct Norm<'a> {
    pub x: &'a Tensor,
    pub gamma: &'a Tensor,
    pub beta: &'a Tensor,
    pub groups: usize,
    pub y: &'a Tensor,
    pub stats: &'a Tensor,
    /// None: by the group size, as `forward` does.
    pub variant: Option<Variant>,
}

/// y = groupnorm(x) * gamma + beta; writes `stats` [B, G, 2] for `backward`.
pub fn forward(ctx: &GpuContext, batch: &mut Batch, n: &Norm) -> Result<()> {
    record_forward(ctx, batch, n, None)
}

/// What the fused entries add to act = mish(y), in this order.
#[derive(Clone, Copy, Default)]
pub struct Epilogue<'a> {
    /// emb [rows, C] over the length, batch row b taking row `row0 + b` (a sampling call keeps
    /// every step's embedding in one table).
    pub emb: Option<(&'a Tensor, usize)>,
    /// A [B, C, L] tensor added elementwise (a residual block's skip path).
    pub residual: Option<&'a Tensor>,
    /// (dst [B, C2, L], off): act written again into channels off..off + C of dst (the U-Net's
    /// skip concat, filled by the block that makes the skip).
    pub copy: Option<(&'a Tensor, usize)>,
}

/// Where an epilogue writes and what it adds, as the act entries' Params carry it.
pub(crate) struct EpilogueFields {
    /// group_norm.wgsl's bits: 4 add emb, 8 add res, 16 copy.
    pub flags: u32,
    pub emb_row0: u32,
    pub copy_c: u32,
    pub copy_off: u32,
}

impl Epilogue<'_> {
    /// The fields for act [b, c, l], checking that the embedding has the rows and the copy's
    /// destination the channels.
    pub(crate) fn fields(&self, b: usize, c: usize, l: usize) -> Result<EpilogueFields> {
        let mut f = EpilogueFields {
            flags: 0,
            emb_row0: 0,
            copy_c: 0,
            copy_off: 0,
        };
        if let Some((e, row0)) = self.emb {
            if e.shape.len() != 2 || e.shape[1] != c || e.shape[0] < row0 + b {
                bail!(
                    "epilogue: embedding `{}` {:?} has no rows {row0}..{} of {c} channels",
                    e.name,
                    e.shape,
                    row0 + b
                );
            }
            f.flags |= 4;
            f.emb_row0 = row0 as u32;
        }
        if let Some(r) = self.residual {
            r.expect_shape(&[b, c, l])?;
            f.flags |= 8;
        }
        if let Some((dst, off)) = self.copy {
            let fits = dst.shape.len() == 3
                && dst.shape[0] == b
                && dst.shape[2] == l
                && off + c <= dst.shape[1];
            if !fits {
                bail!(
                    "epilogue: channels {off}..{} of `{}` {:?} do not take act [{b}, {c}, {l}]",
                    off + c,
                    dst.name,
                    dst.shape
                );
            }
            f.flags |= 16;
            f.copy_c = dst.shape[1] as u32;
            f.copy_off = off as u32;
        }
        Ok(f)
    }

    /// The emb, res and copy bindings; a shader never touches one without its flag, so
    /// `filler` (any read-only tensor) and the spare buffer fill the absent ones' slots.
    pub(crate) fn binds(&self, ctx: &GpuContext, filler: &Tensor) -> Result<[Bind; 3]> {
        let spare = ctx.spare()?;
        Ok([
            self.emb.map_or(filler, |e| e.0).into(),
            self.residual.unwrap_or(filler).into(),
            self.copy.map_or(&spare, |c| c.0).into(),
        ])
    }
}

/// The U-Net block's GroupNorm -> Mish (-> + embedding) (-> + residual) in one pass: the
/// GroupNorm of `n` (y and stats written as `forward` writes them) and act = mish(y) plus
/// `post`; act equals mish::forward of y followed by embed::add_over_len and
/// elementwise::add, bit for bit.
pub fn forward_act(
    ctx: &GpuContext,
    batch: &mut Batch,
    n: &Norm,
    act: &Tensor,
    post: Epilogue,
) -> Result<()> {
    record_forward(ctx, batch, n, Some((act, post)))
}

/// `forward`, or with `act` (and its epilogue) `forward_act`.
fn record_forward(
    ctx: &GpuContext,
    batch: &mut Batch,
    n: &Norm,
    act: Option<(&Tensor, Epilogue)>,
) -> Result<()> {
    let mut checked = vec![n.beta, n.y, n.stats];
    checked.extend(act.map(|a| a.0));
    let mut p = params(n.x, n.gamma, n.groups, &checked)?;
    n.stats.expect_shape(&stats_shape(p.b as usize, n.groups))?;
    let v = n.variant.unwrap_or_else(|| auto(&p));
    let mut binds: Vec<(u32, Bind)> = vec![
        (1, n.x.into()),
        (2, n.gamma.into()),
        (3, n.beta.into()),
        (4, n.y.into()),
        (5, n.stats.into()),
    ];
    let entry = match act {
        None => v.forward_entry(),
        Some((act, post)) => {
            let f = post.fields(p.b as usize, p.c as usize, p.l as usize)?;
            p.flags |= f.flags;
            (p.emb_row0, p.copy_c, p.copy_off) = (f.emb_row0, f.copy_c, f.copy_off);
            binds.push((11, act.into()));
            let [emb, res, copy] = post.binds(ctx, n.gamma)?;
            binds.extend([(12, emb), (13, res), (14, copy)]);
            v.forward_act_entry()
        }
    };
    let k = ctx.kernel(SHADER, entry, &[("WG", WG as f64)])?;
    batch.dispatch(&k, Some(bytemuck::bytes_of(&p)), &binds, v.grid(ctx, &p))
}

/// Where `backward` writes the affine gradients.
#[derive(Clone, Copy)]
pub struct Affine<'a> {
    pub ggamma: &'a Tensor,
    pub gbeta: &'a Tensor,
    /// Add into ggamma / gbeta instead of overwriting them.
    pub accumulate: bool,
}

/// The tensors of one GroupNorm backward: gx [B, C, L] from gy, and the affine gradients;
/// `x` and `stats` are the forward's (gx is always overwritten).
#[derive(Clone, Copy)]
pub struct NormGrad<'a> {
    pub x: &'a Tensor,
    pub gamma: &'a Tensor,
    pub stats: &'a Tensor,
    pub groups: usize,
    pub gy: &'a Tensor,
    pub gx: &'a Tensor,
    pub affine: Affine<'a>,
    /// backward_x's variant; None: by the group size.
    pub variant: Option<Variant>,
}

/// Gradients from gy: gx, ggamma and gbeta (see [`NormGrad`]).
pub fn backward(ctx: &GpuContext, batch: &mut Batch, g: &NormGrad) -> Result<()> {
    let NormGrad {
        x,
        gamma,
        stats,
        groups,
        gy,
        gx,
        variant,
        ..
    } = *g;
    let Affine {
        ggamma,
        gbeta,
        accumulate: accumulate_affine,
    } = g.affine;
    let mut p = params(x, gamma, groups, &[gy, gx, ggamma, gbeta, stats])?;
    stats.expect_shape(&stats_shape(p.b as usize, groups))?;
    let pb = bytemuck::bytes_of(&p);
    let v = variant.unwrap_or_else(|| auto(&p));
    let k = ctx.kernel(SHADER, v.backward_x_entry(), &[("WG", WG as f64)])?;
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
        v.grid(ctx, &p),
    )?;
    let wg = ctx.serial_wg();
    let k = ctx.kernel(SHADER, "backward_affine", &[("WG", wg as f64)])?;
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
        ctx.grid_1d(p.c as usize, wg),
    )
}
