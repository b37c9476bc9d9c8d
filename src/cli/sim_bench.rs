//! `adaplan sim bench`: environment steps per second of the simulator alone, for presets,
//! numbers of environments and threads (the measurement is `bench::sim`'s, which `adaplan
//! bench` also sets beside highway-env's).

use crate::bench::sim::{SimCase, SimPolicy, SimRunner};
use anyhow::{Result, bail};
use clap::{Args, ValueEnum};

#[derive(Args, Debug)]
pub struct BenchArgs {
    /// Preset(s) to measure (repeatable). Default: paper and highway-v0.
    #[arg(long)]
    pub preset: Vec<String>,
    /// Environments; with --threads, one row instead of the 1-env and all-cores rows.
    #[arg(long)]
    pub envs: Option<usize>,
    /// rayon threads (default: --envs, capped at the number of cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Timed policy steps per environment.
    #[arg(long, default_value_t = 100)]
    pub steps: usize,
    /// Action policy.
    #[arg(long, value_enum, default_value_t = Policy::Random)]
    pub policy: Policy,
    /// Seed of the resets and the actions.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

#[derive(Clone, Copy, Debug, ValueEnum, PartialEq, Eq)]
pub enum Policy {
    /// The golden traces' weights: p = [0.15, 0.35, 0.15, 0.20, 0.15] over the 5 actions.
    Random,
    /// Always IDLE.
    Idle,
}

pub fn run(a: &BenchArgs) -> Result<()> {
    if a.steps == 0 {
        bail!("--steps: must be at least 1");
    }
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let presets = if a.preset.is_empty() {
        vec!["paper".to_string(), "highway-v0".to_string()]
    } else {
        a.preset.clone()
    };
    let shapes: Vec<(usize, usize)> = match (a.envs, a.threads) {
        (None, None) => vec![(1, 1), (cores, cores)],
        (e, t) => {
            let envs = e.unwrap_or(cores);
            vec![(envs, t.unwrap_or(envs.min(cores)))]
        }
    };
    if shapes.iter().any(|&(e, t)| e == 0 || t == 0) {
        bail!("--envs and --threads: must be at least 1");
    }
    let policy = match a.policy {
        Policy::Random => SimPolicy::Weighted,
        Policy::Idle => SimPolicy::Constant(1),
    };
    println!(
        "{:<16} {:>8} {:>5} {:>7} {:>6} {:>8} {:>12} {:>12}",
        "preset", "vehicles", "envs", "threads", "steps", "seconds", "env steps/s", "per thread"
    );
    let mut json = Vec::new();
    for p in &presets {
        for &(envs, threads) in &shapes {
            let case = SimCase {
                preset: p.clone(),
                envs,
                threads,
                steps: a.steps,
                seed: a.seed,
                policy,
            };
            let mut r = SimRunner::new(case).map_err(|e| anyhow::anyhow!("--preset: {e}"))?;
            r.rep()?; // warm-up
            let seconds = r.rep()?;
            let rate = (envs * a.steps) as f64 / seconds;
            let per_thread = rate / threads as f64;
            println!(
                "{:<16} {:>8} {:>5} {:>7} {:>6} {:>8.3} {:>12.1} {:>12.1}",
                p, r.vehicles, envs, threads, a.steps, seconds, rate, per_thread
            );
            json.push(serde_json::json!({
                "preset": p, "vehicles": r.vehicles, "envs": envs, "threads": threads,
                "steps_per_env": a.steps, "seconds": seconds, "env_steps_per_s": rate,
                "env_steps_per_s_per_thread": per_thread,
                "policy": format!("{:?}", a.policy).to_lowercase(),
            }));
        }
    }
    println!("{}", serde_json::Value::Array(json));
    Ok(())
}
