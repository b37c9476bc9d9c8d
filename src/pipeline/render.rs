//! Watching a planner drive: one evaluation episode played alone with every step recorded,
//! drawn as a time strip (docs/render.md).

use super::RunDir;
use crate::config::Config;
use crate::eval::suite::Stack;
use crate::gpu::GpuContext;
use crate::report::episode_strip;
use anyhow::{Result, bail};
use std::path::PathBuf;

/// What `adaplan render planner` draws.
pub struct RenderRequest {
    /// A planner's short name or table label (`PlanConfig::named`).
    pub planner: String,
    /// The evaluation episode index.
    pub episode: u64,
    /// Road panels in the strip.
    pub panels: usize,
    /// Also an HTML page with a panel per step.
    pub html: bool,
    /// Where the drawings go (default: `<results>/render`).
    pub out: Option<PathBuf>,
}

/// Plays and draws the episode; prints what it was and returns the files written.
pub fn planner(
    ctx: &GpuContext,
    cfg: &Config,
    run: &RunDir,
    req: &RenderRequest,
) -> Result<Vec<PathBuf>> {
    let kind = cfg
        .plan
        .named(&req.planner)
        .map_err(|e| anyhow::anyhow!("--planner: {e}"))?;
    if matches!(kind.kind, crate::plan::planner::PlannerKind::Always { .. }) {
        bail!(
            "--planner {}: a constant policy reads no model and makes no plan, so there is nothing to draw",
            req.planner
        );
    }
    let dir = req.out.clone().unwrap_or_else(|| run.render());
    let mut stack = Stack::load(ctx, cfg, &run.models)?;
    let t0 = std::time::Instant::now();
    let watched = stack.watch(cfg, kind, req.episode)?;
    let played = t0.elapsed().as_secs_f64();
    let stem = format!(
        "{}-episode-{}",
        episode_strip::slug(&kind.label()),
        req.episode
    );
    let t1 = std::time::Instant::now();
    let files = episode_strip::write(&watched, req.panels, req.html, &dir, &stem)?;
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
    for f in &files {
        println!("wrote {}", f.display());
    }
    Ok(files)
}
