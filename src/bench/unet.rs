//! U-Net cases: forward at several batches, one training step (forward, weighted-MSE loss,
//! backward, Adam) and the full K-step CFG sampling call, adaplan's WGSL on the adapter in use
//! beside eager PyTorch (bench/torch_unet.py) on the same checkpoint and inputs.

use super::ab;
use super::flops;
use super::plan::Plan;
use super::py::{self, PyWorker};
use super::report::Row;
use super::unet_lanes::{self, Pair, PairTrainer};
use crate::diffusion::denoiser::UnetDenoiser;
use crate::diffusion::sample::{Part, SamplerKind, SamplerSpec, sample, sample_split};
use crate::diffusion::schedule::Schedule;
use crate::gpu::{DType, GpuContext, Tensor};
use crate::nn::ops::loss;
use crate::nn::ops::optim::Adam;
use crate::nn::unet::{Inputs, TemporalUnet, UnetConfig};
use crate::util::safetensors::{self, StFile};
use anyhow::{Result, bail};
use rand::RngExt;
use serde_json::json;
use std::collections::HashMap;
use std::path::Path;

/// `n` values uniform in [-scale, scale) from their own seeded stream.
pub fn uniform(n: usize, seed: u64, scale: f32) -> Vec<f32> {
    let mut rng = rand_pcg::Pcg64::new(seed as u128, 0xbe4c);
    (0..n).map(|_| rng.random_range(-scale..scale)).collect()
}

/// Parameter values shaped like PyTorch's defaults: GroupNorm weight 1 / bias 0, everything
/// else uniform in +-1/sqrt(fan_in).
pub fn init_values(cfg: &UnetConfig, seed: u64) -> Vec<Vec<f32>> {
    let specs = cfg.param_shapes();
    let fan_in = |name: &str| {
        let w = name.replace(".bias", ".weight");
        specs
            .iter()
            .find(|(n, _)| *n == w)
            .map_or(1, |(_, s)| s[1..].iter().product::<usize>().max(1))
    };
    specs
        .iter()
        .enumerate()
        .map(|(i, (name, shape))| {
            let n = shape.iter().product();
            match name {
                n_ if n_.contains(".norm.") && n_.ends_with(".weight") => vec![1.0; n],
                n_ if n_.contains(".norm.") => vec![0.0; n],
                _ => uniform(n, seed + i as u64, 1.0 / (fan_in(name) as f32).sqrt()),
            }
        })
        .collect()
}

/// "max |diff| ..., rel ..." between our values and tensor `name` of a file the Python side
/// wrote.
pub fn compare(name: &str, ours: &[f32], path: &Path) -> Result<String> {
    let theirs = StFile::open(path)?.f32(name)?;
    if theirs.data.len() != ours.len() {
        bail!(
            "{}: `{name}` has {} values, adaplan's {}",
            path.display(),
            theirs.data.len(),
            ours.len()
        );
    }
    let diff = ours
        .iter()
        .zip(&theirs.data)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    let scale = theirs.data.iter().map(|v| v.abs()).fold(0.0f32, f32::max);
    let rel = diff / scale.max(1e-12);
    // float32 on both sides with different summation orders: ~1e-6 relative is expected
    let verdict = if rel <= 1e-4 { "agree" } else { "DIFFER" };
    Ok(format!(
        "{name}: max abs diff {diff:.1e} (rel {rel:.1e}), {verdict}"
    ))
}

/// Host inputs of one batch, also written for the Python side.
pub(super) struct HostInputs {
    x: Vec<f32>,
    t: Vec<u32>,
    returns: Vec<f32>,
    mask: Vec<f32>,
    target: Vec<f32>,
}

impl HostInputs {
    fn new(cfg: &UnetConfig, b: usize, k: usize, seed: u64) -> HostInputs {
        let n = b * cfg.horizon * cfg.obs_dim;
        let u = uniform(4 * b, seed ^ 0x7, 1.0);
        HostInputs {
            x: uniform(n, seed, 1.0),
            t: u[..b]
                .iter()
                .map(|v| ((v + 1.0) * 0.5 * k as f32) as u32 % k as u32)
                .collect(),
            returns: u[b..2 * b].iter().map(|v| 0.5 + 0.5 * v).collect(),
            // keep the return embedding with p 0.75, as CFG training does
            mask: u[2 * b..3 * b]
                .iter()
                .map(|v| if *v < 0.5 { 1.0 } else { 0.0 })
                .collect(),
            target: uniform(n, seed ^ 0x11, 1.7),
        }
    }

    pub(super) fn batch(&self) -> usize {
        self.t.len()
    }

    /// Rows `r` of the batch.
    pub(super) fn rows(&self, r: std::ops::Range<usize>) -> HostInputs {
        let v = self.x.len() / self.t.len().max(1);
        HostInputs {
            x: self.x[r.start * v..r.end * v].to_vec(),
            t: self.t[r.clone()].to_vec(),
            returns: self.returns[r.clone()].to_vec(),
            mask: self.mask[r.clone()].to_vec(),
            target: self.target[r.start * v..r.end * v].to_vec(),
        }
    }

    fn write(&self, cfg: &UnetConfig, path: &Path) -> Result<()> {
        let b = self.t.len();
        let t: Vec<f32> = self.t.iter().map(|&v| v as f32).collect();
        let xs = vec![b, cfg.horizon, cfg.obs_dim];
        let mut outs = vec![
            safetensors::Out::F32("x", xs.clone(), &self.x),
            safetensors::Out::F32("t", vec![b], &t),
            safetensors::Out::F32("target", xs, &self.target),
        ];
        if cfg.returns_condition {
            outs.push(safetensors::Out::F32("returns", vec![b, 1], &self.returns));
            outs.push(safetensors::Out::F32("mask", vec![b], &self.mask));
        }
        safetensors::write(path, &outs, HashMap::new())
    }
}

/// The inputs on the device.
pub(super) struct DevInputs {
    x: Tensor,
    t: Tensor,
    returns: Option<Tensor>,
    mask: Option<Tensor>,
    target: Tensor,
}

impl DevInputs {
    pub(super) fn new(ctx: &GpuContext, cfg: &UnetConfig, h: &HostInputs) -> Result<DevInputs> {
        let b = h.t.len();
        let xs = [b, cfg.horizon, cfg.obs_dim];
        let cond = cfg.returns_condition;
        Ok(DevInputs {
            x: ctx.upload_f32("bench.x", &xs, &h.x)?,
            t: ctx.upload_u32("bench.t", &[b], &h.t)?,
            returns: cond
                .then(|| ctx.upload_f32("bench.returns", &[b, 1], &h.returns))
                .transpose()?,
            mask: cond
                .then(|| ctx.upload_f32("bench.mask", &[b], &h.mask))
                .transpose()?,
            target: ctx.upload_f32("bench.target", &xs, &h.target)?,
        })
    }

    pub(super) fn inputs(&self) -> Inputs<'_> {
        Inputs {
            x: &self.x,
            t: &self.t,
            returns: self.returns.as_ref(),
            mask: self.mask.as_ref(),
        }
    }
}

/// One training step's extra state: loss buffers and the loss weights (Adam's moments are the
/// net's).
pub(super) struct Trainer {
    weights: Tensor,
    pub loss: Tensor,
    gy: Tensor,
    pub adam: Adam,
}

impl Trainer {
    pub(super) fn new(ctx: &GpuContext, net: &TemporalUnet, b: usize) -> Result<Trainer> {
        let c = &net.cfg;
        // weight 0 on plan row 0 (the conditioned state), 1 elsewhere
        let w: Vec<f32> = (0..c.horizon * c.obs_dim)
            .map(|i| if i < c.obs_dim { 0.0 } else { 1.0 })
            .collect();
        Ok(Trainer {
            weights: ctx.upload_f32("bench.loss_weights", &[c.horizon, c.obs_dim], &w)?,
            loss: ctx.zeros("bench.loss", &[1], DType::F32)?,
            gy: ctx.zeros("bench.gy", &[b, c.horizon, c.obs_dim], DType::F32)?,
            adam: Adam::default(),
        })
    }

    fn step(&mut self, ctx: &GpuContext, net: &mut TemporalUnet, d: &DevInputs) -> Result<()> {
        let mut b = ctx.batch("bench unet train step");
        self.record_pass((ctx, net, d), &mut b, 1.0)?;
        net.record_adam(ctx, &mut b, &self.adam)?;
        b.run()
    }

    /// Records the forward, the loss and the backward, the gradient scaled by `share` (a
    /// half batch's share of the whole batch's mean).
    pub(super) fn record_pass(
        &self,
        (ctx, net, d): (&GpuContext, &mut TemporalUnet, &DevInputs),
        b: &mut crate::gpu::Batch,
        share: f32,
    ) -> Result<()> {
        let y = net.record_forward(ctx, b, &d.inputs())?;
        loss::mse_forward(ctx, b, &y, &d.target, &self.weights, &self.loss)?;
        loss::mse_grad(ctx, b, &y, &d.target, &self.weights, share, &self.gy)?;
        net.record_backward(ctx, b, &self.gy).map(|_| ())
    }
}

/// What a U-Net case reports beside its timings.
struct Case<'a> {
    plan: &'a Plan,
    name: String,
    flops: f64,
    check: Option<String>,
}

impl Case<'_> {
    /// `a` is adaplan's repetition; `py` has this case set up already.
    fn row(self, a: &mut ab::RepFn, py: Option<&mut PyWorker>) -> Result<Row> {
        let times = py::time_against(a, py, self.plan, &self.name)?;
        Ok(Row::calls(
            "U-Net", self.name, self.flops, times, self.check,
        ))
    }
}

/// The U-Net rows; with `beside` (a second lane) each case also on two lanes, its batch
/// halved between them (`unet_lanes`), timed beside the same PyTorch case.
pub fn rows(
    ctx: &GpuContext,
    beside: Option<&GpuContext>,
    plan: &Plan,
    mut py: Option<&mut PyWorker>,
    work: &Path,
    seed: u64,
) -> Result<Vec<Row>> {
    let cfg = plan.unet.clone();
    let mut net = TemporalUnet::new(ctx, cfg.clone(), &init_values(&cfg, seed))?;
    let pair = |ctx2| Pair::new([ctx, ctx2], &cfg, &init_values(&cfg, seed));
    let mut fwd2 = beside.map(pair).transpose()?;
    let weights = work.join("unet.safetensors");
    net.save(ctx, &weights)?;
    let mut rows = Vec::new();
    for &b in &plan.forward_batches {
        let name = format!("forward, batch {b}");
        let host = HostInputs::new(&cfg, b, plan.k, seed + b as u64);
        let inputs = work.join(format!("unet_inputs_{b}.safetensors"));
        host.write(&cfg, &inputs)?;
        let dev = DevInputs::new(ctx, &cfg, &host)?;
        let fwd = |net: &mut TemporalUnet| -> Result<Tensor> {
            let mut batch = ctx.batch("bench unet forward");
            let y = net.record_forward(ctx, &mut batch, &dev.inputs())?;
            batch.run()?;
            Ok(y)
        };
        let y = ctx.read_f32(&fwd(&mut net)?)?;
        let out = work.join(format!("unet_y_{b}.safetensors"));
        let setup = json!({"case": "unet_forward", "weights": weights, "inputs": inputs,
                           "output": out});
        let mut theirs = py::setup(py.as_deref_mut(), &name, setup);
        let check = match theirs.worker {
            Some(_) => Some(compare("y", &y, &out)?),
            None => theirs.failed.take(),
        };
        let case = Case {
            plan,
            name,
            flops: flops::unet_forward(&cfg, b),
            check,
        };
        let mut a = || Ok(ab::seconds(|| fwd(&mut net))?.0);
        let lanes_name = format!("{}, two lanes", case.name);
        rows.push(case.row(&mut a, theirs.worker.as_deref_mut())?);
        if let Some(p) = fwd2.as_mut().filter(|_| b >= 2) {
            let halves = p.halves(&host)?;
            let case = Case {
                plan,
                name: lanes_name,
                flops: flops::unet_forward(&cfg, b),
                check: Some(unet_lanes::agreement(&y, &p.forward(&halves, true)?)),
            };
            let mut a = || Ok(ab::seconds(|| p.forward(&halves, false))?.0);
            rows.push(case.row(&mut a, theirs.worker)?);
        }
    }
    // training: the first step's loss on both sides, then timed steps
    let b = plan.train_batch;
    let host = HostInputs::new(&cfg, b, plan.k, seed ^ 0x7a);
    let inputs = work.join("unet_train_inputs.safetensors");
    host.write(&cfg, &inputs)?;
    let dev = DevInputs::new(ctx, &cfg, &host)?;
    let mut train_net = TemporalUnet::new(ctx, cfg.clone(), &init_values(&cfg, seed))?;
    let mut trainer = Trainer::new(ctx, &train_net, b)?;
    trainer.step(ctx, &mut train_net, &dev)?;
    let first = ctx.read_f32(&trainer.loss)?[0];
    let name = format!("train step (fwd + bwd + Adam), batch {b}");
    let setup = json!({"case": "unet_train", "weights": weights, "inputs": inputs});
    // the Python side's setup takes its first step too
    let mut check = Some(format!("first loss {first:.6}"));
    let mut py_t = py::setup(py.as_deref_mut(), &name, setup);
    if let Some(f) = py_t.failed.take() {
        check = Some(f);
    }
    if py_t.worker.is_some() {
        let theirs = py_t.answer["first_loss"].as_f64().unwrap_or(f64::NAN);
        let rel = (first as f64 - theirs).abs() / theirs.abs().max(1e-12);
        let verdict = if rel <= 1e-4 { "agree" } else { "DIFFER" };
        check = Some(format!(
            "first loss {first:.6} vs {theirs:.6} (rel {rel:.1e}), {verdict}"
        ));
    }
    let case = Case {
        plan,
        name,
        flops: flops::unet_train(&cfg, b),
        check,
    };
    let mut a = || Ok(ab::seconds(|| trainer.step(ctx, &mut train_net, &dev))?.0);
    let lanes_name = format!("{}, two lanes", case.name);
    rows.push(case.row(&mut a, py_t.worker.as_deref_mut())?);
    drop(train_net);
    if let Some(other) = beside.filter(|_| b >= 2) {
        let mut p = pair(other)?;
        let halves = p.halves(&host)?;
        let mut t2 = PairTrainer::new(&p, b)?;
        t2.step(&mut p, &halves)?;
        let loss = t2.loss(&p)?;
        let case = Case {
            plan,
            name: lanes_name,
            flops: flops::unet_train(&cfg, b),
            check: Some(format!("first loss {loss:.6} (one lane {first:.6})")),
        };
        let mut a = || Ok(ab::seconds(|| t2.step(&mut p, &halves))?.0);
        rows.push(case.row(&mut a, py_t.worker)?);
    }
    // sampling: the whole call, uploads and the plan's readback included
    let mut den = UnetDenoiser::new(net);
    let mut den2 = fwd2.map(|p| {
        let [_, n1] = p.net;
        (p.ctx[1], UnetDenoiser::new(n1))
    });
    let schedule = Schedule::cosine(plan.k);
    for &b in &plan.sample_batches {
        let spec = SamplerSpec {
            prediction: crate::diffusion::sample::Prediction::Eps,
            kind: SamplerKind::Ddpm,
            ddim_steps: plan.k,
            guidance: cfg.returns_condition.then_some(plan.guidance),
            noise_scale: 0.5,
            seed,
        };
        let s0 = uniform(b * cfg.obs_dim, seed ^ 0x50, 1.0);
        let requests: Vec<u32> = (0..b as u32).collect();
        let returns = vec![0.9f32; b];
        let ret = cfg.returns_condition.then_some(&returns[..]);
        let how = if spec.guidance.is_some_and(|w| w != 0.0) {
            "CFG"
        } else {
            "w 0"
        };
        let name = format!("sample, K {} {how}, batch {b}", plan.k);
        let setup = json!({"case": "unet_sample", "weights": weights, "batch": b,
                           "k": plan.k, "guidance": plan.guidance, "seed": seed});
        let mut py_s = py::setup(py.as_deref_mut(), &name, setup);
        let case = Case {
            plan,
            name,
            flops: flops::unet_sample(&cfg, b, plan.k),
            check: py_s.failed.take(),
        };
        let mut a = || {
            let (s, _) =
                ab::seconds(|| sample(ctx, &mut den, &schedule, &spec, &s0, &requests, ret))?;
            Ok(s)
        };
        let lanes_name = format!("{}, two lanes", case.name);
        rows.push(case.row(&mut a, py_s.worker.as_deref_mut())?);
        if let Some((other, d2)) = den2.as_mut().filter(|_| b >= 2) {
            let one = sample(ctx, &mut den, &schedule, &spec, &s0, &requests, ret)?.0;
            let how = (&schedule, &spec);
            let mut draw = || {
                let mut parts: [Part; 2] = [(ctx, &mut den), (*other, d2)];
                sample_split(&mut parts, how, &s0, &requests, ret, None).map(|r| r.0)
            };
            let case = Case {
                plan,
                name: lanes_name,
                flops: flops::unet_sample(&cfg, b, plan.k),
                check: Some(unet_lanes::agreement(&one, &draw()?)),
            };
            let mut a = || Ok(ab::seconds(&mut draw)?.0);
            rows.push(case.row(&mut a, py_s.worker)?);
        }
    }
    Ok(rows)
}
