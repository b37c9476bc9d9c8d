//! The action-ensemble fixture (`kind = action_ensemble`, invdyn.safetensors): every member's
//! logits and probabilities, the ensemble's mean, action, entropy and its aleatoric /
//! epistemic split, the per-member masked CE and every parameter gradient of their sum.

use super::ops_mlp::labels;
use super::{FORWARD_TOL, GRAD_FLOOR, GRAD_TOL, Report, row};
use crate::gpu::GpuContext;
use crate::nn::mlp_ensemble::{MlpEnsemble, pair_rows};
use crate::util::safetensors::StFile;
use anyhow::{Result, bail};

pub fn verify_fixture(ctx: &GpuContext, f: &StFile) -> Result<Report> {
    if !f.contains("input.s") {
        bail!(
            "{}: an action-ensemble file without `input.s`: a checkpoint, not a fixture",
            f.path.display()
        );
    }
    let mut ens = MlpEnsemble::load(ctx, &f.path)?;
    let obs = ens.shape.obs;
    let (s, sn) = (f.f32("input.s")?, f.f32("input.s_next")?);
    let n = s.data.len() / obs;
    if s.shape != [n, obs] || sn.shape != s.shape {
        bail!(
            "{}: `input.s` {:?} / `input.s_next` {:?} are not [N, {obs}]",
            f.path.display(),
            s.shape,
            sn.shape
        );
    }
    let x = ctx.upload_f32(
        "input.pairs",
        &[n, 2 * obs],
        &pair_rows(&s.data, &sn.data, obs)?,
    )?;
    let lab = labels(ctx, f, "input.labels")?;
    let mask = f.f32_shaped("input.mask", &[n])?;
    let mask = ctx.upload_f32("input.mask", &[n], &mask)?;
    for g in &ens.grads {
        ctx.write_f32(g, &vec![f32::NAN; g.numel()])?;
    }
    let ev = ens.evaluate(ctx, &x)?;
    let mut bt = ctx.batch("invdyn check");
    ens.record_forward(ctx, &mut bt, &x)?;
    ens.record_backward(ctx, &mut bt, &x, &lab, &mask)?;
    bt.run()?;
    let mut rows = Vec::new();
    for (name, got) in [
        ("logits", &ev.logits),
        ("probs", &ev.probs),
        ("p_mean", &ev.p_mean),
        ("entropy", &ev.entropy),
        ("aleatoric", &ev.aleatoric),
        ("epistemic", &ev.epistemic),
        ("loss", &ens.read_loss(ctx)?),
    ] {
        let want = f.f64(&format!("f64.output.{name}"))?.data;
        rows.push(row(
            &format!("output.{name}"),
            got,
            &want,
            0.0,
            FORWARD_TOL,
        )?);
    }
    // The argmax is an integer: one differing row fails by a relative 1/4 or more.
    let action: Vec<f32> = ev.action.iter().map(|&a| a as f32).collect();
    let want: Vec<f64> = f
        .i64("f64.output.action")?
        .data
        .iter()
        .map(|&a| a as f64)
        .collect();
    rows.push(row("output.action", &action, &want, 0.0, FORWARD_TOL)?);
    let names: Vec<String> = ens.shape.params().into_iter().map(|(n, _)| n).collect();
    let want = names
        .iter()
        .map(|n| Ok(f.f64(&format!("f64.grad.param.{n}"))?.data))
        .collect::<Result<Vec<_>>>()?;
    let floor = GRAD_FLOOR * want.iter().flatten().fold(0.0f64, |m, v| m.max(v.abs()));
    for ((name, g), w) in names.iter().zip(&ens.grads).zip(&want) {
        let got = ctx.read_f32(g)?;
        rows.push(row(
            &format!("grad.param.{name}"),
            &got,
            w,
            floor,
            GRAD_TOL,
        )?);
    }
    Ok(Report {
        rows,
        f64_param_grads: true,
    })
}
