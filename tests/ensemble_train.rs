//! The ensemble stage end to end on the software adapter: a synthetic dataset whose action
//! is readable from the state change is learned; the gate then sees low uncertainty on
//! consistent pairs and high uncertainty on pairs no action explains.

mod common;

use adaplan::data::dataset::{Dataset, EpisodeData};
use adaplan::data::normalizer::{NormKind, Normalizer};
use adaplan::ensemble::train::{EnsembleConfig, train};
use adaplan::plan::planner::ActionSource;
use adaplan::plan::sources::EnsembleSource;
use adaplan::util::rng::Stream;

/// s' = s + 0.2 * e_a for actions 0..3 (4 dims), random starting states.
fn synthetic(episodes: usize, len: usize) -> Dataset {
    let mut ds = Dataset::new(4, 4, "{}".into());
    let mut rng = Stream::new(1, &[]);
    for e in 0..episodes {
        let mut s: Vec<f32> = (0..4).map(|_| rng.uniform() as f32).collect();
        let mut ep = EpisodeData {
            seed: e as u64,
            ..Default::default()
        };
        for _ in 0..len {
            let a = rng.below(4);
            ep.observations.extend_from_slice(&s);
            ep.actions.push(a as i64);
            ep.rewards.push(0.0);
            s[a] += 0.2;
        }
        ep.truncated = true;
        ds.push(ep);
    }
    ds
}

#[test]
fn ensemble_learns_inverse_dynamics_and_gates() {
    let ctx = common::gpu();
    let ds = synthetic(60, 10);
    let norm = Normalizer::fit(NormKind::Minmax, &ds.observations, 4, 64).unwrap();
    let cfg = EnsembleConfig {
        members: 3,
        hidden: 32,
        batch_size: 64,
        steps: 400,
        learning_rate: 3e-3,
        holdout: 0.2,
        log_every: 100,
        // the synthetic episodes record no effective actions
        labels: "chosen".into(),
    };
    let (ens, report) = train(ctx, &cfg, 7, &ds, &norm, |_, _| {}).unwrap();
    assert!(report.mean.accuracy > 0.9, "{report:?}");
    assert!(
        report.members.iter().all(|m| m.accuracy > 0.8),
        "{report:?}"
    );
    let first = report.loss_curve.first().unwrap().1;
    let last = report.loss_curve.last().unwrap().1;
    assert!(last < first * 0.5, "loss {first} -> {last}");
    // Gate: a real transition vs. a pair no single action explains.
    let mut src = EnsembleSource { ctx, ens };
    let mut real = [ds.obs(0), ds.obs(1)].concat();
    let mut odd = [ds.obs(0), ds.obs(0)].concat();
    for p in [&mut real, &mut odd] {
        norm.normalize(p);
    }
    odd.iter_mut().skip(4).for_each(|v| *v -= 0.5);
    let preds = src.predict(&[real, odd].concat()).unwrap();
    assert_eq!(preds[0].action, ds.actions[0] as usize);
    assert!(preds[0].entropy < preds[1].entropy, "{preds:?}");
}
