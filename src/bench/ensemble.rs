//! The action ensemble: 5 MLPs (2 obs -> 256 -> 256 -> 5) on 4096 state pairs, with the gate's
//! statistics (mean probabilities, entropy, aleatoric and epistemic parts, argmax). adaplan's
//! repetition is `MlpEnsemble::predict` (one submission, one packed readback), PyTorch's the
//! same maths as batched matmuls. Both load the same checkpoint and inputs.

use super::ab;
use super::plan::Plan;
use super::py::{self, PyWorker};
use super::report::Row;
use super::{flops, unet::compare};
use crate::gpu::GpuContext;
use crate::nn::mlp_ensemble::{MlpEnsemble, Shape};
use crate::util::safetensors;
use anyhow::Result;
use serde_json::json;
use std::collections::HashMap;
use std::path::Path;

pub fn rows(
    ctx: &GpuContext,
    plan: &Plan,
    py: Option<&mut PyWorker>,
    work: &Path,
    seed: u64,
) -> Result<Vec<Row>> {
    let [members, n, obs, hidden, classes] = plan.ensemble;
    let name = format!("ensemble {members} x {n} pairs");
    let shape = Shape {
        members,
        obs,
        hidden,
        classes,
    };
    let mut ens = MlpEnsemble::new(ctx, shape, seed)?;
    let weights = work.join("ensemble.safetensors");
    ens.save(ctx, &weights)?;
    let xs = crate::bench::unet::uniform(n * 2 * obs, seed ^ 0xe5, 1.0);
    let inputs = work.join("ensemble_inputs.safetensors");
    safetensors::write(
        &inputs,
        &[safetensors::Out::F32("x", vec![n, 2 * obs], &xs)],
        HashMap::new(),
    )?;
    let x = ctx.upload_f32("bench.pairs", &[n, 2 * obs], &xs)?;
    let ours = ens.evaluate(ctx, &x)?;
    let out = work.join("ensemble_py.safetensors");
    let req = json!({"case": "ensemble", "weights": weights, "inputs": inputs, "output": out});
    let mut theirs = py::setup(py, &name, req);
    let check = match theirs.worker {
        Some(_) => Some(compare("p_mean", &ours.p_mean, &out)?),
        None => theirs.failed.take(),
    };
    let mut a = || Ok(ab::seconds(|| ens.predict(ctx, &x))?.0);
    let times = py::time_against(&mut a, theirs.worker, plan, &name)?;
    Ok(vec![Row::calls(
        "ensemble",
        format!("{members} action MLPs (hidden {hidden}), {n} state pairs"),
        flops::ensemble(members, n, obs, hidden, classes),
        times,
        check,
    )])
}
