//! `adaplan check` (src/nn/verify) on the fixture kinds beyond the U-Net and its ops: each
//! passes as shipped, and a copy with one tensor perturbed fails on the rows it feeds.

use crate::common::ctx;
use adaplan::nn::verify::{Report, Row, Verdict, verify_file};
use std::path::{Path, PathBuf};

use crate::common::fixture_path;

fn report(path: &Path) -> Report {
    match verify_file(ctx(), path).unwrap() {
        Verdict::Checked(r) => r,
        Verdict::Companion => panic!("{}: read as a companion", path.display()),
        Verdict::Unknown(k) => panic!("{}: no check for `{k}`", path.display()),
    }
}

fn failing(r: &Report) -> Vec<&Row> {
    r.rows.iter().filter(|row| !row.ok()).collect()
}

fn count(r: &Report, prefix: &str) -> usize {
    r.rows
        .iter()
        .filter(|row| row.name.starts_with(prefix))
        .count()
}

#[test]
fn newly_covered_fixtures_pass() {
    // (fixture, rows expected at least)
    let cases = [
        ("ops_linear", 20),
        ("ops_softmax_ce", 8),
        ("ops_adam", 12),
        ("invdyn", 14),
        ("ddpm_schedule", 24),
        ("ddpm_step", 4),
        ("ddpm_sample_C", 132),
    ];
    for (name, rows) in cases {
        let r = report(&fixture_path(name));
        let bad: Vec<String> = failing(&r)
            .iter()
            .map(|row| format!("{} rel {:.2e} (tol {:.0e})", row.name, row.rel, row.tol))
            .collect();
        assert!(bad.is_empty(), "{name}: {}", bad.join("; "));
        assert!(r.rows.len() >= rows, "{name}: {} rows", r.rows.len());
        let worst = r
            .rows
            .iter()
            .map(|row| row.rel / row.tol)
            .fold(0.0, f64::max);
        eprintln!(
            "{name}: {} tensors, worst rel/tol {worst:.2e}",
            r.rows.len()
        );
    }
    let r = report(&fixture_path("ddpm_sample_C"));
    // traj[0..=K], the final plan, the first CFG eps, 3 training values, every parameter
    assert_eq!(count(&r, "sample.traj["), 21);
    assert_eq!(count(&r, "train.grad.param."), 106);
}

/// (tensor, flat element index, amount added)
type Edit<'a> = (&'a str, usize, f64);

/// A copy of fixture `name` in `dir` with `edit` applied to element `index` of each listed
/// F32 / F64 tensor (the safetensors header is read by hand, so the test does not depend on
/// the reader it checks).
fn perturbed(dir: &Path, name: &str, edits: &[Edit]) -> PathBuf {
    let mut bytes = std::fs::read(fixture_path(name)).unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    for &(tensor, index, delta) in edits {
        let e = &header[tensor];
        let start = e["data_offsets"][0].as_u64().unwrap() as usize + 8 + n;
        match e["dtype"].as_str().unwrap() {
            "F32" => {
                let at = start + 4 * index;
                let v = f32::from_le_bytes(bytes[at..at + 4].try_into().unwrap());
                bytes[at..at + 4].copy_from_slice(&(v + delta as f32).to_le_bytes());
            }
            "F64" => {
                let at = start + 8 * index;
                let v = f64::from_le_bytes(bytes[at..at + 8].try_into().unwrap());
                bytes[at..at + 8].copy_from_slice(&(v + delta).to_le_bytes());
            }
            other => panic!("{tensor}: dtype {other}"),
        }
    }
    let p = dir.join(format!("{name}.safetensors"));
    std::fs::write(&p, bytes).unwrap();
    p
}

fn fails(r: &Report, name: &str) -> bool {
    let row = r.rows.iter().find(|row| row.name == name);
    !row.unwrap_or_else(|| panic!("no row `{name}`")).ok()
}

#[test]
fn a_perturbed_tensor_fails_where_it_is_used() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // (fixture, edits, a row that must fail)
    let cases: [(&str, &[Edit], &str); 6] = [
        (
            "ops_linear",
            &[("in50_out32.weight", 7, 0.01)],
            "in50_out32.f64.y",
        ),
        (
            "ops_softmax_ce",
            &[("masked.mask", 15, 1.0)],
            "masked.f64.grad.logits",
        ),
        ("ops_adam", &[("grads", 64 + 5, 10.0)], "step2.exp_avg"),
        (
            "invdyn",
            &[("param.lin1.weight", 100, 0.05)],
            "output.logits",
        ),
        (
            "ddpm_schedule",
            &[("K20.f64.betas", 3, 1e-9)],
            "K20.f64.betas",
        ),
        // row 1 (t = K/2) is noised; element 10 is past the state row
        (
            "ddpm_step",
            &[("K20.input.z", 40 + 10, 0.1)],
            "K20.f64.x_prev_cond",
        ),
    ];
    for (name, edits, row) in cases {
        let r = report(&perturbed(d, name, edits));
        assert!(fails(&r, row), "{name}: `{row}` passed with {edits:?}");
    }
    // The noise of the step at t = 10 changes the plans from traj[K - 10] on, not before;
    // one training-noise value changes x_noisy and the loss.
    let (k, plan) = (20, 2 * 8 * 7);
    let r = report(&perturbed(
        d,
        "ddpm_sample_C",
        &[
            ("input.z_steps", 10 * plan + 30, 0.2),
            ("train.noise", 56 + 20, 0.2),
        ],
    ));
    for i in 0..=k {
        let bad = fails(&r, &format!("sample.traj[{i}]"));
        assert_eq!(bad, i >= k - 10, "traj[{i}] failing: {bad}");
    }
    assert!(fails(&r, "sample.x") && !fails(&r, "sample.eps_first"));
    assert!(fails(&r, "train.x_noisy") && fails(&r, "train.loss"));
}

#[test]
fn an_ensemble_checkpoint_is_not_taken_for_a_fixture() {
    use adaplan::nn::mlp_ensemble::{MlpEnsemble, Shape};
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("ens.safetensors");
    let shape = Shape {
        members: 2,
        obs: 3,
        hidden: 4,
        classes: 5,
    };
    MlpEnsemble::new(ctx(), shape, 1)
        .unwrap()
        .save(ctx(), &p)
        .unwrap();
    let e = format!("{:#}", verify_file(ctx(), &p).err().unwrap());
    assert!(
        e.contains("ens.safetensors") && e.contains("input.s"),
        "{e}"
    );
}
