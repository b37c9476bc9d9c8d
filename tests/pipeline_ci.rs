//! The whole pipeline on configs/ci.toml (toy sizes, software adapter): every stage's outputs
//! exist, a second run skips every stage, a changed model is evaluated again, a changed
//! sampling key re-evaluates without retraining, results holding
//! another run's markers never make a run skip, and two runs with the same seed, on two GPU
//! lanes and on one, write byte-identical models, datasets and per-episode results.

mod common;

use adaplan::eval::shard::Shard;
use adaplan::pipeline::{self, RunDir};
use std::path::Path;

/// configs/ci.toml with two micro-batches a step (so that a second lane trains half of each
/// step) and `sets`.
fn config(sets: &[&str]) -> adaplan::config::Config {
    common::ci_config(&[&["diffusion.grad_accum=2"], sets].concat())
}

/// The whole pipeline on `lanes` GPU lanes (with two: the ensemble and bc beside the diffusion
/// training, its odd micro-batches on the second lane, the evaluation's jobs dealt to both);
/// the sharded evaluations below run on one.
fn pipeline_on(lanes: usize, out: &Path, results: &Path) {
    let cfg = config(&[&format!("gpu.lanes={lanes}")]);
    pipeline::run(&cfg, &RunDir::new(out, results), None).unwrap();
}

fn pipeline(out: &Path, results: &Path) {
    pipeline_on(2, out, results)
}

const ARTIFACTS: [&str; 7] = [
    "expert/policy.safetensors",
    "data/dataset.safetensors",
    "diffusion/model.safetensors",
    "diffusion/train_state.safetensors",
    "ensemble/ensemble.safetensors",
    "bc/bc.safetensors",
    "bc/report.json",
];

#[test]
fn ci_config_runs_end_to_end_deterministically() {
    let dir = tempfile::tempdir().unwrap();
    let (a, ra) = (dir.path().join("run-a"), dir.path().join("results-a"));
    let (b, rb) = (dir.path().join("run-b"), dir.path().join("results-b"));
    pipeline(&a, &ra);
    for f in ARTIFACTS {
        assert!(a.join(f).exists(), "{f} missing");
    }
    for f in [
        "table.md",
        "metrics.json",
        "sweep.md",
        "fig2_mean_length.svg",
        "fig2_mean_length.png",
        "fig3_length.svg",
        "fig3_length.png",
        "pareto_collision_nfe.svg",
        "nfe_wallclock.svg",
        "nfe_wallclock.png",
        "fidelity.json",
        "spread.json",
        "trace.json",
        "kernels.md",
        "config.resolved.toml",
    ] {
        assert!(ra.join(f).exists(), "results/{f} missing");
    }
    // the run record: each stage's time and the share of it spent tuning kernels
    let record = json(&ra.join("run.json"));
    for stage in ["expert", "dataset", "diffusion", "ensemble", "evaluation"] {
        let (t, k) = (&record["stage_s"][stage], &record["tuning_s"][stage]);
        assert!(t.as_f64().unwrap() > 0.0, "{stage}: {record}");
        assert!(
            (0.0..=t.as_f64().unwrap()).contains(&k.as_f64().unwrap()),
            "{stage}: {record}"
        );
    }
    let table = std::fs::read_to_string(ra.join("table.md")).unwrap();
    assert!(
        table.contains("### Planner fidelity (256 dataset states, 8 plans each)"),
        "{table}"
    );
    // the data policy drawn twice: 2 episodes of 2 copies, rows for every feature group
    let spread = json(&ra.join("spread.json"));
    assert_eq!(spread["branches"], 2, "{spread}");
    assert!(spread["states"].as_u64().unwrap() >= 2, "{spread}");
    assert!(
        table.contains("### The data policy drawn twice ("),
        "{table}"
    );
    assert!(table.contains("| ego row |"), "{table}");
    // Every pair of the 6 planners (bc among them), in 3 metrics, over the shared episodes.
    let paired = &json(&ra.join("metrics.json"))["paired"];
    assert_eq!(paired.as_array().unwrap().len(), 15 * 4, "{paired}");
    assert!(
        table.contains("| continuous | no-replan | 6 |"),
        "paired row missing: {table}"
    );
    for p in [
        "continuous",
        "no-replan",
        "adaptive(eps=0.1)",
        "fixed(k=3)",
        "epistemic(eps=0.1)",
        "bc",
    ] {
        assert!(
            table.contains(&format!("| {p} |")),
            "{p} missing from table.md"
        );
        // Figure 2 names every bar (plotters writes a text element's content on its own line)
        let fig2 = std::fs::read_to_string(ra.join("fig2_mean_length.svg")).unwrap();
        assert!(
            fig2.contains(&format!("\n{p}\n</text>")),
            "{p} not named in Figure 2"
        );
    }
    // Up to date: the second run skips everything and changes nothing.
    let before = std::fs::metadata(a.join("data/dataset.safetensors"))
        .unwrap()
        .modified()
        .unwrap();
    let t0 = std::time::Instant::now();
    pipeline(&a, &ra);
    assert!(t0.elapsed().as_secs_f64() < 5.0, "second run redid work");
    assert_eq!(
        before,
        std::fs::metadata(a.join("data/dataset.safetensors"))
            .unwrap()
            .modified()
            .unwrap()
    );
    let episodes_a = std::fs::read(ra.join("episodes.json")).unwrap();
    sharded_matches_unsharded(&a, &ra, &dir.path().join("sharded"));
    // One changed byte in the model: the evaluation and the sweep rerun, training does not.
    let model = a.join("diffusion/model.safetensors");
    let mut bytes = std::fs::read(&model).unwrap();
    let last = bytes.len() - 1;
    bytes[last] ^= 1;
    std::fs::write(&model, &bytes).unwrap();
    let eval_marker = a.join("stages/evaluation.json");
    let before_eval = mtime(&eval_marker);
    pipeline(&a, &ra);
    assert_ne!(
        before_eval,
        mtime(&eval_marker),
        "a changed model was not evaluated"
    );
    assert_eq!(before, mtime(&a.join("data/dataset.safetensors")));
    // ... and a rerun right after skips everything again.
    let t0 = std::time::Instant::now();
    pipeline(&a, &ra);
    assert!(t0.elapsed().as_secs_f64() < 5.0, "third run redid work");
    assert_eq!(
        mtime(&eval_marker),
        mtime(&a.join("stages/evaluation.json"))
    );
    // A sampling-only key changed (w 0): the models stay, the evaluation is new.
    let trained = mtime(&a.join("diffusion/train_state.safetensors"));
    let rg = dir.path().join("results-w0");
    let cfg = config(&["diffusion.guidance=0"]);
    pipeline::run(&cfg, &RunDir::new(&a, &rg), None).unwrap();
    assert_eq!(
        trained,
        mtime(&a.join("diffusion/train_state.safetensors")),
        "a sampling key retrained the planner"
    );
    assert!(rg.join("episodes.json").exists(), "w 0 was not evaluated");
    // Same seed, fresh run folder, results folder holding the earlier run's markers (as a
    // fresh clone holds committed results), one lane: everything runs, one stage after the
    // other, and writes the same bytes.
    copy_dir(&ra, &rb);
    pipeline_on(1, &b, &rb);
    assert!(
        b.join("stages/evaluation.json").exists(),
        "evaluation skipped"
    );
    assert!(b.join("stages/sweep.json").exists(), "sweep skipped");
    for f in ARTIFACTS {
        let same = std::fs::read(a.join(f)).unwrap() == std::fs::read(b.join(f)).unwrap();
        assert!(
            same || f.starts_with("diffusion/model"),
            "{f} differs between runs"
        );
    }
    let same = episodes_a == std::fs::read(rb.join("episodes.json")).unwrap();
    assert!(same, "per-episode results differ between runs");
    // The record beside the results names the models by digest.
    let record = std::fs::read_to_string(rb.join("eval/stage.json")).unwrap();
    assert!(
        record.contains("\"diffusion\"") && record.contains("\"models\""),
        "{record}"
    );
}

/// Metrics rows without what depends on the clock or on which episodes shared a sampling call.
fn counts_only(rows: &serde_json::Value) -> serde_json::Value {
    let mut v = rows.clone();
    for row in v.as_array_mut().unwrap() {
        row.as_object_mut().unwrap().retain(|k, _| {
            !(k.ends_with("_s") || k.starts_with("wall_") || k.contains("batched_nfe"))
        });
    }
    v
}

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// Two shards of the evaluation and of the sweep, merged, give the unsharded run's episodes
/// byte for byte and its metrics (one lane here, two there); a missing shard is named,
/// rerunning it completes the merge.
fn sharded_matches_unsharded(run_dir: &Path, unsharded: &Path, out: &Path) {
    let cfg = config(&[]);
    let (parts, merged) = (out.join("parts"), out.join("merged"));
    let run = RunDir::new(run_dir, &parts);
    let shard = |i: &str| Some(i.parse::<Shard>().unwrap());
    let (n, sweep_n) = (cfg.eval.episodes, cfg.eval.sweep_n(cfg.eval.episodes));
    let ctx = common::gpu();
    pipeline::evaluate::evaluate(&[ctx], &cfg, &run, n, shard("1/2")).unwrap();
    for i in ["0/2", "1/2"] {
        pipeline::evaluate::sweep(&[ctx], &cfg, &run, sweep_n, shard(i)).unwrap();
    }
    let merge = || pipeline::evaluate::merge(std::slice::from_ref(&parts), &merged);
    let e = merge().unwrap_err().to_string();
    assert!(e.contains("eval shards 0/2 missing"), "{e}");
    pipeline::evaluate::evaluate(&[ctx], &cfg, &run, n, shard("0/2")).unwrap();
    merge().unwrap();
    let bytes = |d: &Path, f: &str| std::fs::read(d.join(f)).unwrap();
    assert!(bytes(&merged, "episodes.json") == bytes(unsharded, "episodes.json"));
    let (mm, um) = (
        json(&merged.join("metrics.json")),
        json(&unsharded.join("metrics.json")),
    );
    assert_eq!(counts_only(&mm["planners"]), counts_only(&um["planners"]));
    assert_eq!(mm["paired"], um["paired"], "paired differences");
    let (ms, us) = (
        json(&merged.join("sweep.json")),
        json(&unsharded.join("sweep.json")),
    );
    assert_eq!(ms["epsilons"], us["epsilons"]);
    for k in ["adaptive", "fixed"] {
        assert_eq!(counts_only(&ms[k]), counts_only(&us[k]), "sweep {k}");
    }
    for f in [
        "table.md",
        "sweep.md",
        "fig2_mean_length.svg",
        "fig3_length.svg",
        "fidelity.json",
        "spread.json",
    ] {
        assert!(merged.join(f).exists(), "merged {f} missing");
    }
}

fn mtime(p: &Path) -> std::time::SystemTime {
    std::fs::metadata(p).unwrap().modified().unwrap()
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let p = e.unwrap().path();
        let dst = to.join(p.file_name().unwrap());
        if p.is_dir() {
            copy_dir(&p, &dst);
        } else {
            std::fs::copy(&p, &dst).unwrap();
        }
    }
}
