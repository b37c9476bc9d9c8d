//! The expert stage: PPO on the configured environment (CPU), and its evaluation beside the
//! baselines.

use super::RunDir;
use crate::config::Config;
use crate::expert::evaluate::{Actor, PolicyScore, play, score, table};
use crate::expert::policy::{ActMode, Policy};
use crate::expert::train::train_expert;
use crate::rollout::env::highway_envs;
use crate::util::progress::Progress;
use anyhow::Result;
use std::path::Path;

/// Trains the run's expert and prints where its policy and learning curve went.
pub fn train(cfg: &Config, run: &RunDir) -> Result<()> {
    let e = &cfg.expert;
    let iterations = e.total_timesteps.div_ceil(e.n_envs * e.n_steps);
    let bar = Progress::new(iterations as u64, "PPO");
    let rows = train_expert(cfg, &run.models, |r, _, _| {
        bar.set_message(format!(
            "return {:.2} length {:.1} | {:.0} steps/s",
            r.mean_return, r.mean_length, r.steps_per_s
        ));
        bar.inc(1);
    })?;
    bar.finish();
    let last = rows
        .last()
        .ok_or_else(|| anyhow::anyhow!("expert: no PPO iteration ran"))?;
    let paths = run.expert();
    println!(
        "trained {} steps: mean return {:.3}, mean length {:.1} (last 100 episodes)\npolicy: {}\ncurve:  {}",
        last.timesteps,
        last.mean_return,
        last.mean_length,
        paths.policy().display(),
        paths.curve_csv().display()
    );
    Ok(())
}

/// The data policy (the shield over the expert's proposals, or the expert as it acts), then
/// the expert greedy and sampled and the baselines, on the same seeded episodes; writes
/// `expert/eval.{md,json}` and prints the table and, last, its rows as one line of JSON.
pub fn evaluate(
    cfg: &Config,
    run: &RunDir,
    policy: Option<&Path>,
    episodes: u64,
    envs: usize,
) -> Result<Vec<PolicyScore>> {
    let paths = run.expert();
    let policy = Policy::load(policy.unwrap_or(&paths.policy()))?;
    let seed = crate::eval::suite::eval_seed(cfg);
    let d = &cfg.data;
    let data_actor = match d.shield() {
        Some(sh) => Actor::Shielded(&policy, d.mode(), sh),
        None => Actor::Policy(&policy, d.mode()),
    };
    let mut actors = vec![data_actor];
    for a in [
        Actor::Policy(&policy, ActMode::Greedy),
        Actor::Policy(&policy, ActMode::Sample),
    ] {
        if a.label() != actors[0].label() {
            actors.push(a);
        }
    }
    actors.extend([Actor::Random, Actor::Constant(1), Actor::Constant(4)]);
    let mut rows = Vec::new();
    for (i, actor) in actors.iter().enumerate() {
        let bar = Progress::new(episodes, &actor.label());
        let played = play(highway_envs(&cfg.env, envs)?, seed, episodes, actor, |k| {
            bar.set_position(k as u64)
        })?;
        bar.finish_and_clear();
        let mut row = score(actor.label(), &played.episodes);
        row.data_policy = i == 0;
        row.veto_rate = played.veto_rate;
        rows.push(row);
    }
    let md = format!(
        "# Expert evaluation ({episodes} episodes per policy, env preset `{}`)\n\n{}",
        cfg.env.preset,
        table(&rows)
    );
    print!("{md}");
    println!("{}", serde_json::to_string(&rows)?);
    crate::util::fsx::write_atomic(&paths.dir.join("eval.md"), md.as_bytes())?;
    crate::util::fsx::write_atomic(
        &paths.dir.join("eval.json"),
        serde_json::to_string_pretty(&rows)?.as_bytes(),
    )?;
    Ok(rows)
}
