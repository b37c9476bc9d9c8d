//! One micro-batch of a training step: its rows filled on the host (`Rows`), uploaded into a
//! context's buffers (`Io`), and its noising, forward, loss and backward recorded there.
//!
//! A step of `grad_accum` micro-batches sums their gradients in micro-batch order: the first
//! writes the gradients, each later one writes a spare set that is then added in. So a
//! micro-batch computes the same bits on any context, and `Side` can run every odd one on a
//! second context (a second lane, src/gpu/lanes.rs) while the first runs the even ones: the
//! trained model is the same with one lane or two.

use super::sample::Prediction;
use crate::gpu::{Batch, DType, GpuContext, Tensor};
use crate::nn::checkpoint::ParamSet;
use crate::nn::ops::{ddpm, loss};
use crate::nn::unet::{Inputs, TemporalUnet};
use anyhow::{Result, anyhow, bail};
use std::sync::mpsc;

/// A micro-batch's device buffers on one context.
pub(super) struct Io {
    x0: Tensor,
    /// x0 - s0 per plan step: the target of a `Prediction::Residual` model.
    change: Tensor,
    coef: Tensor,
    request: Tensor,
    t: Tensor,
    returns: Tensor,
    mask: Tensor,
    noise: Tensor,
    x_noisy: Tensor,
    /// The loss weight of each plan value [H, D] (validation's, and training's without
    /// min-SNR weighting).
    pub weights: Tensor,
    /// With min-SNR weighting: the micro-batch's weights [B, H, D].
    snr: Option<Tensor>,
    /// One loss a micro-batch of the step.
    pub loss: Vec<Tensor>,
    gy: Tensor,
}

impl Io {
    /// Buffers for `b` rows of plans [h, d], `weights` the row weights [h, d].
    pub fn new(
        ctx: &GpuContext,
        (b, h, d): (usize, usize, usize),
        weights: &[f32],
        min_snr: bool,
        micros: usize,
    ) -> Result<Io> {
        let z = |n: &str, s: &[usize]| ctx.zeros(n, s, DType::F32);
        Ok(Io {
            x0: z("train.x0", &[b, h, d])?,
            change: z("train.change", &[b, h, d])?,
            coef: z("train.coef", &[b, 2])?,
            request: ctx.zeros("train.request", &[b], DType::U32)?,
            t: ctx.zeros("train.t", &[b], DType::U32)?,
            returns: z("train.returns", &[b, 1])?,
            mask: z("train.mask", &[b])?,
            noise: z("train.noise", &[b, h, d])?,
            x_noisy: z("train.x_noisy", &[b, h, d])?,
            weights: ctx.upload_f32("train.loss_weights", &[h, d], weights)?,
            snr: match min_snr {
                true => Some(z("train.snr_weights", &[b, h, d])?),
                false => None,
            },
            loss: (0..micros)
                .map(|i| z(&format!("train.loss{i}"), &[1]))
                .collect::<Result<_>>()?,
            gy: z("train.gy", &[b, h, d])?,
        })
    }
}

/// A micro-batch's rows as the host fills them.
pub(super) struct Rows {
    pub x0: Vec<f32>,
    /// The residual target (x0 minus each window's first state), for `Prediction::Residual`.
    pub change: Option<Vec<f32>>,
    pub coef: Vec<f32>,
    pub t: Vec<u32>,
    pub returns: Vec<f32>,
    pub mask: Vec<f32>,
    pub request: Vec<u32>,
    /// Min-SNR loss weights [B, H, D], where the training uses them.
    pub snr: Option<Vec<f32>>,
}

impl Rows {
    pub fn upload(&self, ctx: &GpuContext, io: &Io) -> Result<()> {
        ctx.write_f32(&io.x0, &self.x0)?;
        if let Some(c) = &self.change {
            ctx.write_f32(&io.change, c)?;
        }
        ctx.write_f32(&io.coef, &self.coef)?;
        ctx.write_f32(&io.returns, &self.returns)?;
        ctx.write_f32(&io.mask, &self.mask)?;
        ctx.write_u32(&io.t, &self.t)?;
        ctx.write_u32(&io.request, &self.request)?;
        match (&self.snr, &io.snr) {
            (Some(w), Some(t)) => ctx.write_f32(t, w),
            (None, _) => Ok(()),
            (Some(_), None) => bail!("diffusion: min-SNR weights for buffers made without them"),
        }
    }
}

/// Records the noising and the U-Net forward of the uploaded rows, noise keyed by (`seed`,
/// request, `step`); returns the prediction and its target.
pub(super) fn record_denoise(
    (ctx, net, io): (&GpuContext, &mut TemporalUnet, &Io),
    batch: &mut Batch,
    (seed, step): (u32, u32),
    predict: Prediction,
) -> Result<(Tensor, Tensor)> {
    let noise = ddpm::Noise::Counter { seed, step };
    let out = (&io.noise, &io.x_noisy);
    ddpm::q_sample(ctx, batch, &io.x0, &io.coef, &io.request, noise, out)?;
    let returns = net.cfg.returns_condition.then_some(&io.returns);
    let mask = returns.map(|_| &io.mask);
    let inp = Inputs {
        x: &io.x_noisy,
        t: &io.t,
        returns,
        mask,
    };
    let y = net.record_forward(ctx, batch, &inp)?;
    let target = match predict {
        Prediction::Eps => &io.noise,
        Prediction::X0 | Prediction::Change => &io.x0,
        Prediction::Residual => &io.change,
    };
    Ok((y, target.clone()))
}

/// What a micro-batch's training pass needs to know of its step.
#[derive(Clone, Copy)]
pub(super) struct Pass {
    pub seed: u32,
    pub step: u32,
    pub predict: Prediction,
    /// The micro-batch's share of the step's gradient, 1 / grad_accum.
    pub share: f32,
}

/// Records micro-batch `micro`'s forward, loss (into `io.loss[micro]`) and backward: the
/// gradients overwrite `net.grads`.
pub(super) fn record_micro(
    (ctx, net, io): (&GpuContext, &mut TemporalUnet, &Io),
    batch: &mut Batch,
    pass: Pass,
    micro: usize,
) -> Result<()> {
    let (y, target) = record_denoise((ctx, net, io), batch, (pass.seed, pass.step), pass.predict)?;
    let weights = io.snr.as_ref().unwrap_or(&io.weights);
    loss::mse_forward(ctx, batch, &y, &target, weights, &io.loss[micro])?;
    loss::mse_grad(ctx, batch, &y, &target, weights, pass.share, &io.gy)?;
    // always overwrite: a step's micro-batches are summed in order by `record_add`
    net.accumulate_grads = false;
    net.record_backward(ctx, batch, &io.gy).map(|_| ())
}

/// `record_micro` with the gradients written into `into` instead of `net.grads`.
pub(super) fn record_micro_into(
    (ctx, net, io): (&GpuContext, &mut TemporalUnet, &Io),
    into: &mut ParamSet,
    batch: &mut Batch,
    pass: Pass,
    micro: usize,
) -> Result<()> {
    std::mem::swap(&mut net.grads, into);
    let r = record_micro((ctx, net, io), batch, pass, micro);
    std::mem::swap(&mut net.grads, into);
    r
}

/// A copy of the model on a second context that runs the odd micro-batches of each step.
pub(super) struct Side<'a> {
    pub ctx: &'a GpuContext,
    pub net: TemporalUnet,
    io: Io,
}

/// A micro-batch's gradients (flat buffers) and loss as the side sends them back, in the
/// order of its micro-batches.
pub(super) struct Done {
    pub grads: Vec<Vec<f32>>,
    pub loss: f32,
}

impl<'a> Side<'a> {
    pub fn new(ctx: &'a GpuContext, net: TemporalUnet, io: Io) -> Side<'a> {
        Side { ctx, net, io }
    }

    /// Runs each of `micros` (index, rows) in turn and sends its gradients and loss back.
    pub fn run(
        &mut self,
        micros: &[(usize, &Rows)],
        pass: Pass,
        tx: mpsc::Sender<Done>,
    ) -> Result<()> {
        let ctx = self.ctx;
        for &(micro, rows) in micros {
            rows.upload(ctx, &self.io)?;
            let mut batch = ctx.batch("diffusion train (second lane)");
            record_micro((ctx, &mut self.net, &self.io), &mut batch, pass, micro)?;
            batch.run()?;
            let grads = self.net.grads.read_flats(ctx)?;
            let loss = ctx.read_f32(&self.io.loss[micro])?[0];
            tx.send(Done { grads, loss }).map_err(|_| {
                anyhow!("diffusion: the first lane stopped waiting for micro-batch {micro}")
            })?;
        }
        Ok(())
    }
}
