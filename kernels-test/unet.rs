//! The TemporalUnet against the PyTorch fixtures: forward output, every activation, input and
//! every parameter gradient (config C, fast), and forward + backward of A and B.

use crate::common::ctx;
use adaplan::nn::verify::{Report, unet::verify_fixture};

fn fixture_path(name: &str) -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("kernels-test/fixtures")
        .join(format!("{name}.safetensors"))
}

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
    let bin = env!("CARGO_BIN_EXE_adaplan");
    let out = std::process::Command::new(bin)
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
    let out = std::process::Command::new(bin)
        .arg("check")
        .arg(fixture_path("ddpm_step"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("ddpm_step") && err.contains("no check"),
        "{err}"
    );
}

/// Timing at the paper's size (obs 25, dim 128, mults 1-4-8, H 32, batch 2): run by hand with
/// `cargo test --release --test kernels unet_dd_timing -- --ignored --nocapture`.
#[test]
#[ignore = "minutes on lavapipe; a timing probe, not a check"]
fn unet_dd_timing() {
    use adaplan::nn::unet::{Inputs, TemporalUnet, UnetConfig};
    let c = ctx();
    let cfg = UnetConfig::from_json(
        r#"{"obs_dim": 25, "dim": 128, "dim_mults": [1, 4, 8], "horizon": 32, "returns_condition": true}"#,
        "dd",
    )
    .unwrap();
    let values: Vec<Vec<f32>> = cfg
        .param_shapes()
        .iter()
        .enumerate()
        .map(|(i, (_, s))| {
            let v = crate::common::data(s.iter().product(), i as u64);
            v.iter().map(|x| x * 0.05).collect()
        })
        .collect();
    let mut net = TemporalUnet::new(c, cfg, &values).unwrap();
    let b = 2;
    let x = c
        .upload_f32("x", &[b, 32, 25], &crate::common::data(b * 800, 1))
        .unwrap();
    let g = c
        .upload_f32("g", &[b, 32, 25], &crate::common::data(b * 800, 2))
        .unwrap();
    let t = c.upload_u32("t", &[b], &[3, 50]).unwrap();
    let r = c.upload_f32("r", &[b, 1], &[0.9, 0.5]).unwrap();
    let inp = Inputs {
        x: &x,
        t: &t,
        returns: Some(&r),
        mask: None,
    };
    for pass in 0..2 {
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
