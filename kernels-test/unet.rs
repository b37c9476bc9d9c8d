//! The TemporalUnet against the PyTorch fixtures: forward output, every activation, input and
//! every parameter gradient (config C, fast), and forward + backward of A and B.

use crate::common::{adaplan_bin, ctx, fixture_path};
use adaplan::nn::verify::{Report, unet::verify_fixture};

fn assert_report(name: &str, r: &Report) {
    let bad: Vec<String> = r
        .rows
        .iter()
        .filter(|row| !row.ok())
        .map(|row| {
            format!(
                "{} rel {:.2e} (abs {:.2e}, tol {:.0e})",
                row.name, row.rel, row.max_abs, row.tol
            )
        })
        .collect();
    let worst = r.rows.iter().map(|row| row.rel).fold(0.0, f64::max);
    eprintln!("{name}: {} tensors, worst rel {worst:.2e}", r.rows.len());
    assert!(bad.is_empty(), "{name}: {}", bad.join("\n"));
}

#[test]
fn unet_c_forward_and_every_gradient_match_float64() {
    let r = verify_fixture(ctx(), &fixture_path("unet_C")).unwrap();
    assert!(
        r.f64_param_grads,
        "unet_C.f64grad.safetensors companion missing"
    );
    // output, activations, y_cond / y_uncond, grad.x, grad.returns, 17751 params in 118 tensors
    assert!(r.rows.iter().any(|row| row.name == "grad.returns"));
    assert!(
        r.rows
            .iter()
            .filter(|row| row.name.starts_with("grad.param."))
            .count()
            > 100
    );
    assert!(
        r.rows
            .iter()
            .filter(|row| row.name.starts_with("act."))
            .count()
            >= 12
    );
    assert_report("unet_C", &r);
}

#[test]
fn unet_a_matches_float64() {
    let r = verify_fixture(ctx(), &fixture_path("unet_A")).unwrap();
    assert_report("unet_A", &r);
}

#[test]
fn unet_b_without_returns_matches_float64() {
    let r = verify_fixture(ctx(), &fixture_path("unet_B")).unwrap();
    assert!(!r.rows.iter().any(|row| row.name == "grad.returns"));
    assert_report("unet_B", &r);
}

#[test]
fn checkpoint_round_trip_repeats_the_forward_bit_for_bit() {
    use adaplan::nn::unet::{Inputs, TemporalUnet};
    let c = ctx();
    let f = crate::common::fixture("unet_C");
    let mut net = TemporalUnet::from_st(c, &f).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("unet.safetensors");
    net.save(c, &path).unwrap();
    let mut back = TemporalUnet::load(c, &path).unwrap();
    assert_eq!(back.cfg, net.cfg);
    let x = crate::fixture_check::load(&f, "input.x");
    let r = crate::fixture_check::load(&f, "input.returns");
    let t = c.upload_u32("t", &[3], &[0, 7, 19]).unwrap();
    let inp = Inputs {
        x: &x,
        t: &t,
        returns: Some(&r),
        mask: None,
    };
    let fwd = |model: &mut TemporalUnet| {
        let mut b = c.batch("fwd");
        let y = model.record_forward(c, &mut b, &inp).unwrap();
        b.run().unwrap();
        c.read_f32(&y).unwrap()
    };
    let outs = [fwd(&mut net), fwd(&mut back), fwd(&mut net)];
    assert_eq!(outs[0], outs[1], "reloaded checkpoint");
    assert_eq!(outs[0], outs[2], "same model, same inputs");
    // a checkpoint with a wrong tensor shape is refused, naming the tensor
    let mut cfg = net.cfg.clone();
    cfg.dim = 16;
    let e = adaplan::nn::checkpoint::load_values(&f, "param.", &cfg.param_shapes())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("unet_C") && e.contains("time_mlp.lin0.weight"),
        "{e}"
    );
}

#[test]
fn check_command_passes_unet_c_and_names_unsupported_kinds() {
    let bin = adaplan_bin();
    let out = std::process::Command::new(&bin)
        .args(["check", "-q"])
        .arg(fixture_path("unet_C"))
        .arg(fixture_path("ops_groupnorm"))
        .arg(fixture_path("unet_C.f64grad"))
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        stdout.contains("PASS") && stdout.contains("0 beyond tolerance"),
        "{stdout}"
    );
    // Every fixture kind has a check now; a file of another kind fails by name.
    let dir = tempfile::tempdir().unwrap();
    let odd = dir.path().join("mystery.safetensors");
    let meta = std::collections::HashMap::from([("kind".to_string(), "mystery".to_string())]);
    adaplan::util::safetensors::write(
        &odd,
        &[adaplan::util::safetensors::Out::F32("x", vec![1], &[0.0])],
        meta,
    )
    .unwrap();
    let out = std::process::Command::new(&bin)
        .arg("check")
        .arg(fixture_path("ddpm_step"))
        .arg(&odd)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let (stdout, err) = (
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr),
    );
    assert!(
        stdout.contains("ddpm_step.safetensors: 4 tensors, 0 beyond tolerance"),
        "{stdout}"
    );
    assert!(
        err.contains("mystery.safetensors") && err.contains("no check"),
        "{err}"
    );
}

fn config(json: &str) -> adaplan::nn::unet::UnetConfig {
    adaplan::nn::unet::UnetConfig::from_json(json, "test config").unwrap()
}

/// LCG parameters times `scale`; GroupNorm weights 1 + scale * noise.
fn random_params(cfg: &adaplan::nn::unet::UnetConfig, seed: u64, scale: f32) -> Vec<Vec<f32>> {
    cfg.param_shapes()
        .iter()
        .enumerate()
        .map(|(i, (name, s))| {
            let v = crate::common::data(s.iter().product(), seed + i as u64);
            let one = if name.ends_with("norm.weight") {
                1.0
            } else {
                0.0
            };
            v.iter().map(|x| one + scale * x).collect()
        })
        .collect()
}

/// Timing at the paper's size (obs 25, dim 128, mults 1-4-8, H 32): run by hand with
/// `UNET_TIMING_BATCH=2 cargo test --test kernels unet_dd_timing -- --ignored --nocapture`.
#[test]
#[ignore = "minutes on lavapipe; a timing probe, not a check"]
fn unet_dd_timing() {
    use adaplan::nn::unet::{Inputs, TemporalUnet};
    let c = ctx();
    let cfg = config(
        r#"{"obs_dim": 25, "dim": 128, "dim_mults": [1, 4, 8], "horizon": 32, "returns_condition": true}"#,
    );
    let values = random_params(&cfg, 0, 0.05);
    let mut net = TemporalUnet::new(c, cfg, &values).unwrap();
    // UNET_TIMING_BATCH picks the batch (default 2)
    let b: usize = std::env::var("UNET_TIMING_BATCH")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(2);
    let x = c
        .upload_f32("x", &[b, 32, 25], &crate::common::data(b * 800, 1))
        .unwrap();
    let g = c
        .upload_f32("g", &[b, 32, 25], &crate::common::data(b * 800, 2))
        .unwrap();
    let steps: Vec<u32> = (0..b as u32).map(|i| (i * 37) % 100).collect();
    let t = c.upload_u32("t", &[b], &steps).unwrap();
    let r = c.upload_f32("r", &[b, 1], &vec![0.9; b]).unwrap();
    let inp = Inputs {
        x: &x,
        t: &t,
        returns: Some(&r),
        mask: None,
    };
    for pass in 0..3 {
        let t0 = std::time::Instant::now();
        let mut bt = c.batch("fwd");
        let y = net.record_forward(c, &mut bt, &inp).unwrap();
        bt.run().unwrap();
        let fwd = t0.elapsed();
        let t0 = std::time::Instant::now();
        let mut bt = c.batch("bwd");
        net.record_backward(c, &mut bt, &g).unwrap();
        bt.run().unwrap();
        let bwd = t0.elapsed();
        let y = c.read_f32(&y).unwrap();
        assert!(y.iter().all(|v| v.is_finite()));
        eprintln!("pass {pass}: forward {fwd:?}, backward {bwd:?} (batch {b})");
        c.set_profiling(pass == 0);
    }
    eprintln!("{}", c.kernel_table());
}

#[test]
fn a_few_adam_steps_reduce_the_weighted_mse() {
    use adaplan::nn::ops::{loss, optim::Adam};
    use adaplan::nn::unet::{Inputs, TemporalUnet};
    let c = ctx();
    let f = crate::common::fixture("unet_C");
    let mut net = TemporalUnet::from_st(c, &f).unwrap();
    let x = crate::fixture_check::load(&f, "input.x");
    let r = crate::fixture_check::load(&f, "input.returns");
    let m = crate::fixture_check::load(&f, "input.mask");
    let t = c.upload_u32("t", &[3], &[0, 7, 19]).unwrap();
    let target = c
        .upload_f32("target", &[3, 8, 7], &crate::common::data(168, 9))
        .unwrap();
    let mut w = vec![1.0f32; 56];
    w[..7].iter_mut().for_each(|v| *v = 0.0); // row 0 is the conditioned state
    let w = c.upload_f32("weights", &[8, 7], &w).unwrap();
    let l = c.zeros("loss", &[1], adaplan::gpu::DType::F32).unwrap();
    let gy = c.zeros("gy", &[3, 8, 7], adaplan::gpu::DType::F32).unwrap();
    let inp = Inputs {
        x: &x,
        t: &t,
        returns: Some(&r),
        mask: Some(&m),
    };
    let opt = Adam {
        lr: 1e-3,
        ..Adam::default()
    };
    let mut losses = Vec::new();
    for _ in 0..25 {
        let mut b = c.batch("train");
        let y = net.record_forward(c, &mut b, &inp).unwrap();
        loss::mse_forward(c, &mut b, &y, &target, &w, &l).unwrap();
        loss::mse_grad(c, &mut b, &y, &target, &w, 1.0, &gy).unwrap();
        net.record_backward(c, &mut b, &gy).unwrap();
        net.record_adam(c, &mut b, &opt).unwrap();
        b.run().unwrap();
        losses.push(c.read_f32(&l).unwrap()[0]);
    }
    assert_eq!(net.step, 25);
    let (first, last) = (losses[0], losses[losses.len() - 1]);
    assert!(last < 0.7 * first, "loss {first} -> {last}: {losses:?}");
}

#[test]
fn accumulated_backward_adds_exactly_into_the_gradients() {
    use adaplan::nn::unet::{Inputs, TemporalUnet};
    let c = ctx();
    let f = crate::common::fixture("unet_C");
    let mut net = TemporalUnet::from_st(c, &f).unwrap();
    let ld = |k: &str| crate::fixture_check::load(&f, k);
    let (x, r, m, g) = (
        ld("input.x"),
        ld("input.returns"),
        ld("input.mask"),
        ld("input.g"),
    );
    let t = c.upload_u32("t", &[3], &[0, 7, 19]).unwrap();
    let inp = Inputs {
        x: &x,
        t: &t,
        returns: Some(&r),
        mask: Some(&m),
    };
    let pass = |net: &mut TemporalUnet, accumulate: bool| {
        net.accumulate_grads = accumulate;
        let mut b = c.batch("pass");
        net.record_forward(c, &mut b, &inp).unwrap();
        net.record_backward(c, &mut b, &g).unwrap();
        b.run().unwrap();
        net.grads.read_all(c).unwrap()
    };
    let once = pass(&mut net, false);
    let twice = pass(&mut net, true);
    let again = pass(&mut net, false);
    for ((name, a), (b, c1)) in net
        .grads
        .names
        .iter()
        .zip(&once)
        .zip(twice.iter().zip(&again))
    {
        let doubled: Vec<f32> = a.iter().map(|v| 2.0 * v).collect();
        assert_eq!(&doubled, b, "{name}: accumulated");
        assert_eq!(a, c1, "{name}: overwritten again");
    }
}

#[test]
fn bad_unet_inputs_are_named_errors() {
    use adaplan::gpu::DType;
    use adaplan::nn::unet::{Inputs, TemporalUnet};
    let c = ctx();
    let f = crate::common::fixture("unet_C");
    let mut net = TemporalUnet::from_st(c, &f).unwrap();
    let mut b = c.batch("bad");
    let g = c.zeros("gy", &[3, 8, 7], DType::F32).unwrap();
    let e = net
        .record_backward(c, &mut b, &g)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("forward"), "{e}");
    let mut fwd_err = |x: &adaplan::gpu::Tensor, t: &adaplan::gpu::Tensor, returns| {
        let inp = Inputs {
            x,
            t,
            returns,
            mask: None,
        };
        net.record_forward(c, &mut b, &inp)
            .err()
            .unwrap()
            .to_string()
    };
    let bad_x = c.zeros("plans", &[3, 9, 7], DType::F32).unwrap();
    let x = c.zeros("plans", &[3, 8, 7], DType::F32).unwrap();
    let t = c.upload_u32("steps", &[3], &[0, 1, 2]).unwrap();
    let tf = c.zeros("steps_f32", &[3], DType::F32).unwrap();
    let r = c.zeros("returns", &[3, 1], DType::F32).unwrap();
    let e = fwd_err(&bad_x, &t, Some(&r));
    assert!(e.contains("plans") && e.contains("[3, 8, 7]"), "{e}");
    let e = fwd_err(&x, &t, None);
    assert!(e.contains("returns"), "{e}");
    let e = fwd_err(&x, &tf, Some(&r));
    assert!(e.contains("steps_f32") && e.contains("U32"), "{e}");
}

/// One level (no down/up sampling), odd horizon, batch 2 with one masked row: gradients of a
/// few parameters from every part of the net against central differences of the GPU forward.
#[test]
fn one_level_unet_gradients_match_finite_differences() {
    use adaplan::nn::unet::{Inputs, TemporalUnet};
    let c = ctx();
    let cfg = config(
        r#"{"obs_dim": 3, "dim": 8, "dim_mults": [1], "horizon": 5, "returns_condition": true}"#,
    );
    let specs = cfg.param_shapes();
    let mut values = random_params(&cfg, 100, 0.4);
    let x = c
        .upload_f32("x", &[2, 5, 3], &crate::common::data(30, 1))
        .unwrap();
    let gd = crate::common::data(30, 2);
    let g = c.upload_f32("g", &[2, 5, 3], &gd).unwrap();
    let t = c.upload_u32("t", &[2], &[4, 17]).unwrap();
    let r = c.upload_f32("r", &[2, 1], &[0.7, -0.3]).unwrap();
    let m = c.upload_f32("m", &[2], &[1.0, 0.0]).unwrap();
    let inp = Inputs {
        x: &x,
        t: &t,
        returns: Some(&r),
        mask: Some(&m),
    };
    let mut net = TemporalUnet::new(c, cfg.clone(), &values).unwrap();
    let mut b = c.batch("fwd+bwd");
    net.record_forward(c, &mut b, &inp).unwrap();
    let gin = net.record_backward(c, &mut b, &g).unwrap();
    b.run().unwrap();
    let grads = net.grads.read_all(c).unwrap();
    let loss = |values: &[Vec<f32>]| -> f64 {
        let mut n = TemporalUnet::new(c, cfg.clone(), values).unwrap();
        let mut b = c.batch("fd");
        let y = n.record_forward(c, &mut b, &inp).unwrap();
        b.run().unwrap();
        let y = c.read_f32(&y).unwrap();
        y.iter().zip(&gd).map(|(a, b)| *a as f64 * *b as f64).sum()
    };
    let h = 1e-2f32;
    for name in [
        "time_mlp.lin0.weight",
        "returns_mlp.lin0.weight",
        "down.0.res0.block0.conv.weight",
        "down.0.res0.block0.norm.weight",
        "down.0.res0.emb.bias",
        "down.0.res0.residual.weight",
        "mid.res1.block1.conv.bias",
        "final.block.norm.bias",
        "final.out.weight",
    ] {
        let pi = specs.iter().position(|(n, _)| n == name).unwrap();
        let k = values[pi].len() / 2;
        let orig = values[pi][k];
        values[pi][k] = orig + h;
        let up = loss(&values);
        values[pi][k] = orig - h;
        let down = loss(&values);
        values[pi][k] = orig;
        let fd = (up - down) / (2.0 * h as f64);
        let got = grads[pi][k] as f64;
        assert!(
            (got - fd).abs() <= 2e-2 * fd.abs().max(0.05),
            "{name}[{k}]: backward {got}, finite difference {fd}"
        );
    }
    // the masked row gets no gradient through the returns MLP
    let gr = c.read_f32(gin.returns.as_ref().unwrap()).unwrap();
    assert!(gr[0] != 0.0 && gr[1] == 0.0, "{gr:?}");
}

/// The sampler hands every step's embedding to the U-Net in one pass (`Denoiser::prepare`);
/// the plans must equal, bit for bit, those of a model that embeds afresh at every step, with
/// guidance (unet_C, returns-conditioned) and without (unet_B).
#[test]
fn a_prepared_embedding_table_samples_the_same_plans_bit_for_bit() {
    use adaplan::diffusion::denoiser::UnetDenoiser;
    use adaplan::diffusion::sample::{Denoiser, SamplerKind, SamplerSpec, sample};
    use adaplan::diffusion::schedule::Schedule;
    use adaplan::gpu::{Batch, GpuContext, Tensor};
    use adaplan::nn::unet::TemporalUnet;

    /// Delegates the forward and keeps the trait's do-nothing `prepare`.
    struct Afresh(UnetDenoiser);
    impl Denoiser for Afresh {
        fn shape(&self) -> (usize, usize) {
            self.0.shape()
        }
        fn conditional(&self) -> bool {
            self.0.conditional()
        }
        fn encode_eps(
            &mut self,
            c: &GpuContext,
            batch: &mut Batch,
            x: &Tensor,
            t: u32,
            cond: Option<(&Tensor, &Tensor)>,
        ) -> anyhow::Result<Tensor> {
            self.0.encode_eps(c, batch, x, t, cond)
        }
    }

    let c = ctx();
    for (name, guidance) in [("unet_C", Some(1.2)), ("unet_B", None)] {
        let f = crate::common::fixture(name);
        let load = || UnetDenoiser::new(TemporalUnet::from_st(c, &f).unwrap());
        let (h, d) = load().shape();
        let spec = SamplerSpec {
            kind: SamplerKind::Ddpm,
            prediction: Default::default(),
            ddim_steps: 0,
            guidance,
            noise_scale: 0.5,
            seed: 5,
        };
        let schedule = Schedule::cosine(6);
        let b = 3;
        let s0 = crate::common::data(b * d, 41);
        let req = [4, 9, 2];
        let ret = [0.9f32, 0.2, 0.5];
        let cond = guidance.map(|_| &ret[..]);
        let mut prepared = load();
        let (p1, st) = sample(c, &mut prepared, &schedule, &spec, &s0, &req, cond).unwrap();
        let (p0, _) = sample(c, &mut Afresh(load()), &schedule, &spec, &s0, &req, cond).unwrap();
        assert_eq!(st.nfe, 6);
        assert_eq!(p1.len(), b * h * d);
        assert!(p1.iter().all(|v| v.is_finite()), "{name}");
        assert_eq!(p0, p1, "{name}: prepared table vs afresh");
        // the same model samples again (the table was released, then made anew)
        let (p2, _) = sample(c, &mut prepared, &schedule, &spec, &s0, &req, cond).unwrap();
        assert_eq!(p1, p2, "{name}: second call");
    }
    // ... and the prepared path is the one taken: a step's forward on the table records fewer
    // dispatches than one that embeds afresh (after `release`).
    let f = crate::common::fixture("unet_B");
    let mut den = UnetDenoiser::new(TemporalUnet::from_st(c, &f).unwrap());
    let (h, d) = den.shape();
    let x = c.zeros("x", &[2, h, d], adaplan::gpu::DType::F32).unwrap();
    let count = |den: &mut UnetDenoiser, prepare: bool| {
        let mut bt = c.batch("count");
        if prepare {
            den.prepare(c, &mut bt, &[5, 4], 2, None).unwrap();
        }
        let before = bt.len();
        den.encode_eps(c, &mut bt, &x, 4, None).unwrap();
        let n = bt.len() - before;
        bt.run().unwrap();
        n
    };
    let on_table = count(&mut den, true);
    den.release();
    let afresh = count(&mut den, false);
    assert!(on_table + 10 < afresh, "{on_table} vs {afresh}");
    // Three steps on one table share their bind groups but for each block's embedding row.
    let net = &mut den.net;
    let mut bt = c.batch("embed");
    let t = c.upload_u32("t", &[6], &[5, 5, 4, 4, 3, 3]).unwrap();
    net.record_embedding(c, &mut bt, &t, None).unwrap();
    bt.run().unwrap();
    let mut bt = c.batch("three steps");
    for step in 0..3 {
        net.record_forward_from_table(c, &mut bt, &x, 2 * step)
            .unwrap();
    }
    let blocks = net.cfg.res_blocks().len();
    assert_eq!(
        bt.bind_group_count(),
        on_table + 2 * blocks,
        "{} dispatches",
        bt.len()
    );
    bt.run().unwrap();
}
