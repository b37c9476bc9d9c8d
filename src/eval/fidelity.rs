//! How well the planner predicts the expert's data: plans drawn from dataset states, set
//! beside what the expert actually did next. It tells a weak planner apart from a weak gate:
//! if the ensemble, shown the plan's next state, rarely picks the expert's action, no
//! replanning rule can make the planners drive like the expert.

use super::suite::Stack;
use crate::data::dataset::Dataset;
use crate::data::normalizer::Normalizer;
use crate::plan::planner::{ActionSource, PlanSource};
use anyhow::{Result, bail};
use serde::Serialize;

/// Plans per sampling call (bounds the GPU workspace).
const CHUNK: usize = 64;

#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct Fidelity {
    /// Dataset states planned from.
    pub states: usize,
    /// Mean |s_hat_1 - s_1| per state dimension (normalised units).
    pub next_error: f64,
    /// The same for "nothing moves" (s_hat_1 = s_0): the baseline a planner must beat.
    pub persist_next_error: f64,
    /// Mean |s_hat_h - s_h| over h = 1..H-1 while the episode lasts.
    pub plan_error: f64,
    /// The same for s_hat_h = s_0.
    pub persist_plan_error: f64,
    /// Share of states where the ensemble's action on (s_0, s_hat_1) is the expert's a_0.
    pub plan_action_match: f64,
    /// The same on the recorded pair (s_0, s_1): the most the plan's first step can reach.
    pub data_action_match: f64,
}

/// Draws `n` seeded dataset states (each with a next state in its episode), plans from each
/// with the stack's diffusion model and scores the plans against the recorded futures.
pub fn fidelity(stack: &mut Stack, ds: &Dataset, n: usize, seed: u64) -> Result<Fidelity> {
    score(
        &mut stack.plans,
        &mut stack.actions,
        &stack.norm,
        ds,
        n,
        seed,
    )
}

/// `fidelity` with any plan and action source.
pub fn score(
    plans: &mut dyn PlanSource,
    actions: &mut dyn ActionSource,
    norm: &Normalizer,
    ds: &Dataset,
    n: usize,
    seed: u64,
) -> Result<Fidelity> {
    let d = ds.obs_dim;
    let h = plans.horizon();
    // t is usable when t + 1 is in t's episode
    let usable: Vec<(usize, usize)> = (0..ds.n_episodes())
        .flat_map(|e| {
            let r = ds.episode(e);
            (r.start..r.end.saturating_sub(1)).map(move |t| (t, r.end))
        })
        .collect();
    if usable.is_empty() || n == 0 {
        bail!("planner fidelity: the dataset has no transition with a next state to compare");
    }
    let mut rng = crate::util::rng::Stream::new(seed, &[0xF1DE]);
    let picks: Vec<(usize, usize)> = (0..n).map(|_| usable[rng.below(usable.len())]).collect();
    let norm_obs = |t: usize| {
        let mut v = ds.obs(t).to_vec();
        norm.normalize(&mut v);
        v
    };
    let mean_abs = |a: &[f32], b: &[f32]| {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs() as f64)
            .sum::<f64>()
    };
    let mut f = Fidelity {
        states: n,
        ..Fidelity::default()
    };
    let (mut plan_n, mut plan_matches, mut data_matches) = (0usize, 0usize, 0usize);
    for (c, chunk) in picks.chunks(CHUNK).enumerate() {
        let s0: Vec<f32> = chunk.iter().flat_map(|&(t, _)| norm_obs(t)).collect();
        let req: Vec<u32> = (0..chunk.len()).map(|i| (c * CHUNK + i) as u32).collect();
        let drawn = plans.plan(&s0, &req)?;
        let mut pairs = Vec::with_capacity(chunk.len() * 4 * d);
        for (i, &(t, end)) in chunk.iter().enumerate() {
            let plan = &drawn[i * h * d..(i + 1) * h * d];
            let s_0 = &s0[i * d..(i + 1) * d];
            for k in 1..h.min(end - t) {
                let truth = norm_obs(t + k);
                let e = mean_abs(&plan[k * d..(k + 1) * d], &truth);
                let p = mean_abs(s_0, &truth);
                if k == 1 {
                    f.next_error += e;
                    f.persist_next_error += p;
                }
                f.plan_error += e;
                f.persist_plan_error += p;
                plan_n += 1;
            }
            pairs.extend_from_slice(s_0);
            pairs.extend_from_slice(&plan[d..2 * d]);
            pairs.extend_from_slice(s_0);
            pairs.extend(norm_obs(t + 1));
        }
        let pred = actions.predict(&pairs)?;
        for (i, &(t, _)) in chunk.iter().enumerate() {
            let a = ds.actions[t] as usize;
            plan_matches += usize::from(pred[2 * i].action == a);
            data_matches += usize::from(pred[2 * i + 1].action == a);
        }
    }
    let per_dim = |s: f64, count: usize| s / (count.max(1) * d) as f64;
    f.next_error = per_dim(f.next_error, n);
    f.persist_next_error = per_dim(f.persist_next_error, n);
    f.plan_error = per_dim(f.plan_error, plan_n);
    f.persist_plan_error = per_dim(f.persist_plan_error, plan_n);
    f.plan_action_match = plan_matches as f64 / n as f64;
    f.data_action_match = data_matches as f64 / n as f64;
    Ok(f)
}

impl Fidelity {
    /// A markdown section for table.md.
    pub fn markdown(&self) -> String {
        format!(
            "### Planner fidelity ({} dataset states)\n\n\
             | measure | plan | \"nothing moves\" / recorded pair |\n|---|---:|---:|\n\
             | mean abs error of the next state (normalised) | {:.4} | {:.4} |\n\
             | mean abs error over the plan | {:.4} | {:.4} |\n\
             | ensemble picks the expert's action | {:.3} | {:.3} |\n",
            self.states,
            self.next_error,
            self.persist_next_error,
            self.plan_error,
            self.persist_plan_error,
            self.plan_action_match,
            self.data_action_match
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::dataset::EpisodeData;
    use crate::data::normalizer::NormKind;
    use crate::plan::gate::Prediction;

    const H: usize = 4;
    const STEP: f32 = 0.01;

    /// One-dimensional states, strictly increasing over the whole dataset, so a state names
    /// its transition; s_t+1 - s_t = STEP * (a_t + 1).
    fn data() -> Dataset {
        let mut ds = Dataset::new(1, 5, "{}".into());
        let mut s = -0.9f32;
        for e in 0..6 {
            let len = 3 + e;
            let (mut obs, mut act) = (Vec::new(), Vec::new());
            for t in 0..len {
                let a = ((t * 7 + e) % 5) as i64;
                obs.push(s);
                act.push(a);
                s += STEP * (a + 1) as f32;
            }
            s += 0.05;
            ds.push(EpisodeData {
                seed: e as u64,
                observations: obs,
                actions: act,
                effective: Vec::new(),
                rewards: vec![0.0; len],
                terminated: false,
                truncated: true,
            });
        }
        ds
    }

    /// Reads the action off the step size, as the ensemble would from a perfect plan.
    struct StepReader;
    impl ActionSource for StepReader {
        fn predict(&mut self, pairs: &[f32]) -> Result<Vec<Prediction>> {
            Ok(pairs
                .chunks(2)
                .map(|p| Prediction {
                    action: (((p[1] - p[0]) / STEP).round() as i64 - 1).clamp(0, 4) as usize,
                    entropy: 0.0,
                    aleatoric: 0.0,
                })
                .collect())
        }
    }

    /// Plans the recorded future (Oracle) or "nothing moves" (Still).
    struct Stub<'a> {
        ds: &'a Dataset,
        oracle: bool,
    }
    impl PlanSource for Stub<'_> {
        fn horizon(&self) -> usize {
            H
        }
        fn plan(&mut self, s0: &[f32], _: &[u32]) -> Result<Vec<f32>> {
            let obs = &self.ds.observations;
            let oracle = self.oracle;
            Ok(s0
                .iter()
                .flat_map(|&s| {
                    // the nearest state: the normaliser round-trip may move the last bit
                    let gap = |o: f32| (o - s).abs();
                    let t = (0..obs.len())
                        .min_by(|&a, &b| gap(obs[a]).total_cmp(&gap(obs[b])))
                        .unwrap();
                    let end = (0..self.ds.n_episodes())
                        .map(|e| self.ds.episode(e))
                        .find(|r| r.contains(&t))
                        .unwrap()
                        .end;
                    (0..H).map(move |k| match oracle && t + k < end {
                        true => obs[t + k],
                        false => s,
                    })
                })
                .collect())
        }
        fn nfe_per_call(&self) -> usize {
            1
        }
    }

    fn run(oracle: bool) -> Fidelity {
        let ds = data();
        // min-max over [-1, 1] is the identity on these states
        let norm = Normalizer::fit(NormKind::Minmax, &[-1.0, 1.0], 1, 8).unwrap();
        let mut plans = Stub { ds: &ds, oracle };
        score(&mut plans, &mut StepReader, &norm, &ds, 100, 7).unwrap()
    }

    #[test]
    fn a_perfect_plan_scores_zero_error_and_the_recorded_actions() {
        let f = run(true);
        assert_eq!(f.states, 100);
        assert!(f.next_error < 1e-6 && f.plan_error < 1e-6, "{f:?}");
        assert_eq!(f.data_action_match, 1.0);
        assert_eq!(f.plan_action_match, 1.0);
        // persistence misses by one to five steps
        assert!(f.persist_next_error >= STEP as f64 * 0.99, "{f:?}");
        assert!(f.persist_plan_error > f.persist_next_error, "{f:?}");
    }

    #[test]
    fn a_still_plan_scores_the_persistence_baseline() {
        let f = run(false);
        assert!((f.next_error - f.persist_next_error).abs() < 1e-9, "{f:?}");
        assert!((f.plan_error - f.persist_plan_error).abs() < 1e-9, "{f:?}");
        // a zero step reads as action 0, which is about a fifth of the data
        assert!(
            f.plan_action_match > 0.05 && f.plan_action_match < 0.5,
            "{f:?}"
        );
        assert_eq!(f.data_action_match, 1.0);
    }

    #[test]
    fn an_empty_dataset_is_an_error() {
        let ds = Dataset::new(1, 5, "{}".into());
        let norm = Normalizer::fit(NormKind::Minmax, &[-1.0, 1.0], 1, 8).unwrap();
        let mut plans = Stub {
            ds: &ds,
            oracle: true,
        };
        let e = score(&mut plans, &mut StepReader, &norm, &ds, 4, 0).unwrap_err();
        assert!(e.to_string().contains("no transition"), "{e}");
    }
}
