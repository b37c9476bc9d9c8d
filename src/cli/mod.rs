//! The command line: argument types and one handler per subcommand group.

mod bench;
mod check;
mod info;
mod sim;
mod sim_bench;

use anyhow::Result;
use clap::{Args, Parser, Subcommand};
use std::path::PathBuf;

#[derive(Parser, Debug)]
#[command(
    name = "adaplan",
    version,
    about = "Uncertainty-adaptive diffusion planning on the GPU"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

/// `--config FILE` and repeated `--set section.key=value`.
#[derive(Args, Debug, Clone, Default)]
pub struct ConfigArgs {
    /// TOML experiment config (see configs/); defaults apply where it is silent.
    #[arg(long, short)]
    pub config: Option<PathBuf>,
    /// Override one key, e.g. `--set gpu.profile=true` (repeatable).
    #[arg(long = "set", value_name = "SECTION.KEY=VALUE")]
    pub sets: Vec<String>,
}

impl ConfigArgs {
    pub fn load(&self) -> Result<crate::config::Config> {
        crate::config::Config::load(self.config.as_deref(), &self.sets)
    }
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Print the GPU adapter in use, its limits and the features requested.
    Info(info::InfoArgs),
    /// Print the resolved config (file + overrides + defaults) as TOML.
    Config(ConfigArgs),
    /// The highway simulator: golden-trace replay, speed.
    #[command(subcommand)]
    Sim(sim::SimCommand),
    /// Benchmarks beside highway-env and PyTorch (results/bench.md, bench.json).
    #[command(subcommand)]
    Bench(bench::BenchCommand),
    /// Run reference fixtures (U-Net) on the adapter and compare with their float64 values.
    Check(check::CheckArgs),
}

pub fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Info(a) => info::run(&a),
        Command::Check(a) => check::run(&a),
        Command::Config(a) => {
            print!("{}", a.load()?.to_toml());
            Ok(())
        }
        Command::Sim(c) => sim::run(&c),
        Command::Bench(c) => bench::run(&c),
    }
}
