//! `adaplan render planner`: one evaluation episode of a trained planner as a time strip.

use super::RunArgs;
use crate::eval::suite::Stack;
use crate::gpu::GpuContext;
use crate::report::episode_strip;
use anyhow::Result;
use clap::{Args, Subcommand};
use std::path::PathBuf;

#[derive(Subcommand, Debug)]
pub enum RenderCommand {
    /// Draw evaluation episode I of a planner: road panels with its plans, the gate's
    /// uncertainty, the actions and the replans per step (SVG + PNG, optionally HTML).
    Planner(PlannerArgs),
}

#[derive(Args, Debug)]
pub struct PlannerArgs {
    #[command(flatten)]
    pub run: RunArgs,
    /// continuous, no-replan, adaptive, epistemic, fixed-interval (the config's epsilon and k),
    /// or a table label such as adaptive(eps=0.1) or fixed(k=4).
    #[arg(long)]
    pub planner: String,
    /// Evaluation episode index: the same traffic `adaplan eval planners` plays as episode I.
    #[arg(long, default_value_t = 0)]
    pub episode: u64,
    /// Road panels in the strip, evenly spaced over the episode (the last shows its end).
    #[arg(long, default_value_t = 6, value_parser = clap::value_parser!(u64).range(1..=26))]
    pub panels: u64,
    /// Also write an HTML page with a road panel per step and a slider.
    #[arg(long)]
    pub html: bool,
    /// Folder for the drawings (default: results/<name>/render).
    #[arg(long)]
    pub results: Option<PathBuf>,
}

pub fn run(c: &RenderCommand) -> Result<()> {
    match c {
        RenderCommand::Planner(a) => planner(a),
    }
}

fn planner(a: &PlannerArgs) -> Result<()> {
    let cfg = a.run.cfg.load()?;
    let kind = cfg
        .plan
        .named(&a.planner)
        .map_err(|e| anyhow::anyhow!("--planner: {e}"))?;
    let dir = a
        .results
        .clone()
        .unwrap_or_else(|| PathBuf::from("results").join(&cfg.name).join("render"));
    let ctx = GpuContext::new(&cfg.gpu.options())?;
    let mut stack = Stack::load(&ctx, &cfg, &a.run.run_dir(&cfg))?;
    let t0 = std::time::Instant::now();
    let watched = stack.watch(&cfg, kind, a.episode)?;
    let played = t0.elapsed().as_secs_f64();
    let stem = format!(
        "{}-episode-{}",
        episode_strip::slug(&kind.label()),
        a.episode
    );
    let t1 = std::time::Instant::now();
    let files = episode_strip::write(&watched, a.panels as usize, a.html, &dir, &stem)?;
    let r = &watched.record;
    println!(
        "{}: episode {}: {} steps, crashed {}, {} plans, return {:.3} (played in {played:.1} s, drawn in {:.1} s)",
        kind.label(),
        r.index,
        r.len,
        r.crashed,
        r.plans,
        r.ret,
        t1.elapsed().as_secs_f64()
    );
    for f in files {
        println!("wrote {}", f.display());
    }
    Ok(())
}
