//! `adaplan info`: which adapter the environment selects, and what it offers.

use crate::gpu::GpuContext;
use anyhow::Result;
use clap::Args;

#[derive(Args, Debug)]
pub struct InfoArgs {
    #[command(flatten)]
    pub cfg: super::ConfigArgs,
    /// Also run one small kernel and check its result.
    #[arg(long)]
    pub selftest: bool,
    /// Fail (exit 1) unless the chosen adapter is a GPU on Vulkan, Metal or DX12: no software
    /// adapter, no GL. `scripts/gpu-check.sh` uses it to refuse a machine without a GPU.
    #[arg(long)]
    pub require_gpu: bool,
}

/// Every adapter of every backend, best first, one line each.
fn adapter_list() -> String {
    let all = crate::gpu::context::all_adapters();
    let mut s = format!(
        "adapters found ({}, every backend, best first):\n",
        all.len()
    );
    for a in &all {
        s += &format!("  - {}\n", crate::gpu::context::describe(a));
    }
    s
}

pub fn run(a: &InfoArgs) -> Result<()> {
    let cfg = a.cfg.load()?;
    let ctx = GpuContext::new(&cfg.gpu.options());
    print!("{}", adapter_list());
    let ctx = ctx?;
    print!("{}", ctx.report());
    if ctx.tuner.enabled() {
        println!(
            "kernel choices: cache {}; {} shapes shipped for this adapter (gpu.shipped_choices)",
            ctx.tuner
                .cache_path()
                .map_or("in memory".into(), |p| p.display().to_string()),
            ctx.tuner.shipped_count()
        );
    }
    if a.require_gpu && !ctx.is_hardware() {
        anyhow::bail!(
            "--require-gpu: the chosen adapter {} is not a GPU on Vulkan/Metal/DX12 (see the list above)",
            crate::gpu::context::describe(&ctx.info)
        );
    }
    if a.selftest {
        let n = 1000;
        let x: Vec<f32> = (0..n).map(|i| i as f32).collect();
        let ta = ctx.upload_f32("a", &[n], &x)?;
        let tb = ctx.upload_f32("b", &[n], &x)?;
        let out = ctx.zeros("out", &[n], crate::gpu::DType::F32)?;
        let mut b = ctx.batch("selftest");
        crate::nn::ops::elementwise::add(&ctx, &mut b, &ta, &tb, &out)?;
        b.run()?;
        let got = ctx.read_f32(&out)?;
        let bad = got
            .iter()
            .enumerate()
            .filter(|(i, v)| **v != 2.0 * *i as f32)
            .count();
        if bad > 0 {
            anyhow::bail!("selftest: {bad} of {n} elements wrong");
        }
        println!("selftest:     ok ({n} elements added on the device)");
    }
    Ok(())
}
