//! Golden-trace replay (bit-exact against highway-env), from the reset snapshot and from the
//! seed, and the replay's own ability to see a difference.

use adaplan::sim::trace::{Trace, replay};
use std::path::PathBuf;

fn fixtures() -> Vec<PathBuf> {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/highway");
    let mut v: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "json"))
        .collect();
    v.sort();
    v
}

fn load(name: &str) -> Trace {
    Trace::load(&fixtures().into_iter().find(|p| p.ends_with(name)).unwrap()).unwrap()
}

#[test]
fn the_fixture_set_covers_every_preset_and_substeps() {
    let traces: Vec<Trace> = fixtures().iter().map(|p| Trace::load(p).unwrap()).collect();
    let count = |f: &dyn Fn(&Trace) -> bool| traces.iter().filter(|t| f(t)).count();
    assert!(count(&|t| t.cfg.preset == "highway-fast-v0") >= 2);
    assert!(count(&|t| t.cfg.preset == "highway-v0" && t.cfg.vehicles_count == 50) >= 5);
    assert!(count(&|t| t.cfg.vehicles_count == 200 && t.cfg.duration == 100.0) >= 5);
    assert!(count(&|t| t.steps.iter().any(|s| !s.substeps.is_empty())) >= 2);
    assert!(
        count(&|t| t.steps.iter().any(|s| s.terminated)) >= 5,
        "crashes are covered"
    );
}

#[test]
fn every_fixture_replays_bit_exactly_from_its_snapshot() {
    for p in fixtures() {
        let r = replay(&Trace::load(&p).unwrap(), false).unwrap();
        assert!(r.exact(), "{}", r.line());
        assert!(r.steps > 0);
    }
}

#[test]
fn every_fixture_replays_bit_exactly_from_its_seed() {
    for p in fixtures() {
        let r = replay(&Trace::load(&p).unwrap(), true).unwrap();
        assert!(r.exact(), "{}", r.line());
        for f in ["rng.state", "rng.first_raw", "rng.reset_draws", "delta"] {
            assert!(
                r.fields.iter().any(|d| d.name == f && d.compared > 0),
                "{f} checked"
            );
        }
    }
}

#[test]
fn substeps_are_compared() {
    let r = replay(&load("highway-v0_default_seed0_substeps.json"), false).unwrap();
    assert_eq!((r.steps, r.substeps), (10, 150));
}

#[test]
fn a_one_ulp_change_is_found_at_its_step_and_field() {
    let mut t = load("highway-v0_default_seed1.json");
    let x = &mut t.steps[6].vehicles[9].x;
    *x = f64::from_bits(x.to_bits() + 1);
    let r = replay(&t, false).unwrap();
    assert!(!r.exact());
    let (field, at) = r.first_difference().unwrap();
    assert_eq!((field, at.step, at.vehicle), ("x", 7, Some(9)));
    assert!(
        r.line()
            .contains("DIFFERS, first at step 7 vehicle 9 in `x`"),
        "{}",
        r.line()
    );

    let mut t = load("paper_seed2.json");
    t.steps[2].rewards.high_speed_reward += 1e-9;
    t.steps[4].obs[7] += 0.125;
    let r = replay(&t, false).unwrap();
    assert_eq!(r.first_difference().unwrap().0, "high_speed_reward");
    let obs = r.fields.iter().find(|f| f.name == "obs").unwrap();
    assert_eq!(
        (obs.mismatches, obs.first.unwrap().step),
        (1, 5),
        "{}",
        r.line()
    );
}

#[test]
fn a_wrong_seed_is_caught_by_the_from_seed_check() {
    let mut t = load("highway-fast-v0_seed0.json");
    t.seed = 1;
    let r = replay(&t, true).unwrap();
    assert!(!r.exact());
    assert_eq!(
        r.first_difference().unwrap().1.step,
        0,
        "the reset itself differs"
    );
}

#[test]
fn bad_files_are_named_errors() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("broken.json");
    std::fs::write(&p, "{\"format\": \"highway-golden-trace/1\"}").unwrap();
    let e = format!("{:#}", Trace::load(&p).unwrap_err());
    assert!(e.contains("broken.json") && e.contains("env_id"), "{e}");
    let e = format!(
        "{:#}",
        Trace::load(&dir.path().join("none.json")).unwrap_err()
    );
    assert!(e.contains("none.json"), "{e}");
}
