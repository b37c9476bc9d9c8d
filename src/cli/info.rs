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
}

pub fn run(a: &InfoArgs) -> Result<()> {
    let cfg = a.cfg.load()?;
    let ctx = GpuContext::new(&cfg.gpu.options())?;
    print!("{}", ctx.report());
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
