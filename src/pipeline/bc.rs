//! The bc stage: the behaviour-cloning baseline policy, with its held-out accuracy.

use super::RunDir;
use crate::config::Config;
use crate::gpu::GpuContext;
use crate::util::fsx::write_atomic;
use crate::util::progress::Progress;
use anyhow::Result;

/// Trains the run's bc policy and writes it and its report.
pub fn train(ctx: &GpuContext, cfg: &Config, run: &RunDir) -> Result<()> {
    let (ds, norm) = crate::data::load_for(cfg, &run.models)?;
    let bar = Progress::new(cfg.ensemble.steps as u64, "bc");
    let (policy, report) =
        crate::bc::train(ctx, (&cfg.ensemble, cfg.seed), &ds, &norm, |step, loss| {
            bar.set_position(step as u64);
            bar.set_message(format!("loss {loss:.4}"));
        })?;
    bar.finish_and_clear();
    let paths = run.bc();
    policy.save(ctx, &paths.model())?;
    write_atomic(
        &paths.report(),
        serde_json::to_string_pretty(&report)?.as_bytes(),
    )?;
    cfg.write_resolved(&paths.dir)?;
    println!(
        "trained the bc policy on {} states ({} held out): held-out accuracy {:.4}",
        report.train_pairs, report.heldout_pairs, report.mean.accuracy
    );
    Ok(())
}
