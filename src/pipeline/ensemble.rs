//! The ensemble stage: the inverse-dynamics MLPs trained on dataset pairs, with their
//! held-out quality and the gate's pass rate on real transitions.

use super::RunDir;
use crate::config::Config;
use crate::ensemble::train::train as train_members;
use crate::gpu::GpuContext;
use crate::util::fsx::write_atomic;
use crate::util::progress::Progress;
use anyhow::Result;

/// Trains the run's ensemble, writes it and its report, and prints the report's tables.
pub fn train(ctx: &GpuContext, cfg: &Config, run: &RunDir) -> Result<()> {
    let (ds, norm) = crate::data::load_for(cfg, &run.models)?;
    let bar = Progress::new(cfg.ensemble.steps as u64, "ensemble");
    let (ens, report) = train_members(ctx, &cfg.ensemble, cfg.seed, &ds, &norm, |step, loss| {
        bar.set_position(step as u64);
        bar.set_message(format!("loss {loss:.4}"));
    })?;
    bar.finish_and_clear();
    let paths = run.ensemble();
    ens.save(ctx, &paths.model())?;
    write_atomic(
        &paths.report(),
        serde_json::to_string_pretty(&report)?.as_bytes(),
    )?;
    cfg.write_resolved(&paths.dir)?;
    println!(
        "trained {} members on {} pairs ({} held out) on {}",
        report.members.len(),
        report.train_pairs,
        report.heldout_pairs,
        ctx.info.name
    );
    println!("| model | held-out accuracy | ECE |\n|---|---:|---:|");
    for (i, m) in report.members.iter().enumerate() {
        println!("| member {i} | {:.4} | {:.4} |", m.accuracy, m.ece);
    }
    println!(
        "| ensemble mean | {:.4} | {:.4} |",
        report.mean.accuracy, report.mean.ece
    );
    println!(
        "\ngate pass rate on the held-out recorded pairs (share with entropy < epsilon):\n| epsilon | total | epistemic |\n|---:|---:|---:|"
    );
    for g in &report.gate_pass_rate {
        println!("| {} | {:.3} | {:.3} |", g.epsilon, g.total, g.epistemic);
    }
    Ok(())
}
