//! The whole pipeline on configs/ci.toml (toy sizes, software adapter): every stage's outputs
//! exist, a second run skips every stage, and two runs with the same seed write byte-identical
//! models, datasets and per-episode results.

use adaplan::cli::{Cli, run};
use clap::Parser;
use std::path::Path;

fn pipeline(out: &Path, results: &Path) {
    let cfg = concat!(env!("CARGO_MANIFEST_DIR"), "/configs/ci.toml");
    let args = [
        "adaplan",
        "run",
        "-c",
        cfg,
        "--out",
        out.to_str().unwrap(),
        "--results",
        results.to_str().unwrap(),
    ];
    run(Cli::parse_from(args)).unwrap();
}

const ARTIFACTS: [&str; 5] = [
    "expert/policy.safetensors",
    "data/dataset.safetensors",
    "diffusion/model.safetensors",
    "diffusion/train_state.safetensors",
    "ensemble/ensemble.safetensors",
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
        "trace.json",
        "kernels.md",
        "config.resolved.toml",
    ] {
        assert!(ra.join(f).exists(), "results/{f} missing");
    }
    let table = std::fs::read_to_string(ra.join("table.md")).unwrap();
    assert!(
        table.contains("### Planner fidelity (256 dataset states)"),
        "{table}"
    );
    for p in [
        "continuous",
        "no-replan",
        "adaptive(eps=0.1)",
        "fixed(k=3)",
        "epistemic(eps=0.1)",
    ] {
        assert!(
            table.contains(&format!("| {p} |")),
            "{p} missing from table.md"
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
    // Same seed, fresh folders: the same bytes.
    pipeline(&b, &rb);
    for f in ARTIFACTS {
        let same = std::fs::read(a.join(f)).unwrap() == std::fs::read(b.join(f)).unwrap();
        assert!(same, "{f} differs between runs");
    }
    let same = std::fs::read(ra.join("episodes.json")).unwrap()
        == std::fs::read(rb.join("episodes.json")).unwrap();
    assert!(same, "per-episode results differ between runs");
}
