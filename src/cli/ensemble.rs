//! `adaplan train ensemble` and `adaplan train bc`.

use super::RunArgs;
use crate::gpu::GpuContext;
use anyhow::Result;

pub fn run(a: &RunArgs) -> Result<()> {
    let cfg = a.cfg.load()?;
    let ctx = GpuContext::new(&cfg.gpu.options())?;
    crate::pipeline::ensemble::train(&ctx, &cfg, &a.dirs(&cfg, None))
}

pub fn run_bc(a: &RunArgs) -> Result<()> {
    let cfg = a.cfg.load()?;
    let ctx = GpuContext::new(&cfg.gpu.options())?;
    crate::pipeline::bc::train(&ctx, &cfg, &a.dirs(&cfg, None))
}
