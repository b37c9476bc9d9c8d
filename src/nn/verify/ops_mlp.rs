//! The op fixtures behind the action ensemble and the optimiser: `linear` (forward and every
//! gradient), `softmax_cross_entropy` (softmax and its backward, per-row, mean and masked CE
//! with their logit gradients) and `adam` (three steps from zero moments).

use super::ops::{Case, case_names};
use super::{FORWARD_TOL, GRAD_TOL, Row, expect_len, meta_num, row};
use crate::gpu::{GpuContext, Tensor};
use crate::nn::ops::optim::{self, Adam, Moments};
use crate::nn::ops::{linear, softmax_ce};
use crate::util::safetensors::StFile;
use anyhow::{Context, Result, bail};

/// `y = x W^T + b` and its input, weight and bias gradients for the cotangent `gy`.
pub(super) fn linear_case(c: &Case) -> Result<Vec<Row>> {
    let (x, w, b, gy) = (
        c.input("input")?,
        c.input("weight")?,
        c.input("bias")?,
        c.input("gy")?,
    );
    let y = c.out("y", &gy.shape)?;
    let (gx, gw, gb) = (
        c.out("grad.input", &x.shape)?,
        c.out("grad.weight", &w.shape)?,
        c.out("grad.bias", &b.shape)?,
    );
    let grads = linear::Grads {
        dx: Some(&gx),
        dw: Some(&gw),
        db: Some(&gb),
        accumulate: false,
    };
    let mut bt = c.ctx.batch(&c.name);
    linear::forward(c.ctx, &mut bt, &x, &w, Some(&b), &y)?;
    linear::backward(c.ctx, &mut bt, &x, &w, &gy, &grads)?;
    bt.run()?;
    c.rows(
        &[
            (&y, "f64.y"),
            (&gx, "f64.grad.input"),
            (&gw, "f64.grad.weight"),
            (&gb, "f64.grad.bias"),
        ],
        false,
    )
}

/// An I64 label tensor as the U32 tensor the kernels take; negative labels are an error.
pub(super) fn labels(ctx: &GpuContext, f: &StFile, key: &str) -> Result<Tensor> {
    let l = f.i64(key)?;
    let v = l
        .data
        .iter()
        .map(|&v| u32::try_from(v))
        .collect::<Result<Vec<u32>, _>>()
        .with_context(|| format!("{}: `{key}` holds a negative label", f.path.display()))?;
    ctx.upload_u32(key, &l.shape, &v)
}

/// The cases of the softmax / cross-entropy fixture. `rows` differentiates sum(gy * ce), so
/// its per-row weights are gy with norm 1; `mean` and `masked` are weighted means (weights 1,
/// or the mask) whose gradient is scaled by the scalar gy.
pub(super) fn softmax_ce_rows(ctx: &GpuContext, f: &StFile) -> Result<Vec<Row>> {
    let mut rows = Vec::new();
    for name in case_names(f) {
        let c = Case { ctx, f, name };
        let logits = c.input("logits")?;
        let gy = c.input("gy")?;
        let dl = c.out("grad.logits", &logits.shape)?;
        let mut bt = ctx.batch(&c.name);
        if c.name == "softmax" {
            let y = c.out("y", &logits.shape)?;
            softmax_ce::softmax(ctx, &mut bt, &logits, &y)?;
            softmax_ce::softmax_backward(ctx, &mut bt, &y, &gy, &dl)?;
            bt.run()?;
            rows.extend(c.rows(&[(&y, "f64.y"), (&dl, "f64.grad.logits")], false)?);
            continue;
        }
        let lab = labels(ctx, f, &c.key("labels"))?;
        let n = lab.numel();
        let ce = c.out("ce", &[n])?;
        let loss = c.out("y", &[1])?;
        let norm = c.out("norm", &[1])?;
        let (weights, gloss, y) = match c.name.as_str() {
            "rows" => {
                ctx.write_f32(&norm, &[1.0])?;
                (gy.clone(), ctx.upload_f32("gloss", &[1], &[1.0])?, &ce)
            }
            "mean" | "masked" => {
                let w = if c.name == "mean" {
                    ctx.upload_f32("ones", &[n], &vec![1.0; n])?
                } else {
                    c.input("mask")?
                };
                softmax_ce::mask_norm(ctx, &mut bt, &w, &norm)?;
                (w, gy.clone(), &loss)
            }
            other => bail!(
                "{}: softmax_cross_entropy case `{other}` is not one of softmax, rows, mean, masked",
                f.path.display()
            ),
        };
        let t = softmax_ce::Targets {
            labels: &lab,
            weights: &weights,
            norm: &norm,
        };
        softmax_ce::ce_loss(ctx, &mut bt, &logits, t, &ce, &loss)?;
        softmax_ce::ce_backward(ctx, &mut bt, &logits, t, &gloss, &dl)?;
        bt.run()?;
        rows.extend(c.rows(&[(y, "f64.y"), (&dl, "f64.grad.logits")], false)?);
    }
    Ok(rows)
}

/// Adam from `p0` with zero moments over the steps in `grads` [S, n]; after each step the
/// parameters and both moments against `f64.*[s]`, and the update p - p0 on its own: the
/// parameters alone would hide a wrong update of 2e-4 under their own magnitude. The update is
/// a difference of rounded parameters, so it gets the gradient tolerance.
pub(super) fn adam_rows(ctx: &GpuContext, f: &StFile) -> Result<Vec<Row>> {
    let betas: Vec<f64> = serde_json::from_value(f.meta_json("betas")?)
        .with_context(|| format!("{}: metadata `betas`", f.path.display()))?;
    let &[beta1, beta2] = &betas[..] else {
        bail!(
            "{}: metadata `betas` must hold two numbers",
            f.path.display()
        );
    };
    let opt = Adam {
        lr: meta_num(f, "lr")?,
        beta1,
        beta2,
        eps: meta_num(f, "eps")?,
    };
    let p0 = f.f32("p0")?.data;
    let grads = f.f32("grads")?;
    let n = p0.len();
    if n == 0 || grads.shape.len() != 2 || grads.shape[1] != n {
        bail!(
            "{}: `grads` {:?} is not [steps, {n}] for `p0` [{n}]",
            f.path.display(),
            grads.shape
        );
    }
    let want = |k: &str| -> Result<Vec<f64>> {
        let v = f.f64(&format!("f64.{k}"))?.data;
        expect_len(f, &format!("f64.{k}"), v.len(), grads.data.len())?;
        Ok(v)
    };
    let (wp, wm, wv) = (want("params")?, want("exp_avg")?, want("exp_avg_sq")?);
    let p = ctx.upload_f32("adam.param", &[n], &p0)?;
    let g = ctx.upload_f32("adam.grad", &[n], &vec![f32::NAN; n])?;
    let mom = Moments::zeros(ctx, &p)?;
    let mut rows = Vec::new();
    for (s, gs) in grads.data.chunks(n).enumerate() {
        ctx.write_f32(&g, gs)?;
        let mut bt = ctx.batch("adam check");
        optim::adam(ctx, &mut bt, &opt, s as u64 + 1, &p, &g, &mom)?;
        bt.run()?;
        let at = |v: &[f64]| v[s * n..(s + 1) * n].to_vec();
        let got = ctx.read_f32(&p)?;
        let moved: Vec<f32> = got.iter().zip(&p0).map(|(a, b)| a - b).collect();
        let want_moved: Vec<f64> = at(&wp)
            .iter()
            .zip(&p0)
            .map(|(a, &b)| a - b as f64)
            .collect();
        let step = s + 1;
        rows.push(row(
            &format!("step{step}.params"),
            &got,
            &at(&wp),
            0.0,
            FORWARD_TOL,
        )?);
        rows.push(row(
            &format!("step{step}.update"),
            &moved,
            &want_moved,
            0.0,
            GRAD_TOL,
        )?);
        for (name, t, w) in [("exp_avg", &mom.m, &wm), ("exp_avg_sq", &mom.v, &wv)] {
            let label = format!("step{step}.{name}");
            rows.push(row(&label, &ctx.read_f32(t)?, &at(w), 0.0, FORWARD_TOL)?);
        }
    }
    Ok(rows)
}
