//! Host side of `shaders/softmax_ce.wgsl`: softmax, per-row cross-entropy with integer labels,
//! (masked) mean losses and the gradient wrt the logits.
//!
//! Logits are `[.., N, C]`: any number of leading blocks (an ensemble's M members) of N rows
//! with C classes. Labels (`U32 [N]`) and weights (`[N]`) are shared by every block. A loss per
//! block is `loss[z] = sum_i w[i] ce[z, i] / sum_i w[i]`: weights of 1 give the mean CE, a 0/1
//! mask the masked mean. Labels outside `0..C` give NaN losses and gradients, never a silent
//! value.

use super::activation::same_shapes;
use crate::gpu::{Batch, Bind, DType, GpuContext, Tensor};
use anyhow::{Result, bail};

const SHADER: &str = "softmax_ce";
const WG: u32 = 64;

/// Mirrors `Params` in the shader (checked by a layout test).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Params {
    pub rows: u32,
    pub classes: u32,
    pub period: u32,
    pub label_period: u32,
}

/// What the loss compares the logits with.
#[derive(Clone, Copy)]
pub struct Targets<'a> {
    /// `U32 [N]` class indices shared by every block of N rows, or `U32 [rows]`, one per row
    /// (each ensemble member its own minibatch).
    pub labels: &'a Tensor,
    /// `[N]` per-row weights (a padding mask, or ones).
    pub weights: &'a Tensor,
    /// `[1]`: 1 / sum(weights), written by [`mask_norm`] (0 when the weights sum to 0).
    pub norm: &'a Tensor,
}

/// (rows, classes) of a `[.., C]` tensor.
fn rows_classes(t: &Tensor) -> Result<(usize, usize)> {
    match t.shape.last() {
        Some(&c) if c > 0 => Ok((t.numel() / c, c)),
        _ => bail!(
            "tensor `{}` has shape {:?}, expected [.., classes] with classes > 0",
            t.name,
            t.shape
        ),
    }
}

fn dispatch(
    ctx: &GpuContext,
    batch: &mut Batch,
    entry: &'static str,
    p: Params,
    binds: &[(u32, Bind)],
    groups: [u32; 3],
) -> Result<()> {
    let k = ctx.kernel(SHADER, entry, &[])?;
    batch.dispatch(&k, Some(bytemuck::bytes_of(&p)), binds, groups)
}

fn params(rows: usize, classes: usize, period: usize) -> Result<Params> {
    let period = u32::try_from(period.max(1))?;
    Ok(Params {
        rows: u32::try_from(rows)?,
        classes: u32::try_from(classes)?,
        period,
        label_period: period,
    })
}

/// `params` for a labelled entry: the labels repeat every N rows, or cover every row.
fn labelled(rows: usize, classes: usize, n: usize, labels: &Tensor) -> Result<Params> {
    let mut p = params(rows, classes, n)?;
    p.label_period = u32::try_from(labels.numel().max(1))?;
    Ok(p)
}

/// probs = softmax(logits) over the last axis.
pub fn softmax(ctx: &GpuContext, batch: &mut Batch, logits: &Tensor, probs: &Tensor) -> Result<()> {
    same_shapes(&[logits, probs])?;
    let (rows, c) = rows_classes(logits)?;
    let binds = [(1, logits.into()), (6, probs.into())];
    let g = ctx.grid_1d(rows, WG);
    dispatch(ctx, batch, "softmax", params(rows, c, 1)?, &binds, g)
}

/// dlogits from dprobs through probs = softmax(logits): `p * (g - sum(p * g))` per row.
pub fn softmax_backward(
    ctx: &GpuContext,
    batch: &mut Batch,
    probs: &Tensor,
    dprobs: &Tensor,
    dlogits: &Tensor,
) -> Result<()> {
    same_shapes(&[probs, dprobs, dlogits])?;
    let (rows, c) = rows_classes(probs)?;
    let binds = [(1, probs.into()), (5, dprobs.into()), (6, dlogits.into())];
    let g = ctx.grid_1d(rows, WG);
    dispatch(
        ctx,
        batch,
        "softmax_backward",
        params(rows, c, 1)?,
        &binds,
        g,
    )
}

/// Checks `labels` (`[N]`, or `[rows]` for per-block labels) against `[.., N, C]` logits;
/// returns (rows, classes, N).
fn check_labels(logits: &Tensor, labels: &Tensor) -> Result<(usize, usize, usize)> {
    let (rows, c) = rows_classes(logits)?;
    let r = logits.shape.len();
    if r < 2 {
        bail!(
            "logits `{}` have shape {:?}, expected [.., N, classes]",
            logits.name,
            logits.shape
        );
    }
    let n = logits.shape[r - 2];
    let ok_len = labels.shape.len() == 1 && (labels.shape[0] == n || labels.shape[0] == rows);
    if labels.dtype != DType::U32 || !ok_len {
        bail!(
            "labels `{}` {:?} {:?}: expected U32 [{n}] (shared by every block) or [{rows}] (one per row) for logits `{}` {:?}",
            labels.name,
            labels.shape,
            labels.dtype,
            logits.name,
            logits.shape
        );
    }
    Ok((rows, c, n))
}

/// ce[.., i] = logsumexp(logits[.., i, :]) - logits[.., i, labels[i]]; `ce` is `[.., N]`.
pub fn ce_rows(
    ctx: &GpuContext,
    batch: &mut Batch,
    logits: &Tensor,
    labels: &Tensor,
    ce: &Tensor,
) -> Result<()> {
    let (rows, c, n) = check_labels(logits, labels)?;
    ce.expect_shape(&logits.shape[..logits.shape.len() - 1])?;
    let binds = [(1, logits.into()), (2, labels.into()), (6, ce.into())];
    let g = ctx.grid_1d(rows, WG);
    dispatch(
        ctx,
        batch,
        "ce_rows",
        labelled(rows, c, n, labels)?,
        &binds,
        g,
    )
}

/// norm[0] = 1 / sum(weights) (0 if that sum is 0); `norm` is `[1]`.
pub fn mask_norm(
    ctx: &GpuContext,
    batch: &mut Batch,
    weights: &Tensor,
    norm: &Tensor,
) -> Result<()> {
    if weights.shape.len() != 1 {
        bail!(
            "weights `{}` {:?}: expected [N]",
            weights.name,
            weights.shape
        );
    }
    norm.expect_shape(&[1])?;
    let binds = [(3, weights.into()), (6, norm.into())];
    let p = params(0, 1, weights.numel())?;
    dispatch(ctx, batch, "mask_norm", p, &binds, [1, 1, 1])
}

/// out[z] = norm[0] * sum_i weights[i] * values[z, i] for values `[.., N]`, out `[B]`.
pub fn weighted_mean(
    ctx: &GpuContext,
    batch: &mut Batch,
    values: &Tensor,
    weights: &Tensor,
    norm: &Tensor,
    out: &Tensor,
) -> Result<()> {
    let n = weights.numel();
    if weights.shape.len() != 1 || values.shape.last() != Some(&n) {
        bail!(
            "values `{}` {:?} and weights `{}` {:?}: expected [.., N] and [N]",
            values.name,
            values.shape,
            weights.name,
            weights.shape
        );
    }
    norm.expect_shape(&[1])?;
    let blocks = values.numel() / n.max(1);
    out.expect_shape(&[blocks])?;
    if blocks > ctx.limits.max_compute_workgroups_per_dimension as usize {
        bail!(
            "weighted mean into `{}`: {blocks} blocks is too many",
            out.name
        );
    }
    let binds = [
        (1, values.into()),
        (3, weights.into()),
        (4, norm.into()),
        (6, out.into()),
    ];
    let p = params(0, 1, n)?;
    dispatch(
        ctx,
        batch,
        "weighted_mean",
        p,
        &binds,
        [blocks as u32, 1, 1],
    )
}

/// Per-block weighted-mean CE: `ce` (`[.., N]` scratch) and `loss` (`[B]`). Needs
/// `targets.norm` from [`mask_norm`] earlier in the same or an earlier batch.
pub fn ce_loss(
    ctx: &GpuContext,
    batch: &mut Batch,
    logits: &Tensor,
    targets: Targets,
    ce: &Tensor,
    loss: &Tensor,
) -> Result<()> {
    ce_rows(ctx, batch, logits, targets.labels, ce)?;
    weighted_mean(ctx, batch, ce, targets.weights, targets.norm, loss)
}

/// dlogits for L = sum_z gloss[z] * loss[z] (loss from [`ce_loss`]): per row,
/// `gloss[z] * norm * w[i] * (softmax - onehot(label))`. `gloss` is `[B]`.
pub fn ce_backward(
    ctx: &GpuContext,
    batch: &mut Batch,
    logits: &Tensor,
    targets: Targets,
    gloss: &Tensor,
    dlogits: &Tensor,
) -> Result<()> {
    let (rows, c, n) = check_labels(logits, targets.labels)?;
    same_shapes(&[logits, dlogits])?;
    targets.weights.expect_shape(&[n])?;
    targets.norm.expect_shape(&[1])?;
    gloss.expect_shape(&[rows / n.max(1)])?;
    let binds = [
        (1, logits.into()),
        (2, targets.labels.into()),
        (3, targets.weights.into()),
        (4, targets.norm.into()),
        (5, gloss.into()),
        (6, dlogits.into()),
    ];
    let g = ctx.grid_1d(rows, WG);
    let p = labelled(rows, c, n, targets.labels)?;
    dispatch(ctx, batch, "ce_backward", p, &binds, g)
}
