//! `adaplan data gen` and `adaplan data info`.

use super::RunArgs;
use crate::data::dataset::Dataset;
use crate::data::generate::{Acting, generate};
use crate::data::normalizer::Normalizer;
use crate::expert::env::highway_envs;
use crate::expert::policy::Policy;
use crate::expert::train::ExpertPaths;
use anyhow::Result;
use clap::{Args, Subcommand};
use std::path::PathBuf;

#[derive(Subcommand, Debug)]
pub enum DataCommand {
    /// Roll the expert until the dataset holds `data.steps` transitions; fit the normaliser.
    Gen(GenArgs),
    /// Counts, episode lengths, action frequencies and returns of a dataset file.
    Info { file: PathBuf },
}

#[derive(Args, Debug)]
pub struct GenArgs {
    #[command(flatten)]
    pub run: RunArgs,
    /// Policy checkpoint (default: <run dir>/expert/policy.safetensors).
    #[arg(long)]
    pub policy: Option<PathBuf>,
}

pub fn run(c: &DataCommand) -> Result<()> {
    match c {
        DataCommand::Info { file } => {
            print!("{}", Dataset::load(file)?.summary());
            Ok(())
        }
        DataCommand::Gen(a) => gen_dataset(a),
    }
}

fn gen_dataset(a: &GenArgs) -> Result<()> {
    let cfg = a.run.cfg.load()?;
    let dir = a.run.run_dir(&cfg);
    gen_stage(&cfg, &dir, a.policy.as_deref())
}

/// Rolls the expert into the run's dataset and fits the normaliser; shared with `adaplan run`.
pub fn gen_stage(
    cfg: &crate::config::Config,
    dir: &std::path::Path,
    policy: Option<&std::path::Path>,
) -> Result<()> {
    let policy = Policy::load(policy.unwrap_or(&ExpertPaths::new(dir).policy()))?;
    let d = &cfg.data;
    let bar = super::progress(d.steps as u64, "dataset");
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
    let paths = crate::data::DataPaths::new(dir);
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
