//! `adaplan eval planners`, `adaplan sweep`, `adaplan merge` and `adaplan run`.

use super::RunArgs;
use crate::eval::shard::Shard;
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
    let lanes = cfg.gpu.lanes();
    crate::pipeline::evaluate::evaluate(&lanes.all()?, &cfg, &run, n, a.shard)
}

pub fn sweep(a: &EvalArgs) -> Result<()> {
    let (cfg, run) = a.load()?;
    let n = a.episodes.unwrap_or(cfg.eval.sweep_n(cfg.eval.episodes));
    let lanes = cfg.gpu.lanes();
    crate::pipeline::evaluate::sweep(&lanes.all()?, &cfg, &run, n, a.shard)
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
pub struct CompareArgs {
    /// Results folder of the first evaluation (a).
    pub a: PathBuf,
    /// Results folder of the second (b); the same folder to compare two of its planners.
    pub b: PathBuf,
    /// Compare this planner of a ...
    #[arg(long, requires = "b_planner")]
    pub a_planner: Option<String>,
    /// ... against this planner of b (default: every label both ran, each against itself).
    #[arg(long, requires = "a_planner")]
    pub b_planner: Option<String>,
    /// Another pair of results folders (A B) to pool with the first, e.g. the same change at
    /// another seed (repeatable): each pair's differences, resampled together.
    #[arg(long = "and", num_args = 2, value_names = ["A", "B"], action = clap::ArgAction::Append)]
    pub and: Vec<PathBuf>,
    /// Seed of the paired bootstrap.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

/// Paired differences between two evaluations of the same seeded episodes (or pooled over
/// several such pairs): a table, then the rows as one line of JSON.
pub fn compare(a: &CompareArgs) -> Result<()> {
    let labels = a.a_planner.as_deref().zip(a.b_planner.as_deref());
    let mut dirs = vec![(a.a.as_path(), a.b.as_path())];
    dirs.extend(a.and.chunks(2).map(|p| (p[0].as_path(), p[1].as_path())));
    let d = crate::eval::compare::compare_pooled(&dirs, labels, a.seed)?;
    print!("{}", crate::eval::paired::markdown(&d));
    println!("{}", serde_json::to_string(&d)?);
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
