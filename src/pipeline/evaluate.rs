//! The evaluation stages: every configured planner over the seeded episodes (the paper's
//! Table 1, Figure 2, fidelity, the kernel profile), the epsilon and interval grids (Figure 3,
//! Pareto and NFE-vs-wall-clock plots), and the merge of sharded partial results.

use super::RunDir;
use crate::config::Config;
use crate::data::dataset::Dataset;
use crate::eval::episodes::EvalRun;
use crate::eval::fidelity::fidelity;
use crate::eval::metrics::Metrics;
use crate::eval::shard::{PARTIAL_FORMAT, Partial, Shard};
use crate::eval::suite::{self, Stack};
use crate::gpu::GpuContext;
use crate::plan::gate::Uncertainty;
use crate::plan::planner::{PlannerKind, PlannerSpec};
use crate::report::write::{git_revision, write_eval, write_kernels, write_sweep};
use anyhow::Result;
use std::path::{Path, PathBuf};

fn first<'a>(lanes: &[&'a GpuContext]) -> Result<&'a GpuContext> {
    lanes
        .first()
        .copied()
        .ok_or_else(|| anyhow::anyhow!("evaluation: no GPU context"))
}

/// The report's opening lines; `lanes` > 1 says the planners shared the cores.
fn header(cfg: &Config, lanes: &[&GpuContext], episodes: u64, what: &str) -> Result<String> {
    let ctx = first(lanes)?;
    let shared = match lanes.len() {
        1 => String::new(),
        n => format!(
            " Planners ran {n} at a time (`gpu.lanes`), so their wall-clock columns include time \
             shared with the planner beside; `--set gpu.lanes=1` times each alone."
        ),
    };
    Ok(format!(
        "# {what}: `{}`\n\n{episodes} episodes per planner on `{}` ({} lanes, {} vehicles, {} s), {} environments planned together; \
         U-Net dim {} mults {:?}, H {}, K {} ({:?}), ensemble M {} hidden {}; adapter {} ({:?}); git {}.",
        cfg.name,
        cfg.env.preset,
        cfg.env.lanes_count,
        cfg.env.vehicles_count,
        cfg.env.duration,
        cfg.eval.n_envs,
        cfg.diffusion.dim,
        cfg.diffusion.dim_mults,
        cfg.diffusion.horizon,
        cfg.diffusion.k,
        cfg.diffusion.sampler,
        cfg.ensemble.members,
        cfg.ensemble.hidden,
        ctx.info.name,
        ctx.info.backend,
        git_revision()
    ) + &shared)
}

/// The sweep's opening lines: `header`'s, with how its sampling calls used the lanes.
fn sweep_header(cfg: &Config, lanes: &[&GpuContext], episodes: u64) -> Result<String> {
    let head = header(cfg, &lanes[..lanes.len().min(1)], episodes, "Sweep")?;
    Ok(match lanes.len() {
        1 => head,
        n => format!(
            "{head} One planner at a time, each sampling call's rows shared over {n} lanes \
             (`gpu.lanes`)."
        ),
    })
}

/// One progress bar over the episodes of several planners, some of them at once.
struct PlannerTicks {
    bar: crate::util::progress::Progress,
    /// Episodes done by each planner so far.
    done: std::sync::Mutex<std::collections::HashMap<String, u64>>,
}

impl PlannerTicks {
    fn new(total: usize, what: &str) -> PlannerTicks {
        PlannerTicks {
            bar: crate::util::progress::Progress::new(total as u64, what),
            done: Default::default(),
        }
    }

    /// Planner `label` has finished `k` episodes.
    fn tick(&self, label: &str, k: usize) {
        let mut done = self.done.lock().unwrap();
        done.insert(label.to_string(), k as u64);
        self.bar.set_position(done.values().sum());
        self.bar.set_message(label.to_string());
    }
}

/// One job of the evaluation stage.
#[derive(Clone, Copy)]
enum Job {
    /// The planner of this index in `plan.planners`, over the stage's episodes.
    Planner(usize),
    Fidelity,
    Spread,
}

/// What a job made.
enum Done {
    Planner(Box<(EvalRun, Metrics)>),
    Fidelity(Box<crate::eval::fidelity::Fidelity>),
    Spread(Box<crate::data::spread::Spread>),
}

/// What the evaluation and the sweep must agree on across shards: the config and the models,
/// by content.
fn shard_key(cfg: &Config, run: &RunDir) -> Result<serde_json::Value> {
    use crate::util::digest::stage;
    Ok(serde_json::json!({
        "config": cfg.to_toml(),
        "diffusion": stage(&run.diffusion().dir)?,
        "ensemble": stage(&run.ensemble().dir)?,
        // Runs trained before the bc stage have no bc folder; their shards still agree.
        "bc": run.bc().dir.exists().then(|| stage(&run.bc().dir)).transpose()?,
    }))
}

/// A shard's partial result, with what the merge writes once per run taken from shard 0.
fn partial(
    stage: &str,
    (cfg, run): (&Config, &RunDir),
    shard: Shard,
    episodes: u64,
    header: String,
    runs: Vec<crate::eval::episodes::EvalRun>,
) -> Result<Partial> {
    Ok(Partial {
        format: PARTIAL_FORMAT,
        stage: stage.into(),
        shard,
        episodes,
        key: shard_key(cfg, run)?,
        git: git_revision(),
        seed: cfg.seed,
        header,
        files: vec![("config.resolved.toml".into(), cfg.to_toml())],
        kernels: None,
        epsilons: cfg.eval.sweep_epsilons.clone(),
        runs,
    })
}

/// Writes a shard's partial under `results/shards/` and says where.
fn save_partial(p: &Partial, results: &Path) -> Result<()> {
    let path = p.shard.path(results, &p.stage);
    p.write(&path)?;
    let s = p.shard;
    println!(
        "{} shard {}/{}: wrote {}",
        p.stage,
        s.index,
        s.count,
        path.display()
    );
    Ok(())
}

/// Runs every configured planner over `episodes` seeded episodes and writes the Table 1
/// report. With a shard, plays its block of the episodes and writes a partial result instead.
pub fn evaluate(
    lanes: &[&GpuContext],
    cfg: &Config,
    run: &RunDir,
    episodes: u64,
    shard: Option<Shard>,
) -> Result<()> {
    let results = &run.results;
    let ctx = first(lanes)?;
    let kinds = cfg.plan.kinds()?;
    suite::check_policies(&kinds, &run.models)?;
    let part = shard.unwrap_or(Shard::ALL);
    let range = part.episodes(episodes);
    // What is made once per run (fidelity, the kernel profile) is made by shard 0 only.
    let once = part.index == 0;
    let ds = match cfg.eval.fidelity_states > 0 && once {
        true => Some(Dataset::load(&run.data().dataset())?),
        false => None,
    };
    // The first planner (it records the trace) leads, then what is made once per run, then
    // the other planners: every job on whichever lane is free (src/gpu/lanes.rs).
    let mut jobs = vec![Job::Planner(0)];
    jobs.extend(ds.as_ref().map(|_| Job::Fidelity));
    jobs.extend((cfg.eval.spread_episodes > 0 && once).then_some(Job::Spread));
    jobs.extend((1..kinds.len()).map(Job::Planner));
    let ticks = PlannerTicks::new(range.clone().count() * kinds.len(), "eval");
    let done = crate::gpu::lanes::run(
        lanes,
        jobs.len(),
        |ctx| Stack::load(ctx, cfg, &run.models),
        |stack, i| {
            Ok(match jobs[i] {
                Job::Planner(p) => {
                    let spans = if p == 0 { cfg.eval.trace_spans } else { 0 };
                    let tick = |l: &str, k| ticks.tick(l, k);
                    Done::Planner(Box::new(stack.play(
                        cfg,
                        kinds[p],
                        range.clone(),
                        spans,
                        tick,
                    )?))
                }
                Job::Fidelity => {
                    let ds = ds.as_ref().expect("loaded for this job");
                    let n = cfg.eval.fidelity_states;
                    Done::Fidelity(Box::new(fidelity(stack, ds, cfg, n, false)?))
                }
                Job::Spread => Done::Spread(Box::new(super::dataset::data_spread(cfg, run)?)),
            })
        },
    )?;
    ticks.bar.finish_and_clear();
    std::fs::create_dir_all(results)?;
    let mut head = header(cfg, lanes, episodes, "Table 1")?;
    let (mut files, mut out) = (Vec::new(), Vec::new());
    // Results come in job order: the planners in theirs, fidelity before spread.
    for d in done {
        match d {
            Done::Planner(r) => out.push(*r),
            Done::Fidelity(f) => {
                files.push((
                    "fidelity.json".to_string(),
                    serde_json::to_string_pretty(&f)?,
                ));
                head = format!("{head}\n\n{}", f.markdown());
            }
            Done::Spread(s) => {
                files.push(("spread.json".to_string(), serde_json::to_string_pretty(&s)?));
                head = format!("{head}\n{}", s.markdown());
            }
        }
    }
    let profiled = || Stack::load(ctx, cfg, &run.models)?.kernel_profile(cfg.eval.n_envs.min(16));
    if let Some(shard) = shard {
        let mut p = partial("eval", (cfg, run), shard, episodes, head, Vec::new())?;
        if let Some(t) = out
            .iter()
            .find_map(|(r, _)| r.trace.clone())
            .filter(|_| once)
        {
            files.push(("trace.json".into(), t));
        }
        p.files.extend(files);
        p.runs = out.into_iter().map(|(r, _)| r).collect();
        if cfg.eval.kernel_profile && once {
            let profile = profiled();
            p.kernels = Some(profile.map_err(|e| format!("{e:#}")));
        }
        return save_partial(&p, results);
    }
    for (name, text) in &files {
        crate::util::fsx::write_atomic(&results.join(name), text.as_bytes())?;
    }
    cfg.write_resolved(results)?;
    write_eval(results, &head, &out, cfg.seed)?;
    // Profiling runs after everything else is written: its failure costs only its own table.
    if cfg.eval.kernel_profile {
        let profile = profiled();
        if let Err(e) = &profile {
            eprintln!("warning: kernel profile failed (the evaluation is written): {e:#}");
        }
        write_kernels(results, &profile)?;
    }
    print!("{}", std::fs::read_to_string(results.join("table.md"))?);
    Ok(())
}

/// The sweep's planners: the epsilon grid (adaptive, total entropy), the interval grid, and
/// with `plan.sweep_warm` the warm-start grid: continuous and adaptive (eps `plan.epsilon`)
/// cold, then both at each k_w (one candidate each). The epsilon and interval grids replan as
/// `plan.warm_start_steps` and `plan.candidates` say.
fn sweep_kinds(cfg: &Config) -> Vec<PlannerSpec> {
    let (e, plan) = (&cfg.eval, &cfg.plan);
    let grid =
        |kind| PlannerSpec::warm(kind, plan.warm_start_steps).with_candidates(plan.candidates);
    let adaptive = |epsilon| PlannerKind::Adaptive {
        epsilon,
        uncertainty: Uncertainty::Total,
    };
    let mut kinds: Vec<PlannerSpec> = e
        .sweep_epsilons
        .iter()
        .map(|&x| grid(adaptive(x)))
        .collect();
    kinds.extend(
        e.sweep_intervals
            .iter()
            .map(|&k| grid(PlannerKind::FixedInterval { k })),
    );
    if !plan.sweep_warm.is_empty() {
        for w in std::iter::once(0).chain(plan.sweep_warm.iter().copied()) {
            kinds.push(PlannerSpec::warm(PlannerKind::Continuous, w));
            kinds.push(PlannerSpec::warm(adaptive(plan.epsilon), w));
        }
    }
    kinds
}

/// Writes sweep.md, sweep.json and the figures from the grids' runs in `sweep_kinds` order.
fn write_sweep_report(
    results: &Path,
    (head, seed): (&str, u64),
    epsilons: &[f32],
    runs: Vec<(
        crate::eval::episodes::EvalRun,
        crate::eval::metrics::Metrics,
    )>,
) -> Result<()> {
    std::fs::create_dir_all(results)?;
    let n_adaptive = epsilons.len().min(runs.len());
    let is_fixed = |r: &crate::eval::episodes::EvalRun| {
        matches!(r.kind.kind, PlannerKind::FixedInterval { .. })
    };
    let n_fixed = runs[n_adaptive..]
        .iter()
        .take_while(|(r, _)| is_fixed(r))
        .count();
    let m: Vec<_> = runs.iter().map(|(_, m)| m.clone()).collect();
    let (am, rest) = m.split_at(n_adaptive);
    let (fm, wm) = rest.split_at(n_fixed);
    write_sweep(results, epsilons, (am, fm), wm)?;
    let mut body = std::fs::read_to_string(results.join("sweep.md"))?;
    if !wm.is_empty() {
        let warm: Vec<&crate::eval::episodes::EvalRun> = runs[n_adaptive + n_fixed..]
            .iter()
            .map(|(r, _)| r)
            .collect();
        body += &warm_pairs_markdown(&warm, seed);
    }
    crate::util::fsx::write_atomic(
        &results.join("sweep.md"),
        format!("{head}\n\n{body}").as_bytes(),
    )?;
    print!("{head}\n\n{body}");
    Ok(())
}

/// Each warm run paired against the cold run of its kind (the grid's first two runs).
fn warm_pairs_markdown(warm: &[&crate::eval::episodes::EvalRun], seed: u64) -> String {
    let mut pairs = Vec::new();
    for r in warm.iter().filter(|r| r.kind.warm_start_steps > 0) {
        let cold = warm
            .iter()
            .find(|c| c.kind.warm_start_steps == 0 && c.kind.kind == r.kind.kind);
        if let Some(c) = cold {
            pairs.extend(crate::eval::paired::pair(r, c, seed));
        }
    }
    format!(
        "\n## Warm starts against cold replans\n\n{}",
        crate::eval::paired::markdown(&pairs)
    )
}

/// The epsilon grid (adaptive, total entropy) and the interval grid (fixed) over `episodes`
/// seeded episodes, one planner at a time. With a shard, plays its block of the episodes and writes a partial result.
pub fn sweep(
    lanes: &[&GpuContext],
    cfg: &Config,
    run: &RunDir,
    episodes: u64,
    shard: Option<Shard>,
) -> Result<()> {
    let results = &run.results;
    // The sweep's product is its NFE against wall-clock figure, so each point is played alone,
    // its sampling calls shared over the lanes.
    let kinds = sweep_kinds(cfg);
    let range = shard.unwrap_or(Shard::ALL).episodes(episodes);
    let total = range.clone().count() * kinds.len();
    let ticks = PlannerTicks::new(total, "sweep");
    let runs = suite::evaluate_shared(lanes, cfg, &run.models, &kinds, range, |l, k| {
        ticks.tick(l, k)
    })?;
    ticks.bar.finish_and_clear();
    let head = sweep_header(cfg, lanes, episodes)?;
    if let Some(shard) = shard {
        let runs = runs.into_iter().map(|(r, _)| r).collect();
        let p = partial("sweep", (cfg, run), shard, episodes, head, runs)?;
        return save_partial(&p, results);
    }
    write_sweep_report(results, (&head, cfg.seed), &cfg.eval.sweep_epsilons, runs)
}

/// The shards' partials found under `dirs` into the report one unsharded run writes to
/// `results`.
pub fn merge(dirs: &[PathBuf], results: &Path) -> Result<()> {
    let files = crate::eval::shard::find(dirs)?;
    let mut parts = Vec::new();
    for f in &files {
        parts.push((f.clone(), Partial::read(f)?));
    }
    let mut merged = 0;
    for stage in ["eval", "sweep"] {
        if !parts.iter().any(|(_, p)| p.stage == stage) {
            continue;
        }
        let shards = crate::eval::shard::check(stage, parts.clone())?;
        let read: Vec<String> = files
            .iter()
            .zip(&parts)
            .filter(|(_, (_, p))| p.stage == stage)
            .map(|(f, _)| f.display().to_string())
            .collect();
        eprintln!(
            "merge: {stage}: {} shards: {}",
            shards.len(),
            read.join(", ")
        );
        let s0 = &shards[0];
        let runs: Vec<_> = crate::eval::shard::join_runs(&shards)?
            .into_iter()
            .map(|r| {
                let m = crate::eval::metrics::Metrics::from_run(&r, s0.seed);
                (r, m)
            })
            .collect();
        std::fs::create_dir_all(results)?;
        for (name, text) in &s0.files {
            crate::util::fsx::write_atomic(&results.join(name), text.as_bytes())?;
        }
        if stage == "eval" {
            write_eval(results, &s0.header, &runs, s0.seed)?;
            if let Some(k) = &s0.kernels {
                write_kernels(results, &k.clone().map_err(|e| anyhow::anyhow!(e)))?;
            }
            print!("{}", std::fs::read_to_string(results.join("table.md"))?);
        } else {
            write_sweep_report(results, (&s0.header, s0.seed), &s0.epsilons, runs)?;
        }
        merged += 1;
    }
    if merged == 0 {
        anyhow::bail!("merge: no shard partials under {dirs:?}");
    }
    Ok(())
}
