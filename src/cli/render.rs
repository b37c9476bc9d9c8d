//! `adaplan render planner`: one evaluation episode of a trained planner as a time strip.

use super::RunArgs;
use crate::gpu::GpuContext;
use crate::pipeline::render::RenderRequest;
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
        RenderCommand::Planner(a) => {
            let cfg = a.run.cfg.load()?;
            let ctx = GpuContext::new(&cfg.gpu.options())?;
            let req = RenderRequest {
                planner: a.planner.clone(),
                episode: a.episode,
                panels: a.panels as usize,
                html: a.html,
                out: a.results.clone(),
            };
            crate::pipeline::render::planner(&ctx, &cfg, &a.run.dirs(&cfg, None), &req)?;
            Ok(())
        }
    }
}
