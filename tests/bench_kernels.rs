//! `adaplan bench kernels` at toy sizes: both phases are timed kernel by kernel and every
//! kernel family of the U-Net shows up with a positive time.

mod common;

use adaplan::bench::kernels::{KernelBench, run};
use adaplan::nn::unet::UnetConfig;

/// `bench kernels` on a toy CFG U-Net (dim 8, mults 1,2, H 8, batch 2) with K steps. One at a
/// time: profiling is the context's, and the tests share one context.
fn toy_bench(k: usize) -> String {
    static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _turn = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let ctx = common::gpu();
    let unet = UnetConfig {
        obs_dim: 5,
        dim: 8,
        dim_mults: vec![1, 2],
        horizon: 8,
        returns_condition: true,
        kernel_size: 5,
        n_groups: 8,
    };
    run(
        ctx,
        &KernelBench {
            unet,
            batch: 2,
            k,
            baseline: true,
        },
    )
    .unwrap()
}

#[test]
fn kernel_bench_reports_every_family() {
    let md = toy_bench(3);
    let tables = md.split("## One training step").nth(1).unwrap();
    // each a prefix of kernel rows: `conv_norm::forward_norm` stands for any fused block entry
    for k in [
        "conv1d::forward",
        "conv1d::weight_grad",
        "conv_norm::forward_norm",
        "group_norm::backward_x",
        "mish::backward",
        "optim::adam",
        "ddpm::step",
        "ddpm::init",
    ] {
        let row = tables
            .lines()
            .find(|l| l.starts_with(&format!("| {k}")))
            .unwrap_or_else(|| panic!("{k} missing:\n{md}"));
        let total: f64 = row.split('|').nth(3).unwrap().trim().parse().unwrap();
        assert!(total > 0.0, "{row}");
    }
    assert!(md.contains("One sampling call: 2 plans, K 3"), "{md}");
    // the summary: the last line is JSON with the FMA rates, both sides and the conv families
    let json: serde_json::Value = serde_json::from_str(md.lines().last().unwrap()).unwrap();
    for src in ["no_load", "uniform", "storage", "storage_lanes"] {
        assert!(json["fma_gflops"][src].as_f64().unwrap() > 0.0, "{json}");
    }
    assert!(
        md.contains("| family | now GFLOP/s | of uniform-fed FMA |"),
        "{md}"
    );
    assert!(
        json["baseline"]["sample_call_s"].as_f64().unwrap() > 0.0,
        "{json}"
    );
    let fams = json["families"].as_array().unwrap();
    for f in [
        "conv1d::forward",
        "conv1d::transposed",
        "conv1d::weight_grad",
    ] {
        let row = fams
            .iter()
            .find(|r| r["name"] == f)
            .unwrap_or_else(|| panic!("{f}: {json}"));
        assert!(
            row["gflops"].as_f64().unwrap() > 0.0 && row["of_uniform_fma"].as_f64().unwrap() > 0.0
        );
    }
    // the U-Net forward's own dispatches, counted where it records them
    assert!(
        json["dispatches_per_forward"].as_u64().unwrap() > 20,
        "{json}"
    );
    // a sampling step skips the embedding: the time MLP (sinusoidal, linear with its Mish,
    // linear), the copy into e, the returns MLP (3: two of its linears write their Mish) and
    // its masked copy, mish(e), and the 4 * levels blocks' projections (2 levels here)
    let (train, sampling) = (
        json["dispatches_per_forward"].as_u64().unwrap(),
        json["sampling_dispatches_per_forward"].as_u64().unwrap(),
    );
    assert_eq!(train - sampling, 3 + 1 + 3 + 1 + 1 + 4 * 2, "{json}");
    assert!(
        md.contains(", 3 NFE)"),
        "one NFE per step, CFG's halves in one forward: {md}"
    );
}

/// A K = 100 CFG sampling call of the toy U-Net is ~2,600 dispatches in one batch, past the
/// 2048 dispatches (4096 timestamps) one query set holds: profiling it must time every
/// dispatch, in chunks.
#[test]
fn k100_sampling_call_is_profiled_past_one_query_set() {
    let md = toy_bench(100);
    assert!(md.contains(", 100 NFE)"), "{md}");
    // ddpm::step runs once per reverse step: all 100 of them were timed.
    let sampling = md.split("## One sampling call").nth(1).unwrap();
    let row = sampling
        .lines()
        .find(|l| l.starts_with("| ddpm::step "))
        .unwrap_or_else(|| panic!("ddpm::step missing:\n{sampling}"));
    assert_eq!(row.split('|').nth(2).unwrap().trim(), "100", "{row}");
    let dispatches: u64 = sampling
        .lines()
        .filter(|l| l.starts_with("| ") && !l.starts_with("| kernel"))
        .map(|l| l.split('|').nth(2).unwrap().trim().parse::<u64>().unwrap())
        .sum();
    assert!(
        dispatches > adaplan::gpu::TIMED_DISPATCHES_PER_SET as u64,
        "{dispatches} dispatches"
    );
}
