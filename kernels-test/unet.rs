//! The TemporalUnet against the PyTorch fixtures: forward output, every activation, input and
//! every parameter gradient (config C, fast), and forward + backward of A and B.

use crate::common::ctx;
use adaplan::nn::unet::verify::{Report, verify_fixture};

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
    assert!(err.contains("ddpm_step"), "{err}");
}
