//! Single-op fixtures (`kind = op`): every case's output and gradients against its float64
//! values (the ensemble's linear, softmax / CE and Adam cases are in ops_mlp.rs). Gradient
//! tolerances use a floor of GRAD_FLOOR x the case's largest float64 gradient; GroupNorm's
//! degenerate cases (zero variance) are compared in absolute terms, as the fixtures' README
//! advises.

use super::ops_mlp;
use super::{FORWARD_TOL, GRAD_FLOOR, GRAD_TOL, Report, Row, row};
use crate::gpu::{GpuContext, Tensor};
use crate::nn::ops::{conv_transpose1d, conv1d, embed, group_norm, loss, mish};
use crate::util::safetensors::StFile;
use anyhow::{Result, bail};

/// The ops this module checks (the `op` metadata values).
pub const OPS: &[&str] = &[
    "conv1d_k5",
    "conv1d_k3s2",
    "conv1d_k1",
    "convtranspose1d_k4s2p1",
    "group_norm",
    "mish",
    "sinusoidal_embedding",
    "weighted_mse",
    "linear",
    "softmax_cross_entropy",
    "adam",
];

/// One case of an op fixture: its keys are `<name>.<tensor>`.
pub(super) struct Case<'a> {
    pub ctx: &'a GpuContext,
    pub f: &'a StFile,
    pub name: String,
}

impl Case<'_> {
    pub fn key(&self, s: &str) -> String {
        format!("{}.{s}", self.name)
    }

    pub fn input(&self, s: &str) -> Result<Tensor> {
        let l = self.f.f32(&self.key(s))?;
        self.ctx.upload_f32(&self.key(s), &l.shape, &l.data)
    }

    /// An output tensor filled with NaN, so an element the kernel misses fails the check.
    pub fn out(&self, s: &str, like: &[usize]) -> Result<Tensor> {
        let n: usize = like.iter().product();
        self.ctx.upload_f32(&self.key(s), like, &vec![f32::NAN; n])
    }

    /// Rows for (tensor, fixture key) pairs: the first is the forward output, the rest
    /// gradients; `absolute` compares gradients in absolute terms.
    pub fn rows(&self, outs: &[(&Tensor, &str)], absolute: bool) -> Result<Vec<Row>> {
        let want: Vec<Vec<f64>> = outs
            .iter()
            .map(|(_, k)| Ok(self.f.f64(&self.key(k))?.data))
            .collect::<Result<_>>()?;
        let largest = want[1..]
            .iter()
            .flatten()
            .fold(0.0f64, |m, v| m.max(v.abs()));
        let floor = if absolute { 1.0 } else { GRAD_FLOOR * largest };
        let mut rows = Vec::new();
        for (i, ((t, k), w)) in outs.iter().zip(&want).enumerate() {
            let got = self.ctx.read_f32(t)?;
            let (fl, tol) = if i == 0 {
                (0.0, FORWARD_TOL)
            } else {
                (floor, GRAD_TOL)
            };
            rows.push(row(&self.key(k), &got, w, fl, tol)?);
        }
        Ok(rows)
    }
}

/// Case names: the `cases` metadata, else every `<case>.gy` / `<case>.y` prefix.
pub(super) fn case_names(f: &StFile) -> Vec<String> {
    if let Ok(serde_json::Value::Object(m)) = f.meta_json("cases") {
        return m.keys().cloned().collect();
    }
    let mut v: Vec<String> = f
        .names()
        .iter()
        .filter(|n| !n.contains(".f64."))
        .filter_map(|n| n.strip_suffix(".gy").or_else(|| n.strip_suffix(".y")))
        .map(str::to_string)
        .collect();
    v.sort();
    v.dedup();
    v
}

fn conv_case(c: &Case, transposed: bool, (k, s, p): (usize, usize, usize)) -> Result<Vec<Row>> {
    let (ctx, x, w, b, gy) = (
        c.ctx,
        c.input("x")?,
        c.input("w")?,
        c.input("b")?,
        c.input("gy")?,
    );
    if w.shape.len() != 3 || w.shape[2] != k {
        bail!(
            "{}: weight {:?} does not have kernel {k}",
            c.key("w"),
            w.shape
        );
    }
    let y = c.out("y", &gy.shape)?;
    let (gx, gw, gb) = (
        c.out("grad.x", &x.shape)?,
        c.out("grad.w", &w.shape)?,
        c.out("grad.b", &b.shape)?,
    );
    let mut bt = ctx.batch(&c.name);
    if transposed {
        conv_transpose1d::forward(ctx, &mut bt, &x, &w, Some(&b), &y, conv1d::Geom::new(s, p))?;
        conv_transpose1d::input_grad(ctx, &mut bt, &gy, &w, &gx, conv1d::Geom::new(s, p), false)?;
        conv_transpose1d::weight_grad(ctx, &mut bt, &gy, &x, &gw, conv1d::Geom::new(s, p), false)?;
    } else {
        conv1d::forward(ctx, &mut bt, &x, &w, Some(&b), &y, conv1d::Geom::new(s, p))?;
        conv1d::input_grad(ctx, &mut bt, &gy, &w, &gx, conv1d::Geom::new(s, p), false)?;
        conv1d::weight_grad(ctx, &mut bt, &gy, &x, &gw, conv1d::Geom::new(s, p), false)?;
    }
    conv1d::bias_grad(ctx, &mut bt, &gy, &gb, false)?;
    bt.run()?;
    c.rows(
        &[
            (&y, "f64.y"),
            (&gx, "f64.grad.x"),
            (&gw, "f64.grad.w"),
            (&gb, "f64.grad.b"),
        ],
        false,
    )
}

fn group_norm_case(c: &Case) -> Result<Vec<Row>> {
    let ctx = c.ctx;
    let (x, gamma, beta, gy) = (
        c.input("x")?,
        c.input("gamma")?,
        c.input("beta")?,
        c.input("gy")?,
    );
    let groups = group_norm_groups(c)?;
    let y = c.out("y", &x.shape)?;
    let stats = c.out("stats", &group_norm::stats_shape(x.shape[0], groups))?;
    let (gx, gg, gb) = (
        c.out("grad.x", &x.shape)?,
        c.out("grad.gamma", &gamma.shape)?,
        c.out("grad.beta", &beta.shape)?,
    );
    let mut bt = ctx.batch(&c.name);
    let norm = group_norm::Norm {
        x: &x,
        gamma: &gamma,
        beta: &beta,
        groups,
        y: &y,
        stats: &stats,
        variant: None,
    };
    group_norm::forward(ctx, &mut bt, &norm)?;
    let grads = group_norm::NormGrad {
        x: &x,
        gamma: &gamma,
        stats: &stats,
        groups,
        gy: &gy,
        gx: &gx,
        affine: group_norm::Affine {
            ggamma: &gg,
            gbeta: &gb,
            accumulate: false,
        },
        variant: None,
    };
    group_norm::backward(ctx, &mut bt, &grads)?;
    bt.run()?;
    // one element per group, or constant groups: the exact output is beta, gradients ~0
    let degenerate = x.shape.get(2) == Some(&1) || c.name.ends_with("const");
    c.rows(
        &[
            (&y, "f64.y"),
            (&gx, "f64.grad.x"),
            (&gg, "f64.grad.gamma"),
            (&gb, "f64.grad.beta"),
        ],
        degenerate,
    )
}

fn group_norm_groups(c: &Case) -> Result<usize> {
    let cases = c.f.meta_json("cases")?;
    match cases[&c.name]["groups"].as_u64() {
        Some(g) => Ok(g as usize),
        None => bail!(
            "{}: case `{}` has no `groups` in its metadata",
            c.f.path.display(),
            c.name
        ),
    }
}

fn mish_case(c: &Case) -> Result<Vec<Row>> {
    let (x, gy) = (c.input("x")?, c.input("gy")?);
    let (y, gx) = (c.out("y", &x.shape)?, c.out("grad.x", &x.shape)?);
    let mut bt = c.ctx.batch(&c.name);
    mish::forward(c.ctx, &mut bt, &x, &y)?;
    mish::backward(c.ctx, &mut bt, &x, &gy, &gx)?;
    bt.run()?;
    c.rows(&[(&y, "f64.y"), (&gx, "f64.grad.x")], false)
}

fn mse_case(c: &Case) -> Result<Vec<Row>> {
    let (pred, target, w) = (c.input("pred")?, c.input("target")?, c.input("weights")?);
    let gscale = c.f.f32(&c.key("gy"))?.data.first().copied().unwrap_or(1.0);
    let (l, g) = (c.out("y", &[1])?, c.out("grad.pred", &pred.shape)?);
    let mut bt = c.ctx.batch(&c.name);
    loss::mse_forward(c.ctx, &mut bt, &pred, &target, &w, &l)?;
    loss::mse_grad(c.ctx, &mut bt, &pred, &target, &w, gscale, &g)?;
    bt.run()?;
    c.rows(&[(&l, "f64.y"), (&g, "f64.grad.pred")], false)
}

/// Every `dim{D}` of the sinusoidal fixture (no gradients).
fn sinusoidal_rows(ctx: &GpuContext, f: &StFile) -> Result<Vec<Row>> {
    let t: Vec<u32> = f.i64("t")?.data.iter().map(|&v| v as u32).collect();
    let steps = ctx.upload_u32("t", &[t.len()], &t)?;
    let mut rows = Vec::new();
    for case in case_names(f) {
        let want = f.f64(&format!("{case}.f64.y"))?;
        let dim = *want.shape.last().unwrap_or(&0);
        let n = embed::TIME_STEPS_MAX;
        let table = embed::sinusoidal_table(dim, n)?;
        let table = ctx.upload_f32("table", &[n, dim], &table)?;
        let out = ctx.upload_f32(&case, &want.shape, &vec![f32::NAN; want.data.len()])?;
        let mut bt = ctx.batch(&case);
        embed::sinusoidal(ctx, &mut bt, &steps, &table, &out)?;
        bt.run()?;
        rows.push(row(
            &format!("{case}.y"),
            &ctx.read_f32(&out)?,
            &want.data,
            0.0,
            FORWARD_TOL,
        )?);
    }
    Ok(rows)
}

/// Checks an op fixture whose `op` is in [`OPS`].
pub fn verify_op_fixture(ctx: &GpuContext, f: &StFile) -> Result<Report> {
    let op = f.meta("op")?;
    let num = |k: &str| -> Result<usize> {
        f.meta(k)?
            .parse()
            .map_err(|e| anyhow::anyhow!("{}: metadata `{k}`: {e}", f.path.display()))
    };
    let mut rows = Vec::new();
    if op == "sinusoidal_embedding" {
        rows = sinusoidal_rows(ctx, f)?;
    } else if op == "adam" {
        rows = ops_mlp::adam_rows(ctx, f)?;
    } else if op == "softmax_cross_entropy" {
        rows = ops_mlp::softmax_ce_rows(ctx, f)?;
    } else {
        for name in case_names(f) {
            let c = Case { ctx, f, name };
            rows.extend(match op {
                "conv1d_k5" | "conv1d_k3s2" | "conv1d_k1" | "convtranspose1d_k4s2p1" => {
                    let geom = (num("kernel")?, num("stride")?, num("padding")?);
                    conv_case(&c, op.starts_with("convtranspose"), geom)?
                }
                "group_norm" => group_norm_case(&c)?,
                "mish" => mish_case(&c)?,
                "weighted_mse" => mse_case(&c)?,
                "linear" => ops_mlp::linear_case(&c)?,
                other => bail!(
                    "{}: op `{other}` is not checked here (known: {})",
                    f.path.display(),
                    OPS.join(", ")
                ),
            });
        }
    }
    if rows.is_empty() {
        bail!("{}: no cases found", f.path.display());
    }
    Ok(Report {
        rows,
        f64_param_grads: true,
    })
}
