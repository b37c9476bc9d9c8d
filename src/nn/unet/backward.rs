//! TemporalUnet backward: the forward's dispatches in reverse, parameter gradients into
//! `grads`, activation gradients into workspace tensors `g.<activation>`. An activation read by
//! two consumers (a skip, a block input with an identity residual, the shared embedding) gets
//! its gradient written by the first and accumulated by the second.

use super::names::{self, Block};
use super::{GROUPS, InputGrads, KERNEL, Res, TemporalUnet, UnetConfig};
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
        let gx = self.buf(ctx, &names::grad(x_name), &x.shape)?;
        mish::backward(ctx, batch, &x, gy, &gx)?;
        Ok(gx)
    }

    /// Conv `name`'s weight and bias gradients from gy and its input activation `x_name`;
    /// dL/dx into `g.<x_name>`.
    fn conv_bwd(
        &mut self,
        ctx: &GpuContext,
        batch: &mut Batch,
        (name, x_name): (&str, &str),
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
        let g = conv1d::Geom::new(stride, pad);
        if transposed {
            conv_transpose1d::weight_grad(ctx, batch, gy, &x, &gw, g, acc_p)?;
            conv_transpose1d::input_grad(ctx, batch, gy, &w, &gx, g, acc)
        } else {
            conv1d::weight_grad(ctx, batch, gy, &x, &gw, g, acc_p)?;
            conv1d::input_grad(ctx, batch, gy, &w, &gx, g, acc)
        }
    }

    /// Backward of block `pre` (conv k5 -> groupnorm -> mish) whose input is activation `x_name`.
    fn block_bwd(
        &mut self,
        ctx: &GpuContext,
        batch: &mut Batch,
        blk: &Block,
        x_name: &str,
        gm: &Tensor,
    ) -> Result<()> {
        let pre = &blk.0;
        let gn = self.mish_bwd(ctx, batch, &blk.norm_out(), gm)?;
        let z = self.saved(&blk.conv_out())?;
        let stats = self.saved(&blk.stats())?;
        let gamma = self.p(&format!("{pre}.norm.weight"))?;
        let gz = self.buf(ctx, &names::grad(&blk.conv_out()), &z.shape)?;
        let (gg, gb) = (
            self.g(&format!("{pre}.norm.weight"))?,
            self.g(&format!("{pre}.norm.bias"))?,
        );
        let acc_p = self.accumulate_grads;
        let grads = group_norm::NormGrad {
            x: &z,
            gamma: &gamma,
            stats: &stats,
            groups: GROUPS,
            gy: &gn,
            gx: &gz,
            affine: group_norm::Affine {
                ggamma: &gg,
                gbeta: &gb,
                accumulate: acc_p,
            },
            variant: None,
        };
        group_norm::backward(ctx, batch, &grads)?;
        self.conv_bwd(
            ctx,
            batch,
            (&blk.conv(), x_name),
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
        let gout = self.saved(&names::grad(&r.name))?;
        let (b0, b1) = (names::block(&r.name, 0), names::block(&r.name, 1));
        self.block_bwd(ctx, batch, &b1, &b0.out(), &gout)?;
        let ga = self.saved(&names::grad(&b0.out()))?;
        let gep_name = names::grad(&names::emb_out(&r.name));
        let gep = self.buf(ctx, &gep_name, &[ga.shape[0], r.cout])?;
        embed::sum_over_len(ctx, batch, &ga, &gep, false)?;
        self.linear_bwd(
            ctx,
            batch,
            &format!("{}.emb", r.name),
            "emb_mish",
            &gep,
            true,
        )?;
        self.block_bwd(ctx, batch, &b0, x_name, &ga)?;
        if r.has_residual_conv() {
            self.conv_bwd(
                ctx,
                batch,
                (&format!("{}.residual", r.name), x_name),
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
    /// `accumulate_grads` is set.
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
        let n = cfg.levels();
        gy.expect_shape(&[b, cfg.horizon, cfg.obs_dim])?;
        self.ws.written.clear();
        self.output_head_bwd(ctx, batch, gy, &cfg, b)?;
        self.up_path_bwd(ctx, batch, &cfg)?;
        self.res_bwd(ctx, batch, &cfg.mid_res(1), &cfg.mid_res(0).name)?;
        self.res_bwd(ctx, batch, &cfg.mid_res(0), &cfg.down_res(n - 1, 1).name)?;
        self.down_path_bwd(ctx, batch, &cfg)?;
        let gx = self.buf(ctx, &names::grad("x"), &[b, cfg.horizon, cfg.obs_dim])?;
        embed::transpose(ctx, batch, &self.saved(&names::grad("x_t"))?, &gx)?;
        // the embedding: mish, then split into the time part and the (masked) returns part
        let gme = self.saved(&names::grad("emb_mish"))?;
        let ge = self.mish_bwd(ctx, batch, "emb", &gme)?;
        self.time_mlp_bwd(ctx, batch, &ge, b)?;
        let greturns = match returns {
            Some(_) => self.returns_mlp_bwd(ctx, batch, &ge, b, mask.as_ref())?,
            None => None,
        };
        Ok(InputGrads {
            x: gx,
            returns: greturns,
        })
    }

    /// Backward of the output head: dL/dy to channels-first, the final 1x1 conv, then the
    /// final block into the gradient of the up path's (or, with one level, mid's) output.
    fn output_head_bwd(
        &mut self,
        ctx: &GpuContext,
        batch: &mut Batch,
        gy: &Tensor,
        cfg: &UnetConfig,
        b: usize,
    ) -> Result<()> {
        let n = cfg.levels();
        let go = self.buf(
            ctx,
            &names::grad("final.out"),
            &[b, cfg.obs_dim, cfg.horizon],
        )?;
        embed::transpose(ctx, batch, gy, &go)?;
        let fb = names::final_block();
        self.conv_bwd(ctx, batch, ("final.out", &fb.out()), &go, (1, 0), false)?;
        let top = if n > 1 {
            names::upsample(n - 2)
        } else {
            cfg.mid_res(1).name
        };
        let gfb = self.saved(&names::grad(&fb.out()))?;
        self.block_bwd(ctx, batch, &fb, &top, &gfb)
    }

    /// Backward of the up path, top level first: the upsampling conv, both residual blocks,
    /// then the level's concat gradient split between the path below and the skip.
    fn up_path_bwd(&mut self, ctx: &GpuContext, batch: &mut Batch, cfg: &UnetConfig) -> Result<()> {
        for j in (0..cfg.levels() - 1).rev() {
            self.resample_bwd(
                ctx,
                batch,
                &names::upsample(j),
                &cfg.up_res(j, 1).name,
                true,
            )?;
            self.res_bwd(ctx, batch, &cfg.up_res(j, 1), &cfg.up_res(j, 0).name)?;
            self.res_bwd(ctx, batch, &cfg.up_res(j, 0), &names::up_cat(j))?;
            self.split_concat_grad(ctx, batch, cfg, j)?;
        }
        Ok(())
    }

    /// Splits the gradient of up level j's concat: current path first (into mid's or the
    /// previous upsample's output), then the skip (into its down level's output).
    fn split_concat_grad(
        &mut self,
        ctx: &GpuContext,
        batch: &mut Batch,
        cfg: &UnetConfig,
        j: usize,
    ) -> Result<()> {
        let n = cfg.levels();
        let gcat = self.saved(&names::grad(&names::up_cat(j)))?;
        let (_, co) = cfg.up_channels(j);
        let prev = if j == 0 {
            cfg.mid_res(1).name
        } else {
            names::upsample(j - 1)
        };
        let skip = cfg.down_res(n - 1 - j, 1).name;
        for (name, off) in [(prev, 0), (skip, co)] {
            let shape = self.saved(&name)?.shape;
            let (g, acc) = self.grad_buf(ctx, &name, &shape)?;
            embed::copy_channels(ctx, batch, (&gcat, off), (&g, 0), co, None, acc)?;
        }
        Ok(())
    }

    /// Backward of the down path, deepest level first: the downsampling conv (all levels but
    /// the last), then both residual blocks into the level's input (x_t at level 0).
    fn down_path_bwd(
        &mut self,
        ctx: &GpuContext,
        batch: &mut Batch,
        cfg: &UnetConfig,
    ) -> Result<()> {
        let n = cfg.levels();
        for i in (0..n).rev() {
            if i + 1 < n {
                let res1 = cfg.down_res(i, 1).name;
                self.resample_bwd(ctx, batch, &names::downsample(i), &res1, false)?;
            }
            self.res_bwd(ctx, batch, &cfg.down_res(i, 1), &cfg.down_res(i, 0).name)?;
            let input = if i == 0 {
                "x_t".to_string()
            } else {
                names::downsample(i - 1)
            };
            self.res_bwd(ctx, batch, &cfg.down_res(i, 0), &input)?;
        }
        Ok(())
    }

    /// Backward of stride-2 conv `name` (transposed: an upsample) on activation `x_name`,
    /// from its output's gradient `g.<name>`.
    fn resample_bwd(
        &mut self,
        ctx: &GpuContext,
        batch: &mut Batch,
        name: &str,
        x_name: &str,
        transposed: bool,
    ) -> Result<()> {
        let gy = self.saved(&names::grad(name))?;
        self.conv_bwd(ctx, batch, (name, x_name), &gy, (2, 1), transposed)
    }

    /// Backward of the time MLP from the embedding's time half; its sinusoidal input takes no
    /// gradient.
    fn time_mlp_bwd(
        &mut self,
        ctx: &GpuContext,
        batch: &mut Batch,
        ge: &Tensor,
        b: usize,
    ) -> Result<()> {
        let gtemb = self.embedding_part_grad(ctx, batch, (ge, 0), "temb", b, None)?;
        let lin1 = ("time_mlp.lin1", "time_mlp.m0", "time_mlp.h0");
        let gh0 = self.linear_mish_bwd(ctx, batch, lin1, gtemb)?;
        self.linear_bwd(ctx, batch, "time_mlp.lin0", "temb_sin", &gh0, false)?;
        Ok(())
    }

    /// Backward of the returns MLP from the embedding's returns half, its rows scaled by the
    /// keep-mask when given; returns dL/d(returns).
    fn returns_mlp_bwd(
        &mut self,
        ctx: &GpuContext,
        batch: &mut Batch,
        ge: &Tensor,
        b: usize,
        mask: Option<&Tensor>,
    ) -> Result<Option<Tensor>> {
        let dim = self.cfg.dim;
        let mut g = self.embedding_part_grad(ctx, batch, (ge, dim), "returns_mlp.out", b, mask)?;
        for layer in [
            ("returns_mlp.lin2", "returns_mlp.m1", "returns_mlp.h1"),
            ("returns_mlp.lin1", "returns_mlp.m0", "returns_mlp.h0"),
        ] {
            g = self.linear_mish_bwd(ctx, batch, layer, g)?;
        }
        self.linear_bwd(ctx, batch, "returns_mlp.lin0", "returns", &g, true)
    }

    /// dL/d(one half of the embedding) into a fresh `g.<name>` [B, dim]: channels
    /// `off..off + dim` of the embedding's gradient `ge`, rows scaled by `mask` when given.
    fn embedding_part_grad(
        &mut self,
        ctx: &GpuContext,
        batch: &mut Batch,
        (ge, off): (&Tensor, usize),
        name: &str,
        b: usize,
        mask: Option<&Tensor>,
    ) -> Result<Tensor> {
        let dim = self.cfg.dim;
        let col = |t: &Tensor| t.reshape(&[t.shape[0], t.shape[1], 1]);
        let g = self.buf(ctx, &names::grad(name), &[b, dim])?;
        embed::copy_channels(
            ctx,
            batch,
            (&col(ge)?, off),
            (&col(&g)?, 0),
            dim,
            mask,
            false,
        )?;
        Ok(g)
    }

    /// Back through Linear(`lin`) on activation `x_name` = mish(`pre_mish`): dL/d(`pre_mish`)
    /// from the linear's output gradient `g`.
    fn linear_mish_bwd(
        &mut self,
        ctx: &GpuContext,
        batch: &mut Batch,
        (lin, x_name, pre_mish): (&str, &str, &str),
        g: Tensor,
    ) -> Result<Tensor> {
        let gm = self.linear_bwd(ctx, batch, lin, x_name, &g, true)?;
        self.mish_bwd(ctx, batch, pre_mish, &gm.unwrap_or(g))
    }
}
