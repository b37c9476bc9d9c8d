//! `adaplan sim bench`: environment steps per second for presets, numbers of environments and
//! threads, with seeded random (or IDLE) actions and auto-reset.

use crate::sim::rng::Pcg64;
use crate::sim::vec_env::env_seeds;
use crate::sim::{EnvConfig, VecEnv};
use anyhow::{Context, Result, bail};
use clap::{Args, ValueEnum};
use std::time::Instant;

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

/// highway-env's single-process policy steps/s (libm mode), from the spec (section 16), for
/// the ratio column; measured on a 2-vCPU 2.6 GHz Xeon.
fn highway_env_rate(preset: &str) -> Option<f64> {
    match preset {
        "paper" => Some(0.47),
        "highway-v0" => Some(5.8),
        "highway-fast-v0" => Some(61.9),
        _ => None,
    }
}

/// Draws from the traces' action weights.
fn weighted_action(g: &mut Pcg64) -> usize {
    const CUM: [f64; 4] = [0.15, 0.50, 0.65, 0.85];
    let u = g.next_f64();
    CUM.iter().position(|&c| u < c).unwrap_or(4)
}

struct Row {
    preset: String,
    vehicles: usize,
    envs: usize,
    threads: usize,
    steps: usize,
    seconds: f64,
}

impl Row {
    fn rate(&self) -> f64 {
        (self.envs * self.steps) as f64 / self.seconds
    }
}

fn measure(cfg: &EnvConfig, envs: usize, threads: usize, a: &BenchArgs) -> Result<Row> {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .context("building the thread pool")?;
    pool.install(|| {
        let mut v = VecEnv::new(cfg, envs)?.with_auto_reset(true);
        v.reset(&env_seeds(a.seed, envs))?;
        let mut pickers: Vec<Pcg64> = env_seeds(a.seed ^ 0xac71_0a5e, envs)
            .into_iter()
            .map(Pcg64::from_seed)
            .collect();
        let mut actions = vec![1usize; envs];
        let mut next = |actions: &mut Vec<usize>| {
            if a.policy == Policy::Random {
                for (act, g) in actions.iter_mut().zip(&mut pickers) {
                    *act = weighted_action(g);
                }
            }
        };
        next(&mut actions);
        v.step(&actions)?; // warm-up
        let t0 = Instant::now();
        for _ in 0..a.steps {
            next(&mut actions);
            v.step(&actions)?;
        }
        Ok(Row {
            preset: cfg.preset.clone(),
            vehicles: cfg.vehicles_count + 1,
            envs,
            threads,
            steps: a.steps,
            seconds: t0.elapsed().as_secs_f64(),
        })
    })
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
    println!(
        "{:<16} {:>8} {:>5} {:>7} {:>6} {:>8} {:>12} {:>12} {:>14}",
        "preset",
        "vehicles",
        "envs",
        "threads",
        "steps",
        "seconds",
        "env steps/s",
        "per thread",
        "x highway-env"
    );
    let mut json = Vec::new();
    for p in &presets {
        let cfg = EnvConfig::preset(p).map_err(|e| anyhow::anyhow!("--preset: {e}"))?;
        for &(envs, threads) in &shapes {
            let r = measure(&cfg, envs, threads, a)?;
            let per_thread = r.rate() / r.threads as f64;
            let ratio =
                highway_env_rate(p).map_or("-".to_string(), |h| format!("{:.0}", per_thread / h));
            println!(
                "{:<16} {:>8} {:>5} {:>7} {:>6} {:>8.3} {:>12.1} {:>12.1} {:>14}",
                r.preset,
                r.vehicles,
                r.envs,
                r.threads,
                r.steps,
                r.seconds,
                r.rate(),
                per_thread,
                ratio
            );
            json.push(serde_json::json!({
                "preset": r.preset, "vehicles": r.vehicles, "envs": r.envs, "threads": r.threads,
                "steps_per_env": r.steps, "seconds": r.seconds, "env_steps_per_s": r.rate(),
                "env_steps_per_s_per_thread": per_thread,
                "policy": format!("{:?}", a.policy).to_lowercase(),
                "highway_env_steps_per_s": highway_env_rate(p),
            }));
        }
    }
    println!("{}", serde_json::Value::Array(json));
    Ok(())
}
