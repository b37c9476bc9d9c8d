//! `adaplan bench all`: every case family in turn, the Python side in one worker process.

use super::plan::{Plan, Size};
use super::py::PyWorker;
use super::report::{self, Report};
use super::{ensemble, eval, sim, unet};
use crate::gpu::GpuContext;
use crate::gpu::context::describe;
use anyhow::{Context, Result, bail};
use std::path::{Path, PathBuf};

/// The case families, in the order they run without `--only` (with it: the order given).
pub const FAMILIES: [&str; 4] = ["sim", "ensemble", "unet", "eval"];

pub struct Options {
    /// Tiny shapes (a smoke run of every case).
    pub small: bool,
    /// The Python side's command (program, then arguments); None runs adaplan alone.
    pub python: Option<Vec<String>>,
    /// Families to run (empty: all).
    pub only: Vec<String>,
    /// Where PyTorch runs: "cpu", or "cuda" on a machine whose Python has it.
    pub torch_device: String,
    /// PyTorch's CPU threads (None: its default, one per core).
    pub torch_threads: Option<usize>,
    /// Overrides the plan's number of timed repetitions.
    pub reps: Option<usize>,
    pub seed: u64,
    /// The U-Net cases at this config's sizes (`-c`), with its path; None: the size class's.
    pub unet_config: Option<(crate::config::Config, String)>,
    /// The command line, for the report.
    pub command: String,
    /// Where checkpoints and inputs shared with the Python side go (removed afterwards).
    pub work: PathBuf,
    /// Where the report is rewritten after every family, so a run killed part-way keeps the
    /// rows it measured.
    pub out: Option<PathBuf>,
}

/// The config the end-to-end family trains and evaluates (toy sizes, minutes on 2 cores).
const E2E_CONFIG: &str = "configs/ci.toml";

/// What the report says is missing.
fn omitted(wanted: &dyn Fn(&str) -> bool) -> Vec<String> {
    let mut v = vec![
        "end to end beside a reference: the repository has no Python version of the whole \
         planning loop (simulator, gate, sampler, planners) to time against, so the \
         end-to-end rows are adaplan's alone"
            .to_string(),
    ];
    if !wanted("eval") {
        v.push(format!(
            "end to end (`adaplan eval` per planner per 1000 env steps): not run here \
             (`--only`); it trains every stage on {E2E_CONFIG} first"
        ));
    } else {
        v.push(format!(
            "end to end at the paper's sizes: the rows use {E2E_CONFIG}'s toy models (trained \
             for seconds), so they time the loop's machinery, not a paper-sized U-Net"
        ));
    }
    v
}

/// Every family on the first of `lanes`; the U-Net cases on two lanes too where there is a
/// second.
pub fn run_all(lanes: &[&GpuContext], o: &Options) -> Result<Report> {
    let Some(&ctx) = lanes.first() else {
        bail!("bench: no GPU context");
    };
    for f in &o.only {
        if !FAMILIES.contains(&f.as_str()) {
            bail!("--only {f}: unknown case family, expected one of {FAMILIES:?}");
        }
    }
    let wanted = |f: &str| o.only.is_empty() || o.only.iter().any(|x| x == f);
    let size = if o.small {
        Size::Small
    } else if ctx.is_software() {
        Size::Software
    } else {
        Size::Gpu
    };
    let mut plan = Plan::new(size);
    if let Some((cfg, source)) = &o.unet_config {
        plan = plan.with_config(cfg, source);
    }
    if let Some(r) = o.reps {
        plan.reps = r;
    }
    let (mut py, reference) = match &o.python {
        None => (None, Err("--no-python".to_string())),
        Some(cmd) => match PyWorker::start(&cmd[0], &cmd[1..]) {
            Ok(mut w) => {
                w.defaults
                    .insert("device".into(), o.torch_device.clone().into());
                let mut v = w.versions.clone();
                v["device"] = o.torch_device.clone().into();
                if let Some(t) = o.torch_threads {
                    w.defaults.insert("threads".into(), t.into());
                    v["torch_threads"] = t.into();
                }
                (Some(w), Ok(v))
            }
            Err(e) => {
                eprintln!("bench: running adaplan alone: {e:#}");
                (None, Err(format!("{e:#}")))
            }
        },
    };
    std::fs::create_dir_all(&o.work).with_context(|| format!("creating {}", o.work.display()))?;
    let families: Vec<&str> = if o.only.is_empty() {
        FAMILIES.to_vec()
    } else {
        o.only.iter().map(String::as_str).collect()
    };
    let mut report = Report {
        command: o.command.clone(),
        date_utc: String::new(),
        adapter: describe(&ctx.info),
        software_adapter: ctx.is_software(),
        cpu: report::cpu_name(),
        cores: std::thread::available_parallelism().map_or(1, |n| n.get()),
        size,
        sizes_note: plan.note.clone(),
        reps: plan.reps,
        warmup: plan.warmup,
        reference,
        load_average: [report::load_average(), 0.0],
        fma_gflops: None,
        rows: Vec::new(),
        omitted: omitted(&wanted),
    };
    if families.iter().any(|f| ["unet", "ensemble"].contains(f)) {
        eprintln!("bench: the adapter's FMA rates ...");
        // the rates frame the rows; an adapter the probe cannot run still gets its rows
        report.fma_gflops = super::probe::measure(ctx)
            .map_err(|e| eprintln!("bench: no FMA rates: {e:#}"))
            .ok();
    }
    for fam in families {
        eprintln!("bench: {fam} ...");
        let new = match fam {
            "sim" => sim::rows(&plan, py.as_mut(), o.seed),
            "ensemble" => ensemble::rows(ctx, &plan, py.as_mut(), &o.work, o.seed),
            "unet" => unet::rows(
                ctx,
                lanes.get(1).copied(),
                &plan,
                py.as_mut(),
                &o.work,
                o.seed,
            ),
            _ => eval::rows(&o.work, Path::new(E2E_CONFIG)),
        };
        // A family that fails is reported and the next one runs.
        let new = new.unwrap_or_else(|e| {
            eprintln!("bench: {fam} failed: {e:#}");
            report.omitted.push(format!("{fam}: failed: {e:#}"));
            Vec::new()
        });
        for r in &new {
            eprintln!(
                "bench:   {}: {}: adaplan {:.4} s{}",
                r.family,
                r.case,
                r.adaplan.timing.median_s,
                r.reference.as_ref().map_or(String::new(), |s| format!(
                    ", reference {:.4} s",
                    s.timing.median_s
                ))
            );
        }
        report.rows.extend(new);
        stamp(&mut report);
        if let Some(dir) = &o.out {
            report.write(dir)?;
        }
    }
    drop(py);
    let _ = std::fs::remove_dir_all(&o.work);
    stamp(&mut report);
    Ok(report)
}

/// The report's date and closing load average, as of now.
fn stamp(r: &mut Report) {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    r.date_utc = report::utc(secs);
    r.load_average[1] = report::load_average();
}
