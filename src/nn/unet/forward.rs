//! TemporalUnet forward (docs/kernels.md, "the temporal U-Net"), recorded into one batch.

use super::names::{self, Block};
use super::{GROUPS, Inputs, Res, Saved, TemporalUnet};
use crate::gpu::{Batch, DType, GpuContext, Tensor};
use crate::nn::ops::group_norm::Epilogue;
use crate::nn::ops::{conv_norm, conv_transpose1d, conv1d, embed, group_norm, linear, mish};
use anyhow::{Result, bail};

impl TemporalUnet {
    fn check_inputs(&self, inp: &Inputs) -> Result<usize> {
        let c = &self.cfg;
        let b = inp.x.shape.first().copied().unwrap_or(0);
        inp.x.expect_shape(&[b, c.horizon, c.obs_dim])?;
        if b == 0 {
            bail!("U-Net: input `{}` has an empty batch", inp.x.name);
        }
        if inp.t.dtype != DType::U32 {
            bail!("U-Net: steps `{}` must be U32", inp.t.name);
        }
        inp.t.expect_shape(&[b])?;
        match (c.returns_condition, inp.returns) {
            (true, Some(r)) => r.expect_shape(&[b, 1])?,
            (true, None) => bail!("U-Net: a return-conditioned model needs returns [B, 1]"),
            (false, Some(r)) => bail!(
                "U-Net: `{}` given to a model without returns conditioning",
                r.name
            ),
            (false, None) => {}
        }
        if let Some(m) = inp.mask {
            if !c.returns_condition {
                bail!(
                    "U-Net: mask `{}` given to a model without returns conditioning",
                    m.name
                );
            }
            m.expect_shape(&[b])?;
        }
        Ok(b)
    }

    /// Linear(`name`)'s weight and bias.
    fn layer(&self, name: &str) -> Result<(Tensor, Tensor)> {
        Ok((
            self.p(&format!("{name}.weight"))?,
            self.p(&format!("{name}.bias"))?,
        ))
    }

    /// `h` through Linear(`name`) into workspace tensor `out` [B, out].
    fn linear_fwd(
        &mut self,
        ctx: &GpuContext,
        batch: &mut Batch,
        name: &str,
        h: &Tensor,
        out: &str,
    ) -> Result<Tensor> {
        let (w, bias) = self.layer(name)?;
        let y = self.buf(ctx, out, &[h.shape[0], w.shape[0]])?;
        linear::forward(ctx, batch, h, &w, Some(&bias), &y)?;
        Ok(y)
    }

    /// Linear(`name`) of `h` into workspace tensor `out` and its Mish into `act`, one
    /// dispatch; returns both.
    fn linear_mish_fwd(
        &mut self,
        ctx: &GpuContext,
        batch: &mut Batch,
        (name, h): (&str, &Tensor),
        (out, act): (&str, &str),
    ) -> Result<(Tensor, Tensor)> {
        let (w, bias) = self.layer(name)?;
        let shape = [h.shape[0], w.shape[0]];
        let (y, m) = (self.buf(ctx, out, &shape)?, self.buf(ctx, act, &shape)?);
        linear::forward_act(ctx, batch, h, &w, Some(&bias), &y, &m)?;
        Ok((y, m))
    }

    fn mish_fwd(
        &mut self,
        ctx: &GpuContext,
        batch: &mut Batch,
        x: &Tensor,
        out: &str,
    ) -> Result<Tensor> {
        let y = self.buf(ctx, out, &x.shape)?;
        mish::forward(ctx, batch, x, &y)?;
        Ok(y)
    }

    /// mish(groupnorm(conv_k5(h))) plus `post` (an embedding over the length, or the residual
    /// path), written to workspace tensor `out`, saving the block's activations
    /// (`names::Block`); one dispatch where `conv_norm`'s fused kernel runs.
    fn block_fwd(
        &mut self,
        ctx: &GpuContext,
        batch: &mut Batch,
        blk: &Block,
        (h, post): (&Tensor, Epilogue),
        (cout, out): (usize, &str),
    ) -> Result<Tensor> {
        let (b, l) = (h.shape[0], h.shape[2]);
        let pre = &blk.0;
        let z = self.buf(ctx, &blk.conv_out(), &[b, cout, l])?;
        let w = self.p(&format!("{pre}.conv.weight"))?;
        let bias = self.p(&format!("{pre}.conv.bias"))?;
        let n = self.buf(ctx, &blk.norm_out(), &z.shape)?;
        let stats = self.buf(ctx, &blk.stats(), &group_norm::stats_shape(b, GROUPS))?;
        let gamma = self.p(&format!("{pre}.norm.weight"))?;
        let beta = self.p(&format!("{pre}.norm.bias"))?;
        let out = self.buf(ctx, out, &z.shape)?;
        let norm = group_norm::Norm {
            x: &z,
            gamma: &gamma,
            beta: &beta,
            groups: GROUPS,
            y: &n,
            stats: &stats,
            variant: None,
        };
        let block = conv_norm::Block {
            x: h,
            w: &w,
            bias: &bias,
            norm,
            act: &out,
            post,
        };
        conv_norm::forward(ctx, batch, &block)?;
        Ok(out)
    }

    /// res(h, e) = block1(block0(h) + ep[row0..row0 + B][:, :, None]) + residual(h), output
    /// `r.name`; ep = emb(mish(e)) is the table `record_embedding` wrote. The residual add is
    /// block1's epilogue, and so is a copy of the output into channels off.. of `copy`.
    fn res_fwd(
        &mut self,
        ctx: &GpuContext,
        batch: &mut Batch,
        r: &Res,
        (h, row0): (&Tensor, usize),
        copy: Option<(&Tensor, usize)>,
    ) -> Result<Tensor> {
        let ep = self.saved(&names::emb_out(&r.name))?;
        let b0 = names::block(&r.name, 0);
        let post = Epilogue {
            emb: Some((&ep, row0)),
            ..Default::default()
        };
        let a = self.block_fwd(ctx, batch, &b0, (h, post), (r.cout, &b0.out()))?;
        let skip = if r.has_residual_conv() {
            let (b, l) = (h.shape[0], h.shape[2]);
            let rr = self.buf(ctx, &names::residual_out(&r.name), &[b, r.cout, l])?;
            let w = self.p(&format!("{}.residual.weight", r.name))?;
            let bias = self.p(&format!("{}.residual.bias", r.name))?;
            conv1d::forward(ctx, batch, h, &w, Some(&bias), &rr, conv1d::Geom::new(1, 0))?;
            rr
        } else {
            h.clone()
        };
        let post = Epilogue {
            emb: None,
            residual: Some(&skip),
            copy,
        };
        let b1 = names::block(&r.name, 1);
        self.block_fwd(ctx, batch, &b1, (&a, post), (r.cout, &r.name))
    }

    /// Records the embedding half of the forward for `t` [N] (and returns / mask): the time
    /// (and return) MLPs, e, mish(e), and every residual block's projection `<res>.ep` [N, cout].
    /// Its rows are any N (a training batch, or a sampling call's every step at once).
    pub fn record_embedding(
        &mut self,
        ctx: &GpuContext,
        batch: &mut Batch,
        t: &Tensor,
        cond: Option<(&Tensor, Option<&Tensor>)>,
    ) -> Result<()> {
        let b = t.shape.first().copied().unwrap_or(0);
        if t.dtype != DType::U32 || t.shape.len() != 1 || b == 0 {
            bail!("U-Net: steps `{}` must be U32 [N], N > 0", t.name);
        }
        if cond.is_some() != self.cfg.returns_condition {
            bail!(
                "U-Net: a model with returns_condition = {} given {} returns",
                self.cfg.returns_condition,
                if cond.is_some() { "" } else { "no" }
            );
        }
        let cfg = self.cfg.clone();
        let (dim, e_dim) = (cfg.dim, cfg.embed_dim());
        let s = self.buf(ctx, "temb_sin", &[b, dim])?;
        let table = self.time_table.clone();
        embed::sinusoidal(ctx, batch, t, &table, &s)?;
        let (_, m0) = self.linear_mish_fwd(
            ctx,
            batch,
            ("time_mlp.lin0", &s),
            ("time_mlp.h0", "time_mlp.m0"),
        )?;
        let me = match cond {
            // without returns e is the time embedding itself: written in place, no copy, and
            // its Mish by the same dispatch
            None => {
                let (e, me) =
                    self.linear_mish_fwd(ctx, batch, ("time_mlp.lin1", &m0), ("emb", "emb_mish"))?;
                self.ws.tensors.insert("temb".into(), e);
                me
            }
            Some((ret, mask)) => {
                let temb = self.linear_fwd(ctx, batch, "time_mlp.lin1", &m0, "temb")?;
                let e = self.buf(ctx, "emb", &[b, e_dim])?;
                let col = |t: &Tensor| t.reshape(&[t.shape[0], t.shape[1], 1]);
                embed::copy_channels(
                    ctx,
                    batch,
                    (&col(&temb)?, 0),
                    (&col(&e)?, 0),
                    dim,
                    None,
                    false,
                )?;
                // the returns MLP's first weight gradient reads its input
                self.ws.tensors.insert("returns".into(), ret.clone());
                let (_, r0m) = self.linear_mish_fwd(
                    ctx,
                    batch,
                    ("returns_mlp.lin0", ret),
                    ("returns_mlp.h0", "returns_mlp.m0"),
                )?;
                let (_, r1m) = self.linear_mish_fwd(
                    ctx,
                    batch,
                    ("returns_mlp.lin1", &r0m),
                    ("returns_mlp.h1", "returns_mlp.m1"),
                )?;
                let r2 =
                    self.linear_fwd(ctx, batch, "returns_mlp.lin2", &r1m, "returns_mlp.out")?;
                embed::copy_channels(
                    ctx,
                    batch,
                    (&col(&r2)?, 0),
                    (&col(&e)?, dim),
                    dim,
                    mask,
                    false,
                )?;
                self.mish_fwd(ctx, batch, &e, "emb_mish")?
            }
        };
        for r in cfg.res_blocks() {
            let emb = format!("{}.emb", r.name);
            self.linear_fwd(ctx, batch, &emb, &me, &names::emb_out(&r.name))?;
        }
        Ok(())
    }

    /// Records the whole forward pass; returns the output tensor y [B, H, obs] (a workspace
    /// tensor, overwritten by the next forward).
    pub fn record_forward(
        &mut self,
        ctx: &GpuContext,
        batch: &mut Batch,
        inp: &Inputs,
    ) -> Result<Tensor> {
        let b = self.check_inputs(inp)?;
        self.record_embedding(ctx, batch, inp.t, inp.returns.map(|r| (r, inp.mask)))?;
        let y = self.record_trunk(ctx, batch, inp.x, 0)?;
        self.saved = Some(Saved {
            batch: b,
            returns: inp.returns.cloned(),
            mask: inp.mask.cloned(),
        });
        Ok(y)
    }

    /// The forward of x [B, H, obs] on embedding rows row0..row0 + B of the tables the last
    /// `record_embedding` wrote (a sampling call records them once for all its steps). Not
    /// for training: the backward needs the embedding of the same rows.
    pub fn record_forward_from_table(
        &mut self,
        ctx: &GpuContext,
        batch: &mut Batch,
        x: &Tensor,
        row0: usize,
    ) -> Result<Tensor> {
        let c = &self.cfg;
        let b = x.shape.first().copied().unwrap_or(0);
        x.expect_shape(&[b, c.horizon, c.obs_dim])?;
        let rows = self.saved("emb_mish")?.shape[0];
        if b == 0 || row0 + b > rows {
            bail!(
                "U-Net: `{}` needs embedding rows {row0}..{} of {rows}",
                x.name,
                row0 + b
            );
        }
        self.saved = None;
        self.record_trunk(ctx, batch, x, row0)
    }

    /// Everything after the embedding: x [B, H, obs] -> y [B, H, obs].
    fn record_trunk(
        &mut self,
        ctx: &GpuContext,
        batch: &mut Batch,
        x: &Tensor,
        row0: usize,
    ) -> Result<Tensor> {
        let cfg = self.cfg.clone();
        let (b, dim, n) = (x.shape[0], cfg.dim, cfg.levels());
        let xt = self.buf(ctx, "x_t", &[b, cfg.obs_dim, cfg.horizon])?;
        embed::transpose(ctx, batch, x, &xt)?;
        let mut h = xt;
        // Up level j concatenates [current path; skip of down level n-1-j]: the skip's block
        // (and mid.res1 for j = 0) writes its half of the concat as it writes its own output.
        let cat_for = |j: usize| (j + 1 < n).then(|| names::up_cat(j));
        for i in 0..n {
            h = self.res_fwd(ctx, batch, &cfg.down_res(i, 0), (&h, row0), None)?;
            let r1 = cfg.down_res(i, 1);
            let copy = match (i > 0).then(|| cat_for(n - 1 - i)).flatten() {
                Some(name) => Some((
                    self.buf(ctx, &name, &[b, 2 * r1.cout, h.shape[2]])?,
                    r1.cout,
                )),
                None => None,
            };
            h = self.res_fwd(
                ctx,
                batch,
                &r1,
                (&h, row0),
                copy.as_ref().map(|(t, o)| (t, *o)),
            )?;
            if i + 1 < n {
                let name = names::downsample(i);
                let d = self.buf(ctx, &name, &[b, h.shape[1], h.shape[2].div_ceil(2)])?;
                let (w, bias) = (
                    self.p(&format!("{name}.weight"))?,
                    self.p(&format!("{name}.bias"))?,
                );
                conv1d::forward(ctx, batch, &h, &w, Some(&bias), &d, conv1d::Geom::new(2, 1))?;
                h = d;
            }
        }
        h = self.res_fwd(ctx, batch, &cfg.mid_res(0), (&h, row0), None)?;
        let cat0 = match cat_for(0) {
            Some(name) => Some(self.saved(&name)?),
            None => None,
        };
        h = self.res_fwd(
            ctx,
            batch,
            &cfg.mid_res(1),
            (&h, row0),
            cat0.as_ref().map(|t| (t, 0)),
        )?;
        for j in 0..n - 1 {
            let (ci, co) = cfg.up_channels(j);
            let l = h.shape[2];
            let cat = self.saved(&names::up_cat(j))?;
            cat.expect_shape(&[b, 2 * co, l])?;
            if j > 0 {
                embed::copy_channels(ctx, batch, (&h, 0), (&cat, 0), co, None, false)?;
            }
            h = self.res_fwd(ctx, batch, &cfg.up_res(j, 0), (&cat, row0), None)?;
            h = self.res_fwd(ctx, batch, &cfg.up_res(j, 1), (&h, row0), None)?;
            let name = names::upsample(j);
            let u = self.buf(ctx, &name, &[b, ci, 2 * l])?;
            let (w, bias) = (
                self.p(&format!("{name}.weight"))?,
                self.p(&format!("{name}.bias"))?,
            );
            conv_transpose1d::forward(
                ctx,
                batch,
                &h,
                &w,
                Some(&bias),
                &u,
                conv1d::Geom::new(2, 1),
            )?;
            h = u;
        }
        let fb = names::final_block();
        let post = Epilogue::default();
        let fb = self.block_fwd(ctx, batch, &fb, (&h, post), (dim, &fb.out()))?;
        // the 1x1 output conv and the transpose back to [B, H, obs] as one product:
        // y[b][h][o] = sum_c fb[b, c, h] w[o, c] + bias[o]
        let (w, bias) = (self.p("final.out.weight")?, self.p("final.out.bias")?);
        let (hz, obs) = (cfg.horizon, cfg.obs_dim);
        let y = self.buf(ctx, "out", &[b, hz, obs])?;
        let g = linear::Gemm {
            a: linear::Operand::new(&fb, dim * hz, 1, hz),
            b: linear::Operand::new(&w, 0, 1, dim),
            c: linear::Operand::new(&y, hz * obs, obs, 1),
            bias: Some((&bias, 0)),
            batch: b,
            rows: hz,
            cols: obs,
            depth: dim,
            accumulate: false,
            act: None,
        };
        linear::gemm(ctx, batch, &g)?;
        Ok(y)
    }
}
