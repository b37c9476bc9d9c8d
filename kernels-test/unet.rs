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
