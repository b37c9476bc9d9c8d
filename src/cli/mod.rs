//! The command line: argument types and one handler per subcommand group.

mod bench;
mod check;
mod data;
mod diffusion;
mod ensemble;
mod evaluate;
mod expert;
mod info;
pub mod reference;
mod render;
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
    /// Override one key, e.g. `--set eval.episodes=8` (repeatable).
    #[arg(long = "set", value_name = "SECTION.KEY=VALUE")]
    pub sets: Vec<String>,
}

impl ConfigArgs {
    pub fn load(&self) -> Result<crate::config::Config> {
        crate::config::Config::load(self.config.as_deref(), &self.sets)
    }
}

/// A config plus the run folder every stage reads from and writes to.
#[derive(Args, Debug, Clone, Default)]
pub struct RunArgs {
    #[command(flatten)]
    pub cfg: ConfigArgs,
    /// Run folder for models and data (default: runs/<name>).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

impl RunArgs {
    /// The run's folders: `--out` (default runs/<name>) and `results` (default results/<name>).
    pub fn dirs(
        &self,
        cfg: &crate::config::Config,
        results: Option<&std::path::Path>,
    ) -> crate::pipeline::RunDir {
        crate::pipeline::RunDir::for_config(cfg, self.out.as_deref(), results)
    }
}

#[derive(Subcommand, Debug)]
pub enum TrainCommand {
    /// PPO expert on the configured environment.
    Expert(RunArgs),
    /// The inverse-dynamics action ensemble on the dataset.
    Ensemble(RunArgs),
    /// The behaviour-cloning baseline policy (the `bc` planner) on the dataset.
    Bc(RunArgs),
    /// The diffusion planner (DDPM over dataset windows).
    Diffusion(diffusion::TrainDiffusionArgs),
}

#[derive(Subcommand, Debug)]
pub enum EvalCommand {
    /// The expert against random and always-IDLE policies.
    Expert(expert::EvalExpertArgs),
    /// The planners side by side (the paper's Table 1 and Figure 2).
    Planners(evaluate::EvalArgs),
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
    /// Train a stage's model.
    #[command(subcommand)]
    Train(TrainCommand),
    /// Evaluate a policy or the planners.
    #[command(subcommand)]
    Eval(EvalCommand),
    /// Make or inspect the offline dataset.
    #[command(subcommand)]
    Data(data::DataCommand),
    /// Draw a batch of plans with the trained diffusion model.
    Sample(diffusion::SampleArgs),
    /// Epsilon and fixed-interval grids (Figure 3, Pareto and NFE-vs-wall-clock plots).
    Sweep(evaluate::EvalArgs),
    /// Combine sharded `eval planners` / `sweep` partial results into one report.
    Merge(evaluate::MergeArgs),
    /// Paired differences between two evaluations of the same seeded episodes (an ablation
    /// against its baseline), or between two planners of one.
    Compare(evaluate::CompareArgs),
    /// The whole pipeline, skipping stages whose outputs match the config.
    Run(evaluate::EvalArgs),
    /// Benchmarks beside highway-env and PyTorch (results/bench.md, bench.json).
    #[command(subcommand)]
    Bench(bench::BenchCommand),
    /// Draw an episode of a trained planner (docs/render.md).
    #[command(subcommand)]
    Render(render::RenderCommand),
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
        Command::Train(TrainCommand::Expert(a)) => expert::train(&a),
        Command::Train(TrainCommand::Ensemble(a)) => ensemble::run(&a),
        Command::Train(TrainCommand::Bc(a)) => ensemble::run_bc(&a),
        Command::Eval(EvalCommand::Expert(a)) => expert::eval(&a),
        Command::Eval(EvalCommand::Planners(a)) => evaluate::eval(&a),
        Command::Train(TrainCommand::Diffusion(a)) => diffusion::train(&a),
        Command::Sample(a) => diffusion::sample(&a),
        Command::Sweep(a) => evaluate::sweep(&a),
        Command::Merge(a) => evaluate::merge(&a),
        Command::Compare(a) => evaluate::compare(&a),
        Command::Run(a) => evaluate::run(&a),
        Command::Data(c) => data::run(&c),
        Command::Bench(c) => bench::run(&c),
        Command::Render(c) => render::run(&c),
    }
}
