//! `adaplan train expert` and `adaplan eval expert`.

use super::RunArgs;
use crate::expert::env::highway_envs;
use crate::expert::evaluate::{Actor, play, score, table};
use crate::expert::policy::{ActMode, Policy};
use crate::expert::train::{ExpertPaths, train_expert};
use anyhow::Result;
use clap::Args;
use std::path::PathBuf;

pub fn train(a: &RunArgs) -> Result<()> {
    let cfg = a.cfg.load()?;
    let dir = a.run_dir(&cfg);
    let e = &cfg.expert;
    let iterations = e.total_timesteps.div_ceil(e.n_envs * e.n_steps);
    let bar = super::progress(iterations as u64, "PPO");
    let rows = train_expert(&cfg, &dir, |r, _, _| {
        bar.set_message(format!(
            "return {:.2} length {:.1} | {:.0} steps/s",
            r.mean_return, r.mean_length, r.steps_per_s
        ));
        bar.inc(1);
    })?;
    bar.finish();
    let last = rows.last().expect("at least one iteration");
    let paths = ExpertPaths::new(&dir);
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
    let dir = a.run.run_dir(&cfg);
    let paths = ExpertPaths::new(&dir);
    let policy = Policy::load(a.policy.as_deref().unwrap_or(&paths.policy()))?;
    let n = a.episodes.unwrap_or(cfg.expert.eval_episodes as u64);
    // The evaluation seed stream is distinct from training's episode seeds.
    let seed = crate::util::rng::derive(cfg.seed, &[0xE7A1]);
    // The data policy first ([data]: the shield over the expert's proposals, or the expert as
    // it acts), then the expert greedy and sampled and the baselines, on the same episodes.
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
        let bar = super::progress(n, &actor.label());
        let played = play(highway_envs(&cfg.env, a.envs)?, seed, n, actor, |k| {
            bar.set_position(k as u64)
        })?;
        bar.finish_and_clear();
        let mut row = score(actor.label(), &played.episodes);
        row.data_policy = i == 0;
        row.veto_rate = played.veto_rate;
        rows.push(row);
    }
    let md = format!(
        "# Expert evaluation ({} episodes per policy, env preset `{}`)\n\n{}",
        n,
        cfg.env.preset,
        table(&rows)
    );
    print!("{md}");
    // the last line: the rows as one line of JSON, for scripts
    println!("{}", serde_json::to_string(&rows)?);
    crate::util::fsx::write_atomic(&paths.dir.join("eval.md"), md.as_bytes())?;
    crate::util::fsx::write_atomic(
        &paths.dir.join("eval.json"),
        serde_json::to_string_pretty(&rows)?.as_bytes(),
    )?;
    Ok(())
}
