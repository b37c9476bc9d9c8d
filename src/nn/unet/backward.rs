//! TemporalUnet backward: the forward's dispatches in reverse, parameter gradients into
//! `grads`, activation gradients into workspace tensors `g.<activation>`. An activation read by
//! two consumers (a skip, a block input with an identity residual, the shared embedding) gets
//! its gradient written by the first and accumulated by the second.

use super::{GROUPS, InputGrads, KERNEL, Res, TemporalUnet};
use crate::gpu::{Batch, GpuContext, Tensor};
use crate::nn::ops::linear::{self, Grads};
use crate::nn::ops::{conv_transpose1d, conv1d, elementwise, embed, group_norm, mish};
use anyhow::{Result, anyhow};

impl TemporalUnet {
    /// Gradients of Linear(`name`) from dy: weight and bias into `grads`, and dL/dx into the
    /// gradient buffer of activation `x_name` when given.
    fn linear_bwd(
        &mut self,
        ctx: &GpuContext,
        batch: &mut Batch,
        name: &str,
        x_name: &str,
        dy: &Tensor,
        want_dx: bool,
    ) -> Result<Option<Tensor>> {
        let x = self.saved(x_name)?;
        let w = self.p(&format!("{name}.weight"))?;
        let (dw, db) = (
            self.g(&format!("{name}.weight"))?,
            self.g(&format!("{name}.bias"))?,
        );
        let grads = Grads {
            dw: Some(&dw),
            db: Some(&db),
            dx: None,
            accumulate: self.accumulate_grads,
        };
        linear::backward(ctx, batch, &x, &w, dy, &grads)?;
        if !want_dx {
            return Ok(None);
        }
        let (dx, acc) = self.grad_buf(ctx, x_name, &x.shape)?;
        let grads = Grads {
            dx: Some(&dx),
            accumulate: acc,
            ..Default::default()
        };
        linear::backward(ctx, batch, &x, &w, dy, &grads)?;
        Ok(Some(dx))
    }

    /// dL/d(mish input) into `g.<x_name>` (written, not accumulated).
    fn mish_bwd(
        &mut self,
        ctx: &GpuContext,
        batch: &mut Batch,
        x_name: &str,
        gy: &Tensor,
    ) -> Result<Tensor> {
        let x = self.saved(x_name)?;
        let gx = self.buf(ctx, &format!("g.{x_name}"), &x.shape)?;
        mish::backward(ctx, batch, &x, gy, &gx)?;
        Ok(gx)
    }

    /// A conv's weight and bias gradients from gy and its input x; dL/dx into `g.<x_name>`.
    #[allow(clippy::too_many_arguments)]
    fn conv_bwd(
        &mut self,
        ctx: &GpuContext,
        batch: &mut Batch,
        name: &str,
        x_name: &str,
        gy: &Tensor,
        (stride, pad): (usize, usize),
        transposed: bool,
    ) -> Result<()> {
        let x = self.saved(x_name)?;
        let w = self.p(&format!("{name}.weight"))?;
        let (gw, gb) = (
            self.g(&format!("{name}.weight"))?,
            self.g(&format!("{name}.bias"))?,
        );
        let acc_p = self.accumulate_grads;
        conv1d::bias_grad(ctx, batch, gy, &gb, acc_p)?;
        let (gx, acc) = self.grad_buf(ctx, x_name, &x.shape)?;
        if transposed {
            conv_transpose1d::weight_grad(ctx, batch, gy, &x, &gw, stride, pad, acc_p)?;
            conv_transpose1d::input_grad(ctx, batch, gy, &w, &gx, stride, pad, acc)
        } else {
            conv1d::weight_grad(ctx, batch, gy, &x, &gw, stride, pad, acc_p)?;
            conv1d::input_grad(ctx, batch, gy, &w, &gx, stride, pad, acc)
        }
    }

    /// Backward of block `pre` (conv k5 -> groupnorm -> mish) whose input is activation `x_name`.
    fn block_bwd(
        &mut self,
        ctx: &GpuContext,
        batch: &mut Batch,
        pre: &str,
        x_name: &str,
        gm: &Tensor,
    ) -> Result<()> {
        let gn = self.mish_bwd(ctx, batch, &format!("{pre}.n"), gm)?;
        let z = self.saved(&format!("{pre}.z"))?;
        let stats = self.saved(&format!("{pre}.stats"))?;
        let gamma = self.p(&format!("{pre}.norm.weight"))?;
        let gz = self.buf(ctx, &format!("g.{pre}.z"), &z.shape)?;
        let (gg, gb) = (
            self.g(&format!("{pre}.norm.weight"))?,
            self.g(&format!("{pre}.norm.bias"))?,
        );
        let acc_p = self.accumulate_grads;
        group_norm::backward(
            ctx, batch, &z, &gamma, &stats, GROUPS, &gn, &gz, &gg, &gb, acc_p,
        )?;
        self.conv_bwd(
            ctx,
            batch,
            &format!("{pre}.conv"),
            x_name,
            &gz,
            (1, KERNEL / 2),
            false,
        )
    }

    /// Backward of residual block `r` with input activation `x_name`; its output's gradient is
    /// `g.<r.name>`.
    fn res_bwd(
        &mut self,
        ctx: &GpuContext,
        batch: &mut Batch,
        r: &Res,
        x_name: &str,
    ) -> Result<()> {
        let gout = self.saved(&format!("g.{}", r.name))?;
        let a_name = format!("{}.block0.m", r.name);
        self.block_bwd(ctx, batch, &format!("{}.block1", r.name), &a_name, &gout)?;
        let ga = self.saved(&format!("g.{a_name}"))?;
        let gep = self.buf(ctx, &format!("g.{}.ep", r.name), &[ga.shape[0], r.cout])?;
        embed::sum_over_len(ctx, batch, &ga, &gep, false)?;
        self.linear_bwd(
            ctx,
            batch,
            &format!("{}.emb", r.name),
            "emb_mish",
            &gep,
            true,
        )?;
        self.block_bwd(ctx, batch, &format!("{}.block0", r.name), x_name, &ga)?;
        if r.has_residual_conv() {
            self.conv_bwd(
                ctx,
                batch,
                &format!("{}.residual", r.name),
                x_name,
                &gout,
                (1, 0),
                false,
            )
        } else {
            let (gx, acc) = self.grad_buf(ctx, x_name, &gout.shape)?;
            debug_assert!(acc, "block0 wrote the input gradient first");
            elementwise::axpy(ctx, batch, &gx, 1.0, &gout)
        }
    }

    /// Records the backward pass of the last recorded forward for dL/dy = `gy` [B, H, obs].
    /// Parameter gradients are overwritten in `grads`, or added to them when
    /// `accumulate_grads` is set (micro-batches: the first with it off, later ones on).
    pub fn record_backward(
        &mut self,
        ctx: &GpuContext,
        batch: &mut Batch,
        gy: &Tensor,
    ) -> Result<InputGrads> {
        let (b, returns, mask) = match &self.saved {
            Some(s) => (s.batch, s.returns.clone(), s.mask.clone()),
            None => {
                return Err(anyhow!(
                    "U-Net: record a forward pass before the backward pass"
                ));
            }
        };
        let cfg = self.cfg.clone();
        let (dim, n) = (cfg.dim, cfg.levels());
        gy.expect_shape(&[b, cfg.horizon, cfg.obs_dim])?;
        self.ws.written.clear();
        let go = self.buf(ctx, "g.final.out", &[b, cfg.obs_dim, cfg.horizon])?;
        embed::transpose(ctx, batch, gy, &go)?;
        self.conv_bwd(ctx, batch, "final.out", "final.block.m", &go, (1, 0), false)?;
        let top = if n > 1 {
            format!("up.{}.upsample", n - 2)
        } else {
            "mid.res1".to_string()
        };
        let gfb = self.saved("g.final.block.m")?;
        self.block_bwd(ctx, batch, "final.block", &top, &gfb)?;
        for j in (0..n - 1).rev() {
            let gu = self.saved(&format!("g.up.{j}.upsample"))?;
            self.conv_bwd(
                ctx,
                batch,
                &format!("up.{j}.upsample"),
                &format!("up.{j}.res1"),
                &gu,
                (2, 1),
                true,
            )?;
            self.res_bwd(ctx, batch, &cfg.up_res(j, 1), &format!("up.{j}.res0"))?;
            self.res_bwd(ctx, batch, &cfg.up_res(j, 0), &format!("up.{j}.cat"))?;
            // split the concat's gradient: current path first, then the skip
            let gcat = self.saved(&format!("g.up.{j}.cat"))?;
            let (_, co) = cfg.up_channels(j);
            let prev = if j == 0 {
                "mid.res1".to_string()
            } else {
                format!("up.{}.upsample", j - 1)
            };
            let skip = format!("down.{}.res1", n - 1 - j);
            for (name, off) in [(prev, 0), (skip, co)] {
                let shape = self.saved(&name)?.shape;
                let (g, acc) = self.grad_buf(ctx, &name, &shape)?;
                embed::copy_channels(ctx, batch, &gcat, off, &g, 0, co, None, acc)?;
            }
        }
        self.res_bwd(ctx, batch, &cfg.mid_res(1), "mid.res0")?;
        self.res_bwd(ctx, batch, &cfg.mid_res(0), &format!("down.{}.res1", n - 1))?;
        for i in (0..n).rev() {
            if i + 1 < n {
                let gd = self.saved(&format!("g.down.{i}.downsample"))?;
                self.conv_bwd(
                    ctx,
                    batch,
                    &format!("down.{i}.downsample"),
                    &format!("down.{i}.res1"),
                    &gd,
                    (2, 1),
                    false,
                )?;
            }
            self.res_bwd(ctx, batch, &cfg.down_res(i, 1), &format!("down.{i}.res0"))?;
            let input = if i == 0 {
                "x_t".to_string()
            } else {
                format!("down.{}.downsample", i - 1)
            };
            self.res_bwd(ctx, batch, &cfg.down_res(i, 0), &input)?;
        }
        let gx = self.buf(ctx, "g.x", &[b, cfg.horizon, cfg.obs_dim])?;
        embed::transpose(ctx, batch, &self.saved("g.x_t")?, &gx)?;
        // the embedding: mish, then split into the time part and the (masked) returns part
        let gme = self.saved("g.emb_mish")?;
        let ge = self.mish_bwd(ctx, batch, "emb", &gme)?;
        let col = |t: &Tensor| t.reshape(&[t.shape[0], t.shape[1], 1]);
        let gtemb = self.buf(ctx, "g.temb", &[b, dim])?;
        embed::copy_channels(
            ctx,
            batch,
            &col(&ge)?,
            0,
            &col(&gtemb)?,
            0,
            dim,
            None,
            false,
        )?;
        let gm0 = self.linear_bwd(ctx, batch, "time_mlp.lin1", "time_mlp.m0", &gtemb, true)?;
        let gh0 = self.mish_bwd(ctx, batch, "time_mlp.h0", &gm0.unwrap_or(gtemb))?;
        self.linear_bwd(ctx, batch, "time_mlp.lin0", "temb_sin", &gh0, false)?;
        let greturns = match returns {
            Some(_) => {
                let gr2 = self.buf(ctx, "g.returns_mlp.out", &[b, dim])?;
                embed::copy_channels(
                    ctx,
                    batch,
                    &col(&ge)?,
                    dim,
                    &col(&gr2)?,
                    0,
                    dim,
                    mask.as_ref(),
                    false,
                )?;
                let mut g = gr2;
                for (lin, x_name, pre_mish) in [
                    ("lin2", "returns_mlp.m1", "returns_mlp.h1"),
                    ("lin1", "returns_mlp.m0", "returns_mlp.h0"),
                ] {
                    let gm = self.linear_bwd(
                        ctx,
                        batch,
                        &format!("returns_mlp.{lin}"),
                        x_name,
                        &g,
                        true,
                    )?;
                    g = self.mish_bwd(ctx, batch, pre_mish, &gm.unwrap_or(g))?;
                }
                self.linear_bwd(ctx, batch, "returns_mlp.lin0", "returns", &g, true)?
            }
            None => None,
        };
        Ok(InputGrads {
            x: gx,
            returns: greturns,
        })
    }
}
