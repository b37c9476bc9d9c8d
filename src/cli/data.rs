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
        DataCommand::Gen(a) => {
            let cfg = a.run.cfg.load()?;
            let run = a.run.dirs(&cfg, None);
            crate::pipeline::dataset::generate_dataset(&cfg, &run, a.policy.as_deref())
        }
    }
}
