//! The planners on tiny trained models (configs/ci.toml sizes, software adapter): the
//! accounting of the baselines, the adaptive planner's extremes, and that planning many
//! environments together gives the same trajectories as planning them one by one.

mod common;

use adaplan::config::Config;
use adaplan::eval::episodes::EpisodeRecord;
use adaplan::eval::suite::Stack;
use adaplan::pipeline::RunDir;
use adaplan::plan::gate::Uncertainty;
use adaplan::plan::planner::PlannerKind;

fn episodes(
    stack: &mut Stack,
    cfg: &Config,
    kind: PlannerKind,
    n_envs: usize,
) -> Vec<EpisodeRecord> {
    let mut c = cfg.clone();
    c.eval.n_envs = n_envs;
    let out = stack.evaluate(&c, &[kind], 0..5, false, |_, _| {}).unwrap();
    out.into_iter().next().unwrap().0.episodes
}

#[test]
fn planners_account_match_their_extremes_and_batch_invariantly() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = common::ci_config(&[]);
    common::train_stages(&cfg, &RunDir::new(dir.path(), dir.path().join("results")));
    let mut stack = Stack::load(common::gpu(), &cfg, dir.path()).unwrap();
    let h = cfg.diffusion.horizon;
    let adaptive = |epsilon| PlannerKind::Adaptive {
        epsilon,
        uncertainty: Uncertainty::Total,
    };

    let cont = episodes(&mut stack, &cfg, PlannerKind::Continuous, 2);
    assert_eq!(cont.len(), 5);
    for e in &cont {
        assert_eq!(
            e.plans, e.len as u64,
            "continuous plans once per step: {e:?}"
        );
    }
    let long = episodes(&mut stack, &cfg, PlannerKind::NoReplan, 2);
    for e in &long {
        assert_eq!(
            e.plans,
            e.len.div_ceil(h - 1) as u64,
            "no-replan plans every H-1 steps: {e:?}"
        );
    }
    // Extremes: below 0 every step is a replan; above ln 5 the gate never fires.
    assert_eq!(episodes(&mut stack, &cfg, adaptive(-1.0), 2), cont);
    assert_eq!(episodes(&mut stack, &cfg, adaptive(2.0), 2), long);
    // One env at a time, or three planned together: the same trajectories.
    assert_eq!(episodes(&mut stack, &cfg, PlannerKind::Continuous, 1), cont);
    assert_eq!(episodes(&mut stack, &cfg, PlannerKind::Continuous, 3), cont);
    let mid = adaptive(0.5);
    assert_eq!(
        episodes(&mut stack, &cfg, mid, 1),
        episodes(&mut stack, &cfg, mid, 3)
    );
}
