//! The planners on tiny trained models (configs/ci.toml sizes, software adapter): the
//! accounting of the baselines, the adaptive planner's extremes, that planning many
//! environments together gives the same trajectories as planning them one by one, and that
//! `adaplan render planner` draws the episode the evaluation plays.

mod common;

use adaplan::config::Config;
use adaplan::eval::episodes::EpisodeRecord;
use adaplan::eval::suite::Stack;
use adaplan::pipeline::RunDir;
use adaplan::pipeline::render::{RenderRequest, planner};
use adaplan::plan::gate::Uncertainty;
use adaplan::plan::planner::{PlannerKind, PlannerSpec};
use std::path::Path;

/// The ci stages trained once per test binary, in cargo's scratch folder for integration tests.
fn trained() -> &'static Path {
    static DIR: std::sync::OnceLock<std::path::PathBuf> = std::sync::OnceLock::new();
    DIR.get_or_init(|| {
        let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("planners-ci");
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        common::train_stages(&common::ci_config(&[]), &run_dir(&dir));
        dir
    })
}

fn run_dir(models: &Path) -> RunDir {
    RunDir::new(models, models.join("results"))
}

fn episodes(
    stack: &mut Stack,
    cfg: &Config,
    kind: impl Into<PlannerSpec>,
    n_envs: usize,
) -> Vec<EpisodeRecord> {
    evaluated(stack, cfg, kind, n_envs).episodes
}

fn evaluated(
    stack: &mut Stack,
    cfg: &Config,
    kind: impl Into<PlannerSpec>,
    n_envs: usize,
) -> adaplan::eval::episodes::EvalRun {
    let mut c = cfg.clone();
    c.eval.n_envs = n_envs;
    stack.play(&c, kind.into(), 0..5, 0, |_, _| {}).unwrap().0
}

#[test]
fn planners_account_match_their_extremes_and_batch_invariantly() {
    let cfg = common::ci_config(&[]);
    let mut stack = Stack::load(common::gpu(), &cfg, trained()).unwrap();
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

#[test]
fn plans_shared_with_a_second_lane_are_the_same_bits() {
    use adaplan::plan::planner::PlanSource;
    let cfg = common::ci_config(&[]);
    let other = adaplan::gpu::GpuContext::new(&Default::default()).unwrap();
    let mut one = Stack::load(common::gpu(), &cfg, trained()).unwrap();
    let mut two = Stack::load(common::gpu(), &cfg, trained()).unwrap();
    two.share_plans(&[&other], trained()).unwrap();
    assert_eq!(two.plans.beside.len(), 1);
    let d = cfg.diffusion.unet(one.norm.dim()).obs_dim;
    let h = cfg.diffusion.horizon;
    // 1, 2 and 5 rows: shares of 1 and 0, 1 and 1, 3 and 2 rows.
    for b in [1usize, 2, 5] {
        let s0: Vec<f32> = (0..b * d)
            .map(|i| ((i * 37 % 23) as f32 / 11.0) - 1.0)
            .collect();
        let req: Vec<u32> = (0..b as u32).map(|i| 1000 + 7 * i).collect();
        let a = one.plans.plan(&s0, &req).unwrap();
        assert_eq!(
            a,
            two.plans.plan(&s0, &req).unwrap(),
            "cold plans, {b} rows"
        );
        assert_eq!(a.len(), b * h * d);
        // every row its own draw: the second share does not repeat the first's noise
        if b > 1 {
            let row = h * d;
            assert_ne!(a[row..2 * row], a[..row], "rows 0 and 1 from one state");
        }
        let warm_a = one.plans.plan_warm(&s0, &req, &a, 2).unwrap();
        let warm_b = two.plans.plan_warm(&s0, &req, &a, 2).unwrap();
        assert_eq!(warm_a, warm_b, "warm plans, {b} rows");
    }
    // and the episodes the planner drives with them
    let kind = PlannerSpec::from(PlannerKind::Continuous);
    let (a, b) = (
        evaluated(&mut one, &cfg, kind, 3),
        evaluated(&mut two, &cfg, kind, 3),
    );
    assert_eq!(a.episodes, b.episodes);
    assert_eq!(a.acct.nfe, b.acct.nfe);
}

#[test]
fn rendered_episode_is_the_evaluated_one() {
    let cfg = common::ci_config(&[]);
    let mut stack = Stack::load(common::gpu(), &cfg, trained()).unwrap();
    for name in ["adaptive", "fixed(k=2)"] {
        let kind = cfg.plan.named(name).unwrap();
        // Evaluated three environments at a time; watched alone.
        let evaluated = episodes(&mut stack, &cfg, kind, 3);
        for i in [1, 4] {
            let w = stack.watch(&cfg, kind, i).unwrap();
            assert_eq!(w.record, evaluated[i as usize], "{name} episode {i}");
            assert_eq!(w.steps.len(), w.record.len);
            assert_eq!(w.plans.len() as u64, w.record.plans);
        }
    }
    let out = tempfile::tempdir().unwrap();
    let req = RenderRequest {
        planner: "adaptive(eps=0.1)".into(),
        episode: 4,
        panels: 3,
        html: false,
        out: Some(out.path().to_path_buf()),
    };
    planner(common::gpu(), &cfg, &run_dir(trained()), &req).unwrap();
    let svg = std::fs::read_to_string(out.path().join("adaptive-eps-0.1-episode-4.svg")).unwrap();
    let kind = cfg.plan.named("adaptive").unwrap();
    let want = &episodes(&mut stack, &cfg, kind, 3)[4];
    assert_eq!(svg.matches(r#"class="replan""#).count() as u64, want.plans);
    assert_eq!(svg.matches(r#"class="action""#).count(), want.len);
    assert_eq!(svg.matches(r#"class="panel""#).count(), 3);
    let png = std::fs::read(out.path().join("adaptive-eps-0.1-episode-4.png")).unwrap();
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
}

#[test]
fn the_bc_row_plans_nothing_and_acts_on_the_state_alone() {
    let cfg = common::ci_config(&[]);
    let mut stack = Stack::load(common::gpu(), &cfg, trained()).unwrap();
    let bc = cfg.plan.named("bc").unwrap();
    let run = evaluated(&mut stack, &cfg, bc, 2);
    assert_eq!(run.planner, "bc");
    assert_eq!((run.acct.plans, run.acct.nfe), (0, 0));
    assert_eq!(run.acct.ensemble_evals, run.acct.env_steps);
    // The same episodes however many envs play together.
    assert_eq!(evaluated(&mut stack, &cfg, bc, 3).episodes, run.episodes);
    // Its actions are the policy's on (s_t, s_t) of the first observed state.
    let w = stack.watch(&cfg, bc, 0).unwrap();
    assert_eq!(w.record, run.episodes[0]);
    assert!(w.plans.is_empty());
    // Without a trained policy the row is a named error.
    stack.bc = None;
    let e = stack
        .play(&cfg, bc, 0..1, 0, |_, _| {})
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("adaplan train bc"), "{e}");
    // and before any planner plays, for a run folder without one
    let empty = tempfile::tempdir().unwrap();
    let e = adaplan::eval::suite::check_policies(
        &[cfg.plan.named("continuous").unwrap(), bc],
        empty.path(),
    );
    assert!(e.unwrap_err().to_string().contains("adaplan train bc"));
    let fine = adaplan::eval::suite::check_policies(&[bc], trained());
    assert!(fine.is_ok());
}

#[test]
fn warm_replans_of_k_steps_are_cold_ones_and_fewer_steps_cost_fewer_nfe() {
    let cfg = common::ci_config(&[]);
    let mut stack = Stack::load(common::gpu(), &cfg, trained()).unwrap();
    let k = cfg.diffusion.k;
    let cold = evaluated(&mut stack, &cfg, PlannerKind::Continuous, 2);
    // k_w = K starts each warm chain from the noise alone: the cold episodes, bit for bit,
    // through the warm path (its calls are counted as warm).
    let full = evaluated(
        &mut stack,
        &cfg,
        PlannerSpec::warm(PlannerKind::Continuous, k),
        3,
    );
    assert_eq!(full.episodes, cold.episodes);
    assert_eq!(full.planner, format!("continuous(warm={k})"));
    let a = &full.acct;
    assert_eq!(a.warm_plans, a.plans - full.episodes.len() as u64);
    // k_w = 1: every replan but each episode's first costs one U-Net forward.
    let one = evaluated(
        &mut stack,
        &cfg,
        PlannerSpec::warm(PlannerKind::Continuous, 1),
        2,
    );
    let a = &one.acct;
    let steps = a.env_steps as f64;
    let episodes = one.episodes.len() as u64;
    assert_eq!(a.warm_plans, a.plans - episodes);
    let m = adaplan::eval::metrics::Metrics::from_run(&one, 0);
    let want = ((episodes * k as u64 + a.warm_plans) as f64) / steps;
    assert!(
        (m.nfe_per_step - want).abs() < 1e-12,
        "{} vs {want}",
        m.nfe_per_step
    );
    let saved = 100.0 * (1.0 - want / k as f64);
    assert!((m.saved_nfe_pct - saved).abs() < 1e-9);
}
