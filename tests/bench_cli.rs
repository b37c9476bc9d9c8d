//! `adaplan bench all` end to end on the adapter in use (adaplan's side, tiny shapes) and, where
//! bench/.venv exists, the PyTorch side's U-Net against the fixtures.

mod common;

use adaplan::diffusion::denoiser::UnetDenoiser;
use adaplan::diffusion::sample::Denoiser;
use adaplan::nn::unet::{Inputs, TemporalUnet};
use std::path::Path;
use std::process::Command;

/// `adaplan bench all ARGS --out DIR`.
fn bench_all(args: &[&str], dir: &Path) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_adaplan"))
        .args(["bench", "all"])
        .args(args)
        .arg("--out")
        .arg(dir)
        .output()
        .unwrap()
}

#[test]
fn bench_all_small_writes_every_case() {
    let dir = tempfile::tempdir().unwrap();
    // every family but the end-to-end one (it trains the whole pipeline: tests/pipeline_ci.rs)
    // two lanes: each U-Net case of 2+ rows also on two contexts
    let args = [
        "--small",
        "--no-python",
        "--reps",
        "1",
        "--set",
        "gpu.lanes=2",
        "--only",
        "sim",
    ];
    let out = bench_all(
        &[&args[..], &["--only", "ensemble", "--only", "unet"]].concat(),
        dir.path(),
    );
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    let md = std::fs::read_to_string(dir.path().join("bench.md")).unwrap();
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("bench.json")).unwrap())
            .unwrap();
    let rows = json["rows"].as_array().unwrap();
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let sim_rows = if cores > 1 { 4 } else { 2 };
    // sim rows, 1 ensemble, 3 forward + 1 train + 3 sampling, each of 2+ rows on two lanes too
    assert_eq!(rows.len(), sim_rows + 1 + 7 + 5, "{md}");
    let two: Vec<_> = rows
        .iter()
        .filter(|r| r["case"].as_str().unwrap().ends_with(", two lanes"))
        .collect();
    assert_eq!(two.len(), 5, "{md}");
    for r in two {
        let check = r["check"].as_str().unwrap();
        match r["case"].as_str().unwrap().starts_with("train") {
            true => assert!(check.starts_with("first loss"), "{r}"),
            false => assert_eq!(check, "same bits as one lane", "{r}"),
        }
    }
    for r in rows {
        let t = &r["adaplan"]["timing"];
        assert!(t["median_s"].as_f64().unwrap() > 0.0, "{r}");
        assert!(r["reference"].is_null());
    }
    let families: Vec<&str> = rows.iter().map(|r| r["family"].as_str().unwrap()).collect();
    assert_eq!(families[0], "simulator");
    assert_eq!(families[sim_rows], "ensemble");
    assert!(families[sim_rows + 1..].iter().all(|f| *f == "U-Net"));
    // the GFLOP/s of the networks come from their FLOP counts
    assert!(rows[sim_rows]["flops_per_unit"].as_f64().unwrap() > 3e9);
    assert!(md.contains("Reference side: not run (--no-python)"), "{md}");
    assert!(md.contains("--small: a tiny U-Net"));
    assert!(
        md.contains("`adaplan eval`"),
        "the end-to-end row says why it is missing"
    );
    assert_eq!(json["reference"]["Err"], "--no-python");
}

#[test]
fn bench_all_names_bad_arguments() {
    let dir = tempfile::tempdir().unwrap();
    let out = bench_all(&["--small", "--no-python", "--only", "gpu"], dir.path());
    assert!(!out.status.success());
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(e.contains("--only gpu: unknown case family"), "{e}");
    assert!(!dir.path().join("bench.md").exists());
    // a Python side that cannot start leaves adaplan's side running alone, and says why
    let args = ["--small", "--only", "sim", "--reps", "1"];
    let out = bench_all(
        &[&args[..], &["--python", "/nonexistent/python3"]].concat(),
        dir.path(),
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let md = std::fs::read_to_string(dir.path().join("bench.md")).unwrap();
    assert!(
        md.contains("Reference side: not run (starting the Python side"),
        "{md}"
    );
}

fn fixture(name: &str) -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("kernels-test/fixtures")
        .join(name)
}

#[test]
fn the_sampler_adapter_is_the_unet_forward() {
    let ctx = common::gpu();
    let path = fixture("unet_C.safetensors");
    let mut net = TemporalUnet::load(ctx, &path).unwrap();
    let (b, h, d) = (3, net.cfg.horizon, net.cfg.obs_dim);
    let xs: Vec<f32> = (0..b * h * d)
        .map(|i| ((i * 37 % 23) as f32 / 11.0) - 1.0)
        .collect();
    let x = ctx.upload_f32("x", &[b, h, d], &xs).unwrap();
    let r = ctx.upload_f32("r", &[b, 1], &[0.9, 0.1, 0.5]).unwrap();
    let m = ctx.upload_f32("m", &[b], &[1.0, 0.0, 1.0]).unwrap();
    let t = ctx.upload_u32("t", &[b], &[7; 3]).unwrap();
    let mut batch = ctx.batch("direct");
    let inp = Inputs {
        x: &x,
        t: &t,
        returns: Some(&r),
        mask: Some(&m),
    };
    let y = net.record_forward(ctx, &mut batch, &inp).unwrap();
    batch.run().unwrap();
    let want = ctx.read_f32(&y).unwrap();
    let mut den = UnetDenoiser::new(net);
    assert_eq!(den.shape(), (h, d));
    assert!(den.conditional());
    let mut batch = ctx.batch("adapter");
    let eps = den
        .encode_eps(ctx, &mut batch, &x, 7, Some((&r, &m)))
        .unwrap();
    batch.run().unwrap();
    assert_eq!(ctx.read_f32(&eps).unwrap(), want);
    // another step index gives another output (t reaches the network)
    let mut batch = ctx.batch("adapter t=3");
    let eps = den
        .encode_eps(ctx, &mut batch, &x, 3, Some((&r, &m)))
        .unwrap();
    batch.run().unwrap();
    assert_ne!(ctx.read_f32(&eps).unwrap(), want);
}

/// Needs PyTorch: the test run reports it as ignored (not passed) unless asked for with
/// `cargo test --release --test bench_cli -- --ignored`, and then fails without the venv.
#[test]
#[ignore = "needs bench/.venv with PyTorch (python3 bench/check_torch_unet.py makes it); run with --ignored"]
fn the_pytorch_side_matches_the_unet_fixtures() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let python = root.join("bench/.venv/bin/python");
    assert!(
        python.exists(),
        "no {}: python3 bench/check_torch_unet.py makes it",
        python.display()
    );
    let out = Command::new(python)
        .arg(root.join("bench/check_torch_unet.py"))
        .args(["A", "B", "C"].map(|c| fixture(&format!("unet_{c}.safetensors"))))
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(stdout.matches(" ok").count(), 7, "{stdout}");
}
