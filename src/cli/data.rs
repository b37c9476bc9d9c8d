//! `adaplan data gen` and `adaplan data info`.

use super::RunArgs;
use crate::data::dataset::Dataset;
use anyhow::Result;
use clap::{Args, Subcommand};
use std::path::PathBuf;

#[derive(Subcommand, Debug)]
pub enum DataCommand {
    /// Roll the expert until the dataset holds `data.steps` transitions; fit the normaliser.
    Gen(GenArgs),
    /// Counts, episode lengths, action frequencies and returns of a dataset file.
    Info { file: PathBuf },
    /// The data policy drawn twice: how far two of its draws from one simulator state land
    /// apart, beside "nothing moves" (needs the run's expert and normaliser); writes
    /// <results>/spread.json and prints the table.
    Spread(SpreadArgs),
}

#[derive(Args, Debug)]
pub struct SpreadArgs {
    #[command(flatten)]
    pub run: RunArgs,
    /// Results folder for spread.json (default: results/<name>).
    #[arg(long)]
    pub results: Option<PathBuf>,
    /// New episodes to branch in (default: `eval.spread_episodes`, or 32 where that is 0).
    #[arg(long)]
    pub episodes: Option<usize>,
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
        DataCommand::Spread(a) => {
            let mut cfg = a.run.cfg.load()?;
            let e = &mut cfg.eval;
            e.spread_episodes = a.episodes.unwrap_or(match e.spread_episodes {
                0 => 32,
                n => n,
            });
            cfg.validate()?;
            let run = a.run.dirs(&cfg, a.results.as_deref());
            let s = crate::pipeline::dataset::data_spread(&cfg, &run)?;
            std::fs::create_dir_all(&run.results)?;
            let path = run.results.join("spread.json");
            crate::util::fsx::write_atomic(&path, serde_json::to_string_pretty(&s)?.as_bytes())?;
            print!("{}", s.markdown());
            println!("wrote {}", path.display());
            Ok(())
        }
        DataCommand::Gen(a) => {
            let cfg = a.run.cfg.load()?;
            let run = a.run.dirs(&cfg, None);
            crate::pipeline::dataset::generate_dataset(&cfg, &run, a.policy.as_deref())
        }
    }
}
