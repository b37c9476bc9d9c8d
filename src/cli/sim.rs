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
    /// Draw an episode as an SVG time strip (lanes, vehicles, ego highlighted).
    Render(RenderArgs),
}

#[derive(Args, Debug)]
pub struct RenderArgs {
    #[command(flatten)]
    pub cfg: super::ConfigArgs,
    /// Reset seed (default: the config's `seed`).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Policy steps to run.
    #[arg(long, default_value_t = 20)]
    pub steps: usize,
    /// Panels in the strip, evenly spaced over the episode (the reset included).
    #[arg(long, default_value_t = 5)]
    pub frames: usize,
    /// Action index for every step (default 1 = IDLE).
    #[arg(long, default_value_t = 1)]
    pub action: usize,
    /// Output SVG file.
    #[arg(long, default_value = "episode.svg")]
    pub out: PathBuf,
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
        SimCommand::Render(a) => run_render(a),
    }
}

fn run_render(a: &RenderArgs) -> Result<()> {
    use crate::sim::HighwayEnv;
    use crate::sim::render::{Frame, svg};
    if a.frames == 0 {
        bail!("--frames: must be at least 1");
    }
    let cfg = a.cfg.load()?;
    let mut env = HighwayEnv::new(&cfg.env)?;
    env.reset(a.seed.unwrap_or(cfg.seed));
    // Panels at evenly spaced steps 0..=steps.
    let wanted: Vec<usize> = (0..a.frames)
        .map(|k| {
            if a.frames == 1 {
                0
            } else {
                k * a.steps / (a.frames - 1)
            }
        })
        .collect();
    let mut frames = Vec::new();
    let caption = |t: usize, env: &HighwayEnv, frames: &mut Vec<Frame>| {
        if wanted.contains(&t) {
            let e = &env.vehicles()[0];
            frames.push(Frame {
                caption: format!(
                    "step {t}  t={:.0}s  ego x={:.1} m, v={:.1} m/s{}",
                    env.time(),
                    e.x,
                    e.speed,
                    if e.crashed { "  CRASHED" } else { "" }
                ),
                vehicles: env.vehicles().to_vec(),
            });
        }
    };
    caption(0, &env, &mut frames);
    for t in 1..=a.steps {
        env.step(a.action)?;
        caption(t, &env, &mut frames);
    }
    crate::util::fsx::write_atomic(&a.out, svg(&frames, cfg.env.lanes_count).as_bytes())?;
    println!("wrote {} ({} panels)", a.out.display(), frames.len());
    Ok(())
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
