//! `adaplan bench kernels` at toy sizes: both phases are timed kernel by kernel and every
//! kernel family of the U-Net shows up with a positive time.

use adaplan::bench::kernels::{KernelBench, run};
use adaplan::gpu::{GpuContext, GpuOptions};
use adaplan::nn::unet::UnetConfig;

#[test]
fn kernel_bench_reports_every_family() {
    let ctx = GpuContext::new(&GpuOptions::default()).unwrap();
    let unet = UnetConfig {
        obs_dim: 5,
        dim: 8,
        dim_mults: vec![1, 2],
        horizon: 8,
        returns_condition: true,
        kernel_size: 5,
        n_groups: 8,
    };
    let md = run(
        &ctx,
        &KernelBench {
            unet,
            batch: 2,
            k: 3,
        },
    )
    .unwrap();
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
