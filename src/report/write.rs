//! Writing an evaluation's or a sweep's outputs into a results folder.

use super::plot::{Bar, Series, bars, lines};
use super::table::{table1, time_split};
use crate::eval::episodes::EvalRun;
use crate::eval::metrics::{Metrics, Spread};
use crate::util::fsx::write_atomic;
use anyhow::Result;
use std::path::Path;

/// The git revision of the working tree, when there is one, with "-dirty" when the tree
/// differs from it outside results/ (so a result's header says whether its code was committed;
/// the run's own outputs do not count).
pub fn git_revision() -> String {
    let git = |args: &[&str]| {
        std::process::Command::new("git")
            .args(args)
            .output()
            .ok()
            .filter(|o| o.status.success())
            .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
    };
    match git(&["rev-parse", "--short", "HEAD"]) {
        None => "unknown".into(),
        Some(rev) => match git(&[
            "status",
            "--porcelain",
            "--untracked-files=no",
            "--",
            ".",
            ":(exclude)results",
        ]) {
            Some(s) if !s.is_empty() => format!("{rev}-dirty"),
            _ => rev,
        },
    }
}

/// Adds the per-kernel section to table.md (written by `write_eval`) and, when it was
/// measured, writes it to kernels.md; `Err` is a profiling failure, kept as a warning.
pub fn write_kernels(dir: &Path, profile: &Result<String>) -> Result<()> {
    let section = match profile {
        Ok(k) => {
            write_atomic(&dir.join("kernels.md"), k.as_bytes())?;
            k.clone()
        }
        Err(e) => {
            format!("Per-kernel GPU time\n\nWarning: not measured; profiling failed: {e:#}\n")
        }
    };
    let table = std::fs::read_to_string(dir.join("table.md"))?;
    write_atomic(
        &dir.join("table.md"),
        format!("{table}\n### {section}").as_bytes(),
    )
}

/// table.md, metrics.json, the Figure 2 bar chart and the trace.
/// `seed` keys the paired bootstrap.
pub fn write_eval(
    dir: &Path,
    header: &str,
    results: &[(EvalRun, Metrics)],
    seed: u64,
) -> Result<()> {
    let owned: Vec<Metrics> = results.iter().map(|(_, m)| m.clone()).collect();
    let runs: Vec<&EvalRun> = results.iter().map(|(r, _)| r).collect();
    let paired = crate::eval::paired::all_pairs(&runs, seed);
    let md = format!(
        "{header}\n\n{}\n{}\n### Where the time went\n\n{}",
        table1(&owned),
        crate::eval::paired::markdown(&paired),
        time_split(&owned)
    );
    write_atomic(&dir.join("table.md"), md.as_bytes())?;
    let json = serde_json::json!({"planners": owned, "paired": paired});
    write_atomic(
        &dir.join("metrics.json"),
        serde_json::to_string_pretty(&json)?.as_bytes(),
    )?;
    let b: Vec<Bar> = owned
        .iter()
        .map(|m| Bar {
            name: m.planner.clone(),
            value: m.length.mean,
            lo: m.length.ci95.0,
            hi: m.length.ci95.1,
        })
        .collect();
    bars(
        &dir.join("fig2_mean_length.svg"),
        "Mean trajectory length (95% CI)",
        "steps",
        &b,
    )?;
    if let Some(t) = results.iter().find_map(|(r, _)| r.trace.as_ref()) {
        write_atomic(&dir.join("trace.json"), t.as_bytes())?;
    }
    let episodes: Vec<_> = results
        .iter()
        .map(|(r, _)| (&r.planner, &r.episodes))
        .collect();
    write_atomic(
        &dir.join("episodes.json"),
        serde_json::to_string(&episodes)?.as_bytes(),
    )?;
    Ok(())
}

fn series(
    name: &str,
    runs: &[Metrics],
    x: impl Fn(&Metrics) -> f64,
    y: impl Fn(&Metrics) -> f64,
) -> Series {
    Series::new(name, runs.iter().map(|m| (x(m), y(m))).collect())
}

/// A series of a metric's means with their percentile CIs as whiskers.
fn with_ci(
    name: &str,
    runs: &[Metrics],
    x: impl Fn(&Metrics) -> f64,
    y: impl Fn(&Metrics) -> &Spread,
) -> Series {
    Series {
        name: name.into(),
        points: runs.iter().map(|m| (x(m), y(m).mean)).collect(),
        whiskers: runs.iter().map(|m| y(m).ci95).collect(),
    }
}

/// Figure 3 (length, reward, collision rate against epsilon), the collision-vs-NFE Pareto plot
/// of adaptive against fixed-interval (and the warm-start grid's runs, when there are any),
/// and NFE against wall-clock.
pub fn write_sweep(
    dir: &Path,
    eps: &[f32],
    (adaptive, fixed): (&[Metrics], &[Metrics]),
    warm: &[Metrics],
) -> Result<()> {
    let e = |i: usize| eps[i] as f64;
    let idx: Vec<usize> = (0..adaptive.len().min(eps.len())).collect();
    let by_eps = |name: &str, f: &dyn Fn(&Metrics) -> &Spread| Series {
        name: name.into(),
        points: idx.iter().map(|&i| (e(i), f(&adaptive[i]).mean)).collect(),
        whiskers: idx.iter().map(|&i| f(&adaptive[i]).ci95).collect(),
    };
    lines(
        &dir.join("fig3_length.svg"),
        "Mean trajectory length vs epsilon",
        "epsilon (nats)",
        "steps",
        &[by_eps("adaptive", &|m| &m.length)],
        false,
    )?;
    lines(
        &dir.join("fig3_reward.svg"),
        "Mean reward vs epsilon",
        "epsilon (nats)",
        "episode reward",
        &[by_eps("adaptive", &|m| &m.reward)],
        false,
    )?;
    lines(
        &dir.join("fig3_collision.svg"),
        "Collision rate vs epsilon",
        "epsilon (nats)",
        "collision rate",
        &[by_eps("adaptive", &|m| &m.collision_rate)],
        false,
    )?;
    let by_nfe = |name: &str, runs: &[Metrics]| {
        with_ci(name, runs, |m| m.nfe_per_step, |m| &m.collision_rate)
    };
    let mut pareto = vec![
        by_nfe("adaptive (epsilon grid)", adaptive),
        by_nfe("fixed interval (k grid)", fixed),
    ];
    // The warm grid alternates continuous and adaptive, cold first, then by k_w; each
    // series is drawn in order of its cost.
    for (name, first) in [
        ("continuous (k_w grid, cold)", 0),
        ("adaptive (k_w grid, cold)", 1),
    ] {
        let mut runs: Vec<Metrics> = warm.iter().skip(first).step_by(2).cloned().collect();
        runs.sort_by(|a, b| a.nfe_per_step.total_cmp(&b.nfe_per_step));
        if !runs.is_empty() {
            pareto.push(by_nfe(name, &runs));
        }
    }
    lines(
        &dir.join("pareto_collision_nfe.svg"),
        "Collision rate vs NFE per step",
        "U-Net forwards per env step",
        "collision rate",
        &pareto,
        false,
    )?;
    let all: Vec<Metrics> = adaptive.iter().chain(fixed).chain(warm).cloned().collect();
    lines(
        &dir.join("nfe_wallclock.svg"),
        "NFE vs wall-clock",
        "U-Net forwards per env step",
        "wall-clock ms per env step",
        &[series(
            "all sweep runs",
            &all,
            |m| m.nfe_per_step,
            |m| m.wall_ms_per_step,
        )],
        true,
    )?;
    let mut md = String::from("## Epsilon sweep (adaptive)\n\n");
    md += &table1(adaptive);
    md += "\n## Fixed-interval sweep\n\n";
    md += &table1(fixed);
    if !warm.is_empty() {
        md += "\n## Warm-start sweep (continuous and adaptive, cold then by k_w)\n\n";
        md += &table1(warm);
    }
    write_atomic(&dir.join("sweep.md"), md.as_bytes())?;
    let json =
        serde_json::json!({"epsilons": eps, "adaptive": adaptive, "fixed": fixed, "warm": warm});
    write_atomic(
        &dir.join("sweep.json"),
        serde_json::to_string_pretty(&json)?.as_bytes(),
    )
}
