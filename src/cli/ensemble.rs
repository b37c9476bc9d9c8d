//! `adaplan train ensemble`.

use super::RunArgs;
use crate::ensemble::train::train;
use crate::gpu::GpuContext;
use crate::util::fsx::write_atomic;
use anyhow::Result;

pub fn run(a: &RunArgs) -> Result<()> {
    let cfg = a.cfg.load()?;
    train_stage(&cfg, &a.run_dir(&cfg))
}

/// Trains the run's ensemble and reports held-out quality; shared with `adaplan run`.
pub fn train_stage(cfg: &crate::config::Config, dir: &std::path::Path) -> Result<()> {
    let (ds, norm) = crate::data::load_for(cfg, dir)?;
    let ctx = GpuContext::new(&cfg.gpu.options())?;
    let bar = super::progress(cfg.ensemble.steps as u64, "ensemble");
    let (ens, report) = train(&ctx, &cfg.ensemble, cfg.seed, &ds, &norm, |step, loss| {
        bar.set_position(step as u64);
        bar.set_message(format!("loss {loss:.4}"));
    })?;
    bar.finish_and_clear();
    let out = dir.join("ensemble");
    ens.save(&ctx, &out.join("ensemble.safetensors"))?;
    write_atomic(
        &out.join("report.json"),
        serde_json::to_string_pretty(&report)?.as_bytes(),
    )?;
    cfg.write_resolved(&out)?;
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
