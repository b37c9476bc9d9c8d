//! The dataset stage: the data policy rolled into transitions, and the normaliser fitted on
//! them (CPU).

use super::RunDir;
use crate::config::Config;
use crate::data::generate::{Acting, generate};
use crate::data::normalizer::Normalizer;
use crate::data::spread::{Spread, SpreadSpec, spread};
use crate::expert::policy::Policy;
use crate::rollout::env::highway_envs;
use crate::util::progress::Progress;
use anyhow::Result;
use std::path::Path;

/// Rolls the expert (default: the run's own policy) until the dataset holds `data.steps`
/// transitions, then fits the normaliser.
pub fn generate_dataset(cfg: &Config, run: &RunDir, policy: Option<&Path>) -> Result<()> {
    let policy = Policy::load(policy.unwrap_or(&run.expert().policy()))?;
    let d = &cfg.data;
    let bar = Progress::new(d.steps as u64, "dataset");
    let t0 = std::time::Instant::now();
    let source = serde_json::json!({"policy": d.policy, "propose": d.propose, "shield": d.shield(),
        "epsilon": d.epsilon, "env": cfg.env, "seed": cfg.seed})
    .to_string();
    let seed = crate::util::rng::derive(cfg.seed, &[0xDA7A]);
    let (ds, stats) = generate(
        &policy,
        Acting {
            mode: d.mode(),
            shield: d.shield(),
        },
        highway_envs(&cfg.env, d.n_envs)?,
        seed,
        d.steps,
        source,
        |k| bar.set_position(k as u64),
    )?;
    bar.finish_and_clear();
    let paths = run.data();
    ds.save(&paths.dataset())?;
    let norm = Normalizer::fit(d.normalizer, &ds.observations, ds.obs_dim, d.knots)?;
    norm.save(&paths.normalizer())?;
    cfg.write_resolved(&paths.dir)?;
    let secs = t0.elapsed().as_secs_f64();
    let shielded = d.shield().map_or(String::new(), |_| {
        format!(
            "; shield: {:.2} % of {} proposals vetoed, {} steps without a crash-free action",
            100.0 * stats.veto_rate(),
            stats.decisions,
            stats.unsafe_steps
        )
    });
    println!(
        "wrote {} transitions in {} episodes in {secs:.1} s ({:.0} steps/s{shielded}) to {}\n{}",
        ds.len(),
        ds.n_episodes(),
        stats.decisions as f64 / secs.max(1e-9),
        paths.dataset().display(),
        ds.summary()
    );
    Ok(())
}

/// The data policy drawn twice (`data::spread`): the run's expert acting as `data` says,
/// branched in `cfg.eval.spread_episodes` new episodes (at least one), measured in the units
/// of the run's normaliser over the planner's horizon.
pub fn data_spread(cfg: &Config, run: &RunDir) -> Result<Spread> {
    let policy = Policy::load(&run.expert().policy())?;
    let norm = Normalizer::load(&run.data().normalizer())?;
    let env = crate::sim::HighwayEnv::new(&cfg.env)?;
    let e = &cfg.eval;
    let spec = SpreadSpec {
        episodes: e.spread_episodes.max(1),
        branch_every: e.spread_every,
        branches: e.spread_copies,
        horizon: cfg.diffusion.horizon,
        seed: crate::util::rng::derive(cfg.seed, &[0x5B4E]),
    };
    let acting = Acting {
        mode: cfg.data.mode(),
        shield: cfg.data.shield(),
    };
    let features = env.observer().features().to_vec();
    spread((&policy, acting), &env, &norm, &features, &spec)
}
