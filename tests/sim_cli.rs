//! The command line of `adaplan sim` (replay, bench, render) and `adaplan render planner`: lines,
//! summaries, exit codes, errors that name the problem.

use std::path::PathBuf;
use std::process::Command;

fn adaplan(args: &[&str]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_adaplan"))
        .args(args)
        .output()
        .unwrap();
    let text =
        String::from_utf8_lossy(&out.stdout).into_owned() + &String::from_utf8_lossy(&out.stderr);
    (out.status.success(), text)
}

fn fixture(name: &str) -> String {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/highway")
        .join(name);
    p.display().to_string()
}

#[test]
fn replay_prints_a_line_per_trace_and_exits_zero_only_when_all_match() {
    let a = fixture("highway-fast-v0_seed0_substeps.json");
    let b = fixture("highway-v0_default_seed3.json");
    let (ok, out) = adaplan(&["sim", "replay", "--from-seed", &a, &b]);
    assert!(ok, "{out}");
    assert!(
        out.contains("highway-fast-v0_seed0_substeps: 10 steps, 50 substeps, from seed: exact"),
        "{out}"
    );
    assert!(out.contains("highway-v0_default_seed3: 30 steps"), "{out}");
    assert!(
        out.trim_end()
            .lines()
            .last()
            .unwrap()
            .contains("summary: 2/2"),
        "{out}"
    );

    // A tampered copy: one speed changed in the last recorded step.
    let dir = tempfile::tempdir().unwrap();
    let text = std::fs::read_to_string(&b).unwrap();
    let mut j: serde_json::Value = serde_json::from_str(&text).unwrap();
    let speed = &mut j["steps"][29]["vehicles"]["speed"][4];
    *speed = serde_json::json!(speed.as_f64().unwrap() + 0.5);
    let bad = dir.path().join("tampered.json");
    std::fs::write(&bad, serde_json::to_string(&j).unwrap()).unwrap();
    let (ok, out) = adaplan(&["sim", "replay", &a, bad.to_str().unwrap()]);
    assert!(!ok, "{out}");
    assert!(out.contains("tampered: 30 steps, 0 substeps, from snapshot: DIFFERS, first at step 30 vehicle 4 in `speed`"), "{out}");
    assert!(out.contains("speed=5.000e-1 (1/"), "{out}");
    assert!(out.contains("summary: 1/2"), "{out}");
}

#[test]
fn env_config_errors_name_the_key() {
    let (ok, out) = adaplan(&["config", "--set", "env.lanes_cont=3"]);
    assert!(!ok && out.contains("key `env.lanes_cont`"), "{out}");
    let (ok, out) = adaplan(&["config", "--set", "env.preset=paper"]);
    assert!(ok && out.contains("vehicles_count = 200"), "{out}");
}

#[test]
fn render_writes_an_svg_strip() {
    let dir = tempfile::tempdir().unwrap();
    let out_path = dir.path().join("ep.svg");
    let (ok, out) = adaplan(&[
        "sim",
        "render",
        "--set",
        "env.preset=highway-fast-v0",
        "--seed",
        "3",
        "--steps",
        "6",
        "--frames",
        "3",
        "--out",
        out_path.to_str().unwrap(),
    ]);
    assert!(ok, "{out}");
    let svg = std::fs::read_to_string(&out_path).unwrap();
    assert_eq!(svg.matches(r#"<g class="frame">"#).count(), 3);
    assert_eq!(svg.matches(r#"class="ego""#).count(), 3);
    assert!(svg.contains("step 6"), "the last panel is the last step");
    let (ok, out) = adaplan(&["sim", "render", "--frames", "0"]);
    assert!(!ok && out.contains("--frames"), "{out}");
}

#[test]
fn sim_bench_prints_its_rows_and_a_json_line_and_names_bad_arguments() {
    let (ok, out) = adaplan(&[
        "sim",
        "bench",
        "--preset",
        "highway-fast-v0",
        "--envs",
        "2",
        "--threads",
        "1",
        "--steps",
        "5",
        "--policy",
        "idle",
    ]);
    assert!(ok, "{out}");
    let rows: serde_json::Value = serde_json::from_str(out.trim_end().lines().last().unwrap())
        .unwrap_or_else(|e| panic!("last line is not JSON ({e}): {out}"));
    let r = &rows[0];
    assert_eq!(
        (r["envs"].as_u64(), r["threads"].as_u64()),
        (Some(2), Some(1))
    );
    assert_eq!(
        r["vehicles"].as_u64(),
        Some(21),
        "highway-fast-v0: 20 others + ego"
    );
    assert!(r["env_steps_per_s"].as_f64().unwrap() > 0.0, "{out}");
    let (ok, out) = adaplan(&["sim", "bench", "--steps", "0"]);
    assert!(!ok && out.contains("--steps: must be at least 1"), "{out}");
    let (ok, out) = adaplan(&["sim", "bench", "--preset", "nope", "--steps", "1"]);
    assert!(
        !ok && out.contains("--preset") && out.contains("nope"),
        "{out}"
    );
}

#[test]
fn render_planner_names_a_bad_planner_and_a_missing_model() {
    let cfg = concat!(env!("CARGO_MANIFEST_DIR"), "/configs/ci.toml");
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path().to_str().unwrap();
    let (ok, out) = adaplan(&[
        "render",
        "planner",
        "-c",
        cfg,
        "--out",
        d,
        "--planner",
        "sideways",
    ]);
    assert!(
        !ok && out.contains("--planner:") && out.contains("sideways"),
        "{out}"
    );
    let (ok, out) = adaplan(&[
        "render",
        "planner",
        "-c",
        cfg,
        "--out",
        d,
        "--planner",
        "adaptive",
    ]);
    assert!(!ok && out.contains("diffusion/model.safetensors"), "{out}");
}
