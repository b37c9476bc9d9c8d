//! `adaplan bench all`: adaplan beside highway-env and PyTorch, written to results/bench.md and
//! bench.json.

use crate::bench::run::{self, Options};
use crate::gpu::GpuContext;
use anyhow::Result;
use clap::{Args, Subcommand};
use std::path::PathBuf;

#[derive(Subcommand, Debug)]
pub enum BenchCommand {
    /// Every case, adaplan and (where Python is available) the reference side, alternating.
    All(AllArgs),
    /// Per-kernel GPU time of one U-Net training step and one sampling call.
    Kernels(KernelArgs),
}

#[derive(Args, Debug)]
pub struct KernelArgs {
    /// U-Net base width (128 is the paper's).
    #[arg(long, default_value_t = 32)]
    pub dim: usize,
    /// Width multipliers, comma-separated.
    #[arg(long, default_value = "1,2,4", value_delimiter = ',')]
    pub mults: Vec<usize>,
    #[arg(long, default_value_t = 16)]
    pub horizon: usize,
    #[arg(long, default_value_t = 8)]
    pub batch: usize,
    /// Diffusion steps of the sampling call.
    #[arg(long, default_value_t = 10)]
    pub k: usize,
    /// Run each conv family's fixed default instead of timing its variants.
    #[arg(long)]
    pub no_tune: bool,
    /// Skip the baseline side (the first conv kernels, shaders with loop counters).
    #[arg(long)]
    pub no_baseline: bool,
    /// Write the report here as well as printing it.
    #[arg(long)]
    pub out: Option<PathBuf>,
}

fn kernels(a: &KernelArgs) -> Result<()> {
    let unet = crate::nn::unet::UnetConfig {
        obs_dim: 25,
        dim: a.dim,
        dim_mults: a.mults.clone(),
        horizon: a.horizon,
        returns_condition: true,
        kernel_size: crate::nn::unet::KERNEL,
        n_groups: crate::nn::unet::GROUPS,
    };
    unet.validate()?;
    let ctx = GpuContext::new(&crate::gpu::GpuOptions {
        autotune: !a.no_tune,
        ..Default::default()
    })?;
    let kb = crate::bench::kernels::KernelBench {
        unet,
        batch: a.batch,
        k: a.k,
        baseline: !a.no_baseline,
    };
    let md = crate::bench::kernels::run(&ctx, &kb)?;
    print!("{md}");
    if let Some(p) = &a.out {
        crate::util::fsx::write_atomic(p, md.as_bytes())?;
    }
    Ok(())
}

#[derive(Args, Debug)]
pub struct AllArgs {
    /// Tiny shapes: every case end to end in about a minute (also on a software adapter).
    #[arg(long)]
    pub small: bool,
    /// Folder for bench.md and bench.json.
    #[arg(long, default_value = "results")]
    pub out: PathBuf,
    /// Interpreter for bench/worker.py (which makes or reuses bench/.venv on first use).
    #[arg(long, default_value = "python3")]
    pub python: String,
    /// Run adaplan's side only.
    #[arg(long)]
    pub no_python: bool,
    /// Where PyTorch runs: cpu, or cuda (a GPU machine whose Python has CUDA).
    #[arg(long, default_value = "cpu")]
    pub torch_device: String,
    /// PyTorch's CPU threads (default: its own, one per core). On cores shared with other
    /// work, 1 avoids its threads waiting on each other at every operation.
    #[arg(long)]
    pub torch_threads: Option<usize>,
    /// Only these case families (repeatable), in the order given: sim, ensemble, unet, eval.
    #[arg(long)]
    pub only: Vec<String>,
    /// Timed repetitions per side (default: 5 on a GPU, 3 on a software adapter, 2 with --small).
    #[arg(long)]
    pub reps: Option<usize>,
    /// Seed of every weight, input and action stream.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[command(flatten)]
    pub cfg: super::ConfigArgs,
}

pub fn run(c: &BenchCommand) -> Result<()> {
    let a = match c {
        BenchCommand::All(a) => a,
        BenchCommand::Kernels(k) => return kernels(k),
    };
    let cfg = a.cfg.load()?;
    // a second lane times the U-Net cases on two contexts too (`gpu.lanes`)
    let lanes = cfg.gpu.lanes();
    let lanes = lanes.all()?;
    // bench/worker.py next to the working directory's checkout, where the command is run from
    let worker = PathBuf::from("bench").join("worker.py");
    let python = (!a.no_python).then(|| vec![a.python.clone(), worker.display().to_string()]);
    let opts = Options {
        small: a.small,
        python,
        only: a.only.clone(),
        torch_device: a.torch_device.clone(),
        torch_threads: a.torch_threads,
        reps: a.reps,
        seed: a.seed,
        unet_config: a
            .cfg
            .config
            .as_ref()
            .map(|p| (cfg.clone(), p.display().to_string())),
        command: std::env::args().collect::<Vec<_>>().join(" "),
        work: std::env::temp_dir().join(format!("adaplan-bench-{}", std::process::id())),
        out: Some(a.out.clone()),
    };
    let report = run::run_all(&lanes, &opts)?;
    report.write(&a.out)?;
    print!("{}", report.markdown());
    eprintln!(
        "bench: wrote {} and {}",
        a.out.join("bench.md").display(),
        a.out.join("bench.json").display()
    );
    Ok(())
}
