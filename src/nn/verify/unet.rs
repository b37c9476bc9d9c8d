//! Runs a U-Net fixture (`unet_*.safetensors`, kernels-test/fixtures/README.md) through forward
//! and backward on the current adapter and measures every output and gradient against the
//! fixture's float64 values.

use super::{FORWARD_TOL, GRAD_FLOOR, GRAD_TOL, Report, row};
use crate::gpu::GpuContext;
use crate::nn::unet::{Inputs, TemporalUnet};
use crate::util::safetensors::StFile;
use anyhow::{Result, bail};
use std::path::Path;

/// The fixture's float64 parameter gradients: grad.param (f32) plus the companion's
/// f64delta corrections, or the f32 values alone when the companion is missing (`None` flag).
fn f64_param_grads(f: &StFile, names: &[String]) -> Result<(Vec<Vec<f64>>, bool)> {
    let companion = f
        .path
        .with_extension("")
        .with_extension("f64grad.safetensors");
    let delta = if companion.exists() {
        Some(StFile::open(&companion)?)
    } else {
        None
    };
    let mut out = Vec::new();
    for n in names {
        let mut g: Vec<f64> = f
            .f32(&format!("grad.param.{n}"))?
            .data
            .iter()
            .map(|&v| v as f64)
            .collect();
        if let Some(d) = &delta {
            let dd = d.f32(&format!("f64delta.grad.param.{n}"))?.data;
            if dd.len() != g.len() {
                bail!(
                    "{}: `f64delta.grad.param.{n}` has {} values, expected {}",
                    d.path.display(),
                    dd.len(),
                    g.len()
                );
            }
            g.iter_mut().zip(dd).for_each(|(a, b)| *a += b as f64);
        }
        out.push(g);
    }
    Ok((out, delta.is_some()))
}

/// Forward, activations, input and parameter gradients of a `temporal_unet` fixture.
pub fn verify_fixture(ctx: &GpuContext, path: &Path) -> Result<Report> {
    let f = StFile::open(path)?;
    if f.meta("kind")? != "temporal_unet" {
        bail!(
            "{}: not a U-Net fixture (kind `{}`)",
            path.display(),
            f.meta("kind")?
        );
    }
    let mut net = TemporalUnet::from_st(ctx, &f)?;
    let names: Vec<String> = net.params.names.clone();
    let listed: Vec<String> = serde_json::from_str(f.meta("param_names")?)?;
    if listed != names {
        bail!(
            "{}: `param_names` differ from the configured architecture's parameters",
            path.display()
        );
    }
    let up = |key: &str| -> Result<crate::gpu::Tensor> {
        let l = f.f32(key)?;
        ctx.upload_f32(key, &l.shape, &l.data)
    };
    let x = up("input.x")?;
    let g = up("input.g")?;
    let steps: Vec<u32> = f.i64("input.t")?.data.iter().map(|&t| t as u32).collect();
    let t = ctx.upload_u32("input.t", &[steps.len()], &steps)?;
    let cond = net.cfg.returns_condition;
    let (returns, mask) = if cond {
        (Some(up("input.returns")?), Some(up("input.mask")?))
    } else {
        (None, None)
    };
    let inp = Inputs {
        x: &x,
        t: &t,
        returns: returns.as_ref(),
        mask: mask.as_ref(),
    };
    let mut batch = ctx.batch("unet check");
    let y = net.record_forward(ctx, &mut batch, &inp)?;
    let gin = net.record_backward(ctx, &mut batch, &g)?;
    batch.run()?;
    let mut rows = Vec::new();
    let mut fwd = |name: &str, got: &[f32], key: &str| -> Result<()> {
        rows.push(row(name, got, &f.f64(key)?.data, 0.0, FORWARD_TOL)?);
        Ok(())
    };
    fwd("output.y", &ctx.read_f32(&y)?, "f64.output.y")?;
    let acts: Vec<String> = f
        .names()
        .into_iter()
        .filter_map(|n| n.strip_prefix("f64.act.").map(str::to_string))
        .collect();
    for a in &acts {
        if a == "remb" || a == "out" {
            continue; // remb is a slice of emb; out is output.y
        }
        fwd(
            &format!("act.{a}"),
            &ctx.read_f32(&net.activation(a)?)?,
            &format!("f64.act.{a}"),
        )?;
    }
    let (pg, exact) = f64_param_grads(&f, &names)?;
    let largest = pg.iter().flatten().fold(0.0f64, |m, v| m.max(v.abs()));
    let floor = GRAD_FLOOR * largest;
    rows.push(row(
        "grad.x",
        &ctx.read_f32(&gin.x)?,
        &f.f64("f64.grad.x")?.data,
        0.0,
        GRAD_TOL,
    )?);
    if let Some(gr) = &gin.returns {
        rows.push(row(
            "grad.returns",
            &ctx.read_f32(gr)?,
            &f.f64("f64.grad.returns")?.data,
            floor,
            GRAD_TOL,
        )?);
    }
    for ((n, t), want) in names.iter().zip(&net.grads.tensors).zip(&pg) {
        rows.push(row(
            &format!("grad.param.{n}"),
            &ctx.read_f32(t)?,
            want,
            floor,
            GRAD_TOL,
        )?);
    }
    if cond {
        // without a mask (all conditioned) and with every row unconditional
        let b = steps.len();
        let zeros = ctx.upload_f32("mask0", &[b], &vec![0.0; b])?;
        for (label, m) in [("output.y_cond", None), ("output.y_uncond", Some(&zeros))] {
            let inp = Inputs { mask: m, ..inp };
            let mut batch = ctx.batch(label);
            let y = net.record_forward(ctx, &mut batch, &inp)?;
            batch.run()?;
            let got = ctx.read_f32(&y)?;
            rows.push(row(
                label,
                &got,
                &f.f64(&format!("f64.{label}"))?.data,
                0.0,
                FORWARD_TOL,
            )?);
        }
    }
    Ok(Report {
        rows,
        f64_param_grads: exact,
    })
}
