//! `adaplan eval planners`, `adaplan sweep`, `adaplan merge` and `adaplan run`.

use super::RunArgs;
use crate::eval::shard::Shard;
use crate::gpu::GpuContext;
use crate::pipeline::RunDir;
use anyhow::Result;
use clap::Args;
use std::path::PathBuf;

#[derive(Args, Debug, Clone, Default)]
pub struct EvalArgs {
    #[command(flatten)]
    pub run: RunArgs,
    /// Results folder (default: results/<name>).
    #[arg(long)]
    pub results: Option<PathBuf>,
    /// Episodes per planner (default: eval.episodes).
    #[arg(long)]
    pub episodes: Option<u64>,
    /// Play only shard I of N of the episodes (0 <= I < N) and write a partial result to
    /// <results>/shards/; `adaplan merge` combines the N partials (docs/cluster.md).
    #[arg(long)]
    pub shard: Option<Shard>,
}

impl EvalArgs {
    fn load(&self) -> Result<(crate::config::Config, RunDir)> {
        let cfg = self.run.cfg.load()?;
        let run = self.run.dirs(&cfg, self.results.as_deref());
        Ok((cfg, run))
    }
}

pub fn eval(a: &EvalArgs) -> Result<()> {
    let (cfg, run) = a.load()?;
    let n = a.episodes.unwrap_or(cfg.eval.episodes);
    let ctx = GpuContext::new(&cfg.gpu.options())?;
    crate::pipeline::evaluate::evaluate(&ctx, &cfg, &run, n, a.shard)
}

pub fn sweep(a: &EvalArgs) -> Result<()> {
    let (cfg, run) = a.load()?;
    let n = a.episodes.unwrap_or(cfg.eval.sweep_n(cfg.eval.episodes));
    let ctx = GpuContext::new(&cfg.gpu.options())?;
    crate::pipeline::evaluate::sweep(&ctx, &cfg, &run, n, a.shard)
}

/// The whole pipeline; the newcomer sees the result without opening a file.
pub fn run(a: &EvalArgs) -> Result<()> {
    let (cfg, run) = a.load()?;
    let table = crate::pipeline::run(&cfg, &run, a.episodes)?;
    println!(
        "\nTable 1 of `{}` ({}):\n\n{table}",
        cfg.name,
        run.results.display()
    );
    Ok(())
}

#[derive(Args, Debug, Clone)]
pub struct MergeArgs {
    /// Results folders of the shards (each holding shards/), or shards/ folders themselves.
    #[arg(required = true)]
    pub dirs: Vec<PathBuf>,
    /// Where the merged report goes.
    #[arg(long)]
    pub results: PathBuf,
}

pub fn merge(a: &MergeArgs) -> Result<()> {
    crate::pipeline::evaluate::merge(&a.dirs, &a.results)
}
