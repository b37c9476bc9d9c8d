//! The `ddpm_sample` fixture (ddpm_sample_C.safetensors): the whole K-step CFG chain with the
//! fixture's U-Net and noise, run by the sampler's kernels step by step so every intermediate
//! plan is compared, then one training loss forward and backward.

use super::ddpm::Guided;
use super::{CHAIN_TOL, FORWARD_TOL, GRAD_FLOOR, GRAD_TOL, Report, Row, expect_len, meta_num, row};
use crate::diffusion::denoiser::UnetDenoiser;
use crate::diffusion::sample::Denoiser;
use crate::diffusion::schedule::Schedule;
use crate::gpu::{DType, GpuContext, Tensor};
use crate::nn::ops::ddpm::{self, Noise};
use crate::nn::ops::loss;
use crate::nn::unet::{Inputs, TemporalUnet};
use crate::util::safetensors::StFile;
use anyhow::{Result, bail};

fn upload(ctx: &GpuContext, f: &StFile, key: &str, shape: &[usize]) -> Result<Tensor> {
    ctx.upload_f32(key, shape, &f.f32_shaped(key, shape)?)
}

/// Compares `got` with `f64.<key>`; `tol` is the forward or the chain tolerance.
fn value_row(f: &StFile, key: &str, got: &[f32], tol: f64) -> Result<Row> {
    let want = f.f64(&format!("f64.{key}"))?.data;
    expect_len(f, &format!("f64.{key}"), want.len(), got.len())?;
    row(key, got, &want, 0.0, tol)
}

pub fn verify_fixture(ctx: &GpuContext, f: &StFile) -> Result<Report> {
    let net = TemporalUnet::from_st(ctx, f)?;
    if !net.cfg.returns_condition {
        bail!(
            "{}: the sampling fixture runs classifier-free guidance, but its U-Net config has no returns conditioning",
            f.path.display()
        );
    }
    let mut model = UnetDenoiser::new(net);
    let mut rows = chain_rows(ctx, f, &mut model)?;
    rows.extend(train_rows(ctx, f, &mut model.net)?);
    Ok(Report {
        rows,
        f64_param_grads: true,
    })
}

/// x_K = scale z_init with row 0 := s0; then for t = K-1 .. 0 the U-Net on [x; x] with the
/// return kept in the first half, the guided step with z_steps[t] (none at t = 0). Each step
/// is its own submission so its plan can be read back; the sampler records them all in one.
fn chain_rows(ctx: &GpuContext, f: &StFile, model: &mut UnetDenoiser) -> Result<Vec<Row>> {
    let k: usize = meta_num(f, "K")?;
    let w: f32 = meta_num(f, "w")?;
    let scale: f32 = meta_num(f, "noise_scale")?;
    let (h, d) = model.shape();
    let b = f.shape("input.s0")?.first().copied().unwrap_or(0);
    if k == 0 || b == 0 {
        bail!("{}: K = {k} steps for {b} plans", f.path.display());
    }
    let s0 = upload(ctx, f, "input.s0", &[b, d])?;
    let z_init = upload(ctx, f, "input.z_init", &[b, h, d])?;
    let z_steps = f.f32_shaped("input.z_steps", &[k, b, h, d])?;
    let r = f.f32_shaped("input.returns", &[b, 1])?;
    let r2 = ctx.upload_f32("returns2", &[2 * b, 1], &[&r[..], &r[..]].concat())?;
    let mask: Vec<f32> = (0..2 * b).map(|i| (i < b) as u8 as f32).collect();
    let m2 = ctx.upload_f32("cfg_mask", &[2 * b], &mask)?;
    let req = ctx.upload_u32("requests", &[b], &vec![0; b])?;
    let x = ctx.zeros("plan", &[b, h, d], DType::F32)?;
    let x2 = ctx.zeros("plan2", &[2 * b, h, d], DType::F32)?;
    let z = ctx.zeros("z", &[b, h, d], DType::F32)?;
    let sched = Schedule::cosine(k);
    let guided = Guided {
        s0: &s0,
        request: &req,
        w,
        scale,
    };
    let mut bt = ctx.batch("sample check init");
    ddpm::init(ctx, &mut bt, &x, &s0, &req, Noise::Given(&z_init), scale)?;
    bt.run()?;
    let mut traj = ctx.read_f32(&x)?;
    let mut eps_first = Vec::new();
    let n = b * h * d;
    for t in (0..k).rev() {
        let mut bt = ctx.batch("sample check step");
        ddpm::fan_out(ctx, &mut bt, &x, &x2)?;
        let eps = model.encode_eps(ctx, &mut bt, &x2, t as u32, Some((&r2, &m2)))?;
        let noise = if t > 0 {
            ctx.write_f32(&z, &z_steps[t * n..(t + 1) * n])?;
            Noise::Given(&z)
        } else {
            Noise::None
        };
        guided.step(ctx, &mut bt, &x, &eps, sched.step(t), noise)?;
        bt.run()?;
        if t == k - 1 {
            let e = ctx.read_f32(&eps)?;
            let (c, u) = e.split_at(n);
            eps_first = c.iter().zip(u).map(|(c, u)| u + w * (c - u)).collect();
        }
        traj.extend(ctx.read_f32(&x)?);
    }
    let want = f.f64("f64.sample.traj")?;
    expect_len(f, "f64.sample.traj", want.data.len(), traj.len())?;
    let mut rows = Vec::new();
    for (i, (g, w)) in traj.chunks(n).zip(want.data.chunks(n)).enumerate() {
        rows.push(row(&format!("sample.traj[{i}]"), g, w, 0.0, CHAIN_TOL)?);
    }
    rows.push(value_row(f, "sample.x", &traj[k * n..], CHAIN_TOL)?);
    rows.push(value_row(f, "sample.eps_first", &eps_first, FORWARD_TOL)?);
    Ok(rows)
}

/// The training loss: q_sample with the fixture's noise (row 0 := x0 row 0), the U-Net's eps
/// prediction, the weighted MSE with row 0 weighted 0, and every parameter gradient.
fn train_rows(ctx: &GpuContext, f: &StFile, net: &mut TemporalUnet) -> Result<Vec<Row>> {
    let k: usize = meta_num(f, "K")?;
    let (h, d) = (net.cfg.horizon, net.cfg.obs_dim);
    let b = f.shape("train.x0")?.first().copied().unwrap_or(0);
    if b == 0 {
        bail!("{}: `train.x0` holds no windows", f.path.display());
    }
    let x0 = upload(ctx, f, "train.x0", &[b, h, d])?;
    let noise = upload(ctx, f, "train.noise", &[b, h, d])?;
    let returns = upload(ctx, f, "train.returns", &[b, 1])?;
    let mask = upload(ctx, f, "train.mask", &[b])?;
    let ts = f.i64("train.t")?.data;
    if ts.len() != b || ts.iter().any(|&t| t < 0 || t as usize >= k) {
        bail!(
            "{}: `train.t` must hold {b} timesteps in 0..{k}, got {ts:?}",
            f.path.display()
        );
    }
    let sched = Schedule::cosine(k);
    let coef: Vec<f32> = ts
        .iter()
        .flat_map(|&t| {
            let t = t as usize;
            [
                sched.sqrt_alphas_cumprod[t],
                sched.sqrt_one_minus_alphas_cumprod[t],
            ]
        })
        .map(|v| v as f32)
        .collect();
    let coef = ctx.upload_f32("train.coef", &[b, 2], &coef)?;
    let steps: Vec<u32> = ts.iter().map(|&t| t as u32).collect();
    let t = ctx.upload_u32("train.t", &[b], &steps)?;
    let req = ctx.upload_u32("train.request", &[b], &vec![0; b])?;
    let nan = |name: &str, shape: &[usize]| {
        let n = shape.iter().product();
        ctx.upload_f32(name, shape, &vec![f32::NAN; n])
    };
    let (noise_out, x_noisy) = (nan("noise_out", &[b, h, d])?, nan("x_noisy", &[b, h, d])?);
    let (l, gy) = (nan("train.loss", &[1])?, nan("train.gy", &[b, h, d])?);
    let mut wv = vec![1f32; h * d];
    wv[..d].fill(0.0);
    let weights = ctx.upload_f32("loss_weights", &[h, d], &wv)?;
    for g in &net.grads.tensors {
        ctx.write_f32(g, &vec![f32::NAN; g.numel()])?;
    }
    net.accumulate_grads = false;
    let mut bt = ctx.batch("train check");
    let given = Noise::Given(&noise);
    ddpm::q_sample(
        ctx,
        &mut bt,
        &x0,
        &coef,
        &req,
        given,
        (&noise_out, &x_noisy),
    )?;
    let inp = Inputs {
        x: &x_noisy,
        t: &t,
        returns: Some(&returns),
        mask: Some(&mask),
    };
    let eps_hat = net.record_forward(ctx, &mut bt, &inp)?;
    loss::mse_forward(ctx, &mut bt, &eps_hat, &noise, &weights, &l)?;
    loss::mse_grad(ctx, &mut bt, &eps_hat, &noise, &weights, 1.0, &gy)?;
    net.record_backward(ctx, &mut bt, &gy)?;
    bt.run()?;
    let mut rows = Vec::new();
    for (key, tensor) in [
        ("train.x_noisy", &x_noisy),
        ("train.eps_hat", &eps_hat),
        ("train.loss", &l),
    ] {
        rows.push(value_row(f, key, &ctx.read_f32(tensor)?, FORWARD_TOL)?);
    }
    let want = net
        .params
        .names
        .iter()
        .map(|n| Ok(f.f64(&format!("f64.train.grad.param.{n}"))?.data))
        .collect::<Result<Vec<_>>>()?;
    // The one-channel-per-group conv biases have a true gradient of 0: the floor makes
    // their float32 noise an absolute comparison, as the fixtures' README advises.
    let floor = GRAD_FLOOR * want.iter().flatten().fold(0.0f64, |m, v| m.max(v.abs()));
    for ((name, g), w) in net.params.names.iter().zip(&net.grads.tensors).zip(&want) {
        let got = ctx.read_f32(g)?;
        rows.push(row(
            &format!("train.grad.param.{name}"),
            &got,
            w,
            floor,
            GRAD_TOL,
        )?);
    }
    Ok(rows)
}
