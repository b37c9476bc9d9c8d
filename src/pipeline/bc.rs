//! The bc stage: the behaviour-cloning baseline policy, with its held-out accuracy.

use super::RunDir;
use super::ensemble::fit_and_write;
use crate::config::Config;
use crate::data::dataset::Dataset;
use crate::data::normalizer::Normalizer;
use crate::gpu::GpuContext;
use anyhow::Result;

/// Trains the run's bc policy and writes it and its report.
pub fn train(ctx: &GpuContext, cfg: &Config, run: &RunDir) -> Result<()> {
    let paths = run.bc();
    let files = (paths.dir.as_path(), paths.model(), paths.report());
    let fit = |ds: &Dataset, norm: &Normalizer, on_step: &mut dyn FnMut(usize, f64)| {
        crate::bc::train(ctx, (&cfg.ensemble, cfg.seed), ds, norm, on_step)
    };
    let report = fit_and_write(ctx, cfg, run, ("bc", files), fit)?;
    println!(
        "trained the bc policy on {} states ({} held out): held-out accuracy {:.4}",
        report.train_pairs, report.heldout_pairs, report.mean.accuracy
    );
    Ok(())
}
