//! `adaplan sim ...`: replay golden traces, measure steps per second.

use crate::sim::trace::{Trace, replay};
use anyhow::{Result, bail};
use clap::{Args, Subcommand};
use rayon::prelude::*;
use std::path::PathBuf;

#[derive(Subcommand, Debug)]
pub enum SimCommand {
    /// Replay golden traces and compare every field after every step and substep.
    Replay(ReplayArgs),
    /// Environment steps per second at 1 environment and at all cores.
    Bench(super::sim_bench::BenchArgs),
}

#[derive(Args, Debug)]
pub struct ReplayArgs {
    /// Trace files (`highway-golden-trace/1` JSON).
    #[arg(required = true)]
    pub traces: Vec<PathBuf>,
    /// Rebuild each reset from the seed (numpy's generator) instead of the snapshot, and check
    /// it against the snapshot too.
    #[arg(long)]
    pub from_seed: bool,
}

pub fn run(c: &SimCommand) -> Result<()> {
    match c {
        SimCommand::Replay(a) => run_replay(a),
        SimCommand::Bench(a) => super::sim_bench::run(a),
    }
}

fn run_replay(a: &ReplayArgs) -> Result<()> {
    // Traces are independent: replay them in parallel, print in the order given.
    let lines: Vec<(bool, String)> = a
        .traces
        .par_iter()
        .map(
            |p| match Trace::load(p).and_then(|t| replay(&t, a.from_seed)) {
                Ok(r) => (r.exact(), r.line()),
                Err(e) => (false, format!("{}: error: {e:#}", p.display())),
            },
        )
        .collect();
    for (_, l) in &lines {
        println!("{l}");
    }
    let exact = lines.iter().filter(|(ok, _)| *ok).count();
    println!("summary: {exact}/{} traces match exactly", lines.len());
    if exact != lines.len() {
        bail!("{} of {} traces differ", lines.len() - exact, lines.len());
    }
    Ok(())
}
