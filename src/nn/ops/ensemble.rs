//! Host side of `shaders/ensemble.wgsl`: what the replanning gate reads from an ensemble's
//! member probabilities.

use crate::gpu::{DType, GpuContext, Tensor};
use anyhow::{Result, bail};

const SHADER: &str = "ensemble";
const WG: u32 = 64;

/// Mirrors `Params` in the shader (checked by a layout test).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Params {
    pub members: u32,
    pub rows: u32,
    pub classes: u32,
    pub _pad0: u32,
}

/// Per-row statistics of an ensemble of M members over N rows and C classes.
pub struct Stats {
    /// `[N, C]`: mean of the members' probabilities.
    pub p_mean: Tensor,
    /// `[N]`: entropy of `p_mean` in nats (total uncertainty).
    pub entropy: Tensor,
    /// `[N]`: mean of the members' entropies (aleatoric part).
    pub aleatoric: Tensor,
    /// `[N]`: entropy - aleatoric, the mutual information (epistemic part), clamped at 0.
    pub epistemic: Tensor,
    /// `U32 [N]`: argmax of `p_mean`, the first class on ties.
    pub action: Tensor,
    /// `[N, 4]`: (action, entropy, aleatoric, epistemic) per row, for one readback.
    pub gate: Tensor,
}

/// One row of [`Stats::gate`], decoded.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GateRow {
    pub action: u32,
    pub entropy: f32,
    pub aleatoric: f32,
    pub epistemic: f32,
}

impl GateRow {
    /// Decodes the `[N, 4]` gate rows read back from [`Stats::gate`].
    pub fn decode(packed: &[f32]) -> Vec<GateRow> {
        packed
            .chunks_exact(4)
            .map(|r| GateRow {
                action: r[0] as u32,
                entropy: r[1],
                aleatoric: r[2],
                epistemic: r[3],
            })
            .collect()
    }
}

impl Stats {
    /// Output tensors for `n` rows of `classes` classes.
    pub fn new(ctx: &GpuContext, n: usize, classes: usize) -> Result<Stats> {
        Ok(Stats {
            p_mean: ctx.zeros("ensemble.p_mean", &[n, classes], DType::F32)?,
            entropy: ctx.zeros("ensemble.entropy", &[n], DType::F32)?,
            aleatoric: ctx.zeros("ensemble.aleatoric", &[n], DType::F32)?,
            epistemic: ctx.zeros("ensemble.epistemic", &[n], DType::F32)?,
            action: ctx.zeros("ensemble.action", &[n], DType::U32)?,
            gate: ctx.zeros("ensemble.gate", &[n, 4], DType::F32)?,
        })
    }

    fn check(&self, n: usize, c: usize) -> Result<()> {
        self.p_mean.expect_shape(&[n, c])?;
        self.gate.expect_shape(&[n, 4])?;
        for t in [
            &self.entropy,
            &self.aleatoric,
            &self.epistemic,
            &self.action,
        ] {
            t.expect_shape(&[n])?;
        }
        if self.action.dtype != DType::U32 {
            bail!("tensor `{}` must be U32", self.action.name);
        }
        Ok(())
    }
}

/// Fills `out` from `probs` `[M, N, C]` (each member's softmax).
pub fn stats(
    ctx: &GpuContext,
    batch: &mut crate::gpu::Batch,
    probs: &Tensor,
    out: &Stats,
) -> Result<()> {
    let [m, n, c] = probs.shape[..] else {
        bail!(
            "tensor `{}` has shape {:?}, expected [members, rows, classes]",
            probs.name,
            probs.shape
        );
    };
    if m == 0 || c == 0 {
        bail!(
            "tensor `{}` {:?}: no members or classes",
            probs.name,
            probs.shape
        );
    }
    out.check(n, c)?;
    let p = Params {
        members: u32::try_from(m)?,
        rows: u32::try_from(n)?,
        classes: u32::try_from(c)?,
        _pad0: 0,
    };
    let k = ctx.kernel(SHADER, "stats", &[])?;
    batch.dispatch(
        &k,
        Some(bytemuck::bytes_of(&p)),
        &[
            (1, probs.into()),
            (2, (&out.p_mean).into()),
            (3, (&out.entropy).into()),
            (4, (&out.aleatoric).into()),
            (5, (&out.epistemic).into()),
            (6, (&out.action).into()),
            (7, (&out.gate).into()),
        ],
        ctx.grid_1d(n, WG),
    )
}
