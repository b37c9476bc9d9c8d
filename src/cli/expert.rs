//! `adaplan train expert` and `adaplan eval expert`.

use super::RunArgs;
use anyhow::Result;
use clap::Args;
use std::path::PathBuf;

pub fn train(a: &RunArgs) -> Result<()> {
    let cfg = a.cfg.load()?;
    crate::pipeline::expert::train(&cfg, &a.dirs(&cfg, None))
}

#[derive(Args, Debug)]
pub struct EvalExpertArgs {
    #[command(flatten)]
    pub run: RunArgs,
    /// Policy checkpoint (default: <run dir>/expert/policy.safetensors).
    #[arg(long)]
    pub policy: Option<PathBuf>,
    /// Episodes per policy (default: expert.eval_episodes).
    #[arg(long)]
    pub episodes: Option<u64>,
    /// Environments stepped in parallel.
    #[arg(long, default_value_t = 16)]
    pub envs: usize,
}

pub fn eval(a: &EvalExpertArgs) -> Result<()> {
    let cfg = a.run.cfg.load()?;
    let n = a.episodes.unwrap_or(cfg.expert.eval_episodes as u64);
    let run = a.run.dirs(&cfg, None);
    crate::pipeline::expert::evaluate(&cfg, &run, a.policy.as_deref(), n, a.envs)?;
    Ok(())
}
