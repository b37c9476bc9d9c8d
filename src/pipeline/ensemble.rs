//! The ensemble stage: the inverse-dynamics MLPs trained on dataset pairs, with their
//! held-out quality and the gate's pass rate on real transitions.

use super::RunDir;
use crate::config::Config;
use crate::data::dataset::Dataset;
use crate::data::normalizer::Normalizer;
use crate::ensemble::train::EnsembleReport;
use crate::ensemble::train::train as train_members;
use crate::gpu::GpuContext;
use crate::nn::mlp_ensemble::MlpEnsemble;
use crate::util::fsx::write_atomic;
use crate::util::progress::Progress;
use anyhow::Result;
use std::path::{Path, PathBuf};

/// Loads the run's data, trains with a progress bar named `label`, and writes the model, its
/// report and the resolved config into (folder, model, report).
pub(super) fn fit_and_write(
    ctx: &GpuContext,
    cfg: &Config,
    run: &RunDir,
    (label, (dir, model, report)): (&str, (&Path, PathBuf, PathBuf)),
    fit: impl FnOnce(
        &Dataset,
        &Normalizer,
        &mut dyn FnMut(usize, f64),
    ) -> Result<(MlpEnsemble, EnsembleReport)>,
) -> Result<EnsembleReport> {
    let (ds, norm) = crate::data::load_for(cfg, &run.models)?;
    let bar = Progress::new(cfg.ensemble.steps as u64, label);
    let (net, rep) = fit(&ds, &norm, &mut |step, loss| {
        bar.set_position(step as u64);
        bar.set_message(format!("loss {loss:.4}"));
    })?;
    bar.finish_and_clear();
    net.save(ctx, &model)?;
    write_atomic(&report, serde_json::to_string_pretty(&rep)?.as_bytes())?;
    cfg.write_resolved(dir)?;
    Ok(rep)
}

/// Trains the run's ensemble, writes it and its report, and prints the report's tables.
pub fn train(ctx: &GpuContext, cfg: &Config, run: &RunDir) -> Result<()> {
    let paths = run.ensemble();
    let files = (paths.dir.as_path(), paths.model(), paths.report());
    let fit = |ds: &Dataset, norm: &Normalizer, on_step: &mut dyn FnMut(usize, f64)| {
        train_members(ctx, &cfg.ensemble, cfg.seed, ds, norm, on_step)
    };
    let report = fit_and_write(ctx, cfg, run, ("ensemble", files), fit)?;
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
