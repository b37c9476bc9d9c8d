//! `adaplan bench kernels` at toy sizes: both phases are timed kernel by kernel and every
//! kernel family of the U-Net shows up with a positive time.

mod common;

use adaplan::bench::kernels::{KernelBench, run};
use adaplan::nn::unet::UnetConfig;

/// `bench kernels` on a toy CFG U-Net (dim 8, mults 1,2, H 8, batch 2) with K steps.
fn toy_bench(k: usize) -> String {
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
    run(ctx, &KernelBench { unet, batch: 2, k }).unwrap()
}

#[test]
fn kernel_bench_reports_every_family() {
    let md = toy_bench(3);
    for k in [
        "conv1d::forward",
        "conv1d::weight_grad",
        "group_norm::forward",
        "mish::backward",
        "optim::adam",
        "ddpm::step",
        "ddpm::init",
    ] {
        let row = md
            .lines()
            .find(|l| l.starts_with(&format!("| {k}")))
            .unwrap_or_else(|| panic!("{k} missing:\n{md}"));
        let total: f64 = row.split('|').nth(3).unwrap().trim().parse().unwrap();
        assert!(total > 0.0, "{row}");
    }
    assert!(md.contains("One sampling call: 2 plans, K 3"), "{md}");
    assert!(
        md.contains(", 3 NFE)"),
        "one NFE per step, CFG's halves in one forward: {md}"
    );
}

/// A K = 100 CFG sampling call is ~14,000 dispatches in one batch, past the 4096 timestamps one
/// query set holds: profiling it must time every dispatch, in chunks.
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
        dispatches > 2 * adaplan::gpu::TIMED_DISPATCHES_PER_SET as u64,
        "{dispatches} dispatches"
    );
}
