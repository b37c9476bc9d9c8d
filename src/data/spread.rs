//! The data policy against itself: from one simulator state, how far apart two draws of the
//! data policy land. A planner that samples the data policy exactly, even one that knew the
//! whole simulator state, misses a recorded future by this much on average; so where two draws
//! lie further apart than "nothing moves" lies from either, no faithful sampler beats
//! persistence on a plan's mean error, and only a planner less random than its data can.
//!
//! New seeded episodes are played with the data policy; every `branch_every` steps (from a
//! random offset per episode) the simulator is copied `branches` times, and each copy is rolled
//! `horizon - 1` steps with its own action noise. The simulator is deterministic between
//! resets, so the copies differ only by the policy's draws.

use super::generate::Acting;
use crate::data::normalizer::Normalizer;
use crate::expert::policy::{Policy, choose};
use crate::expert::shield::ranked;
use crate::rollout::env::Env;
use crate::rollout::runner::episode_seed;
use crate::util::rng::Stream;
use anyhow::{Result, bail};
use rayon::prelude::*;
use serde::Serialize;

/// Which states to branch from and how far to roll the copies.
#[derive(Clone, Copy, Debug)]
pub struct SpreadSpec {
    pub episodes: usize,
    pub branch_every: usize,
    /// Copies rolled from each branch state (at least 2).
    pub branches: usize,
    /// States of a plan, the branch state included: copies roll `horizon - 1` steps.
    pub horizon: usize,
    pub seed: u64,
}

/// Mean absolute distances (normalised units, per value) of one feature group.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct Distances {
    /// Between two copies at the same step, over all pairs of copies.
    pub two_draws: f64,
    /// Between the branch state and a copy ("nothing moves" against one draw).
    pub persistence: f64,
}

#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct FeatureSpread {
    /// A feature column's name, or "all".
    pub feature: String,
    /// At s_1.
    pub next: Distances,
    /// Over s_1..s_{H-1} while both copies last.
    pub horizon: Distances,
}

#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct Spread {
    /// States branched from.
    pub states: usize,
    pub branches: usize,
    /// "all" first, then one row per feature column, then (observations of several rows) the
    /// ego's row and the other rows.
    pub features: Vec<FeatureSpread>,
    /// Share of pairs of copies whose first effective actions are the same: how often a plan
    /// drawn exactly from the data policy at the same simulator state matches the recorded
    /// action (read exactly); a planner that sees only the observation matches at most this.
    pub action_agreement: f64,
}

impl Spread {
    pub fn all(&self) -> &FeatureSpread {
        &self.features[0]
    }
}

/// One branch state's copies: the normalised observations of each copy (s_1.. while it lasts)
/// and each copy's first effective action.
struct Branched {
    s0: Vec<f32>,
    copies: Vec<(Vec<Vec<f32>>, usize)>,
}

/// The data policy's action on `obs` in `env`, its proposal drawn from `noise` (then shielded).
fn act<E: Env>(policy: &Policy, acting: Acting, env: &E, obs: &[f32], noise: &mut Stream) -> usize {
    let probs = policy.probs(obs, 1);
    let proposed = choose(&probs, acting.mode, noise);
    match acting.shield {
        None => proposed,
        Some(cfg) => env
            .shielded(&ranked(proposed, &probs), cfg)
            .map_or(proposed, |v| v.action),
    }
}

/// Rolls `env` up to `steps` steps with the data policy, from observation `obs`; returns the
/// observations after each step that did not end the episode (the dataset records no other)
/// and the first step's effective action.
fn roll<E: Env>(
    (policy, acting): (&Policy, Acting),
    mut env: E,
    mut obs: Vec<f32>,
    steps: usize,
    noise: &mut Stream,
) -> (Vec<Vec<f32>>, usize) {
    let mut seen = Vec::new();
    let mut first = 0;
    for k in 0..steps {
        let a = act(policy, acting, &env, &obs, noise);
        if k == 0 {
            first = env.effective_action(a);
        }
        let s = env.step(a);
        if s.terminated || s.truncated {
            break;
        }
        obs = s.obs;
        seen.push(obs.clone());
    }
    (seen, first)
}

/// Plays episode `e` with the data policy and branches from it as `spec` says.
fn episode<E: Env + Clone>(
    data: (&Policy, Acting),
    template: &E,
    norm: &Normalizer,
    spec: &SpreadSpec,
    e: u64,
) -> Vec<Branched> {
    let path = |tail: &[u64]| [&[0x5B4E_u64, e][..], tail].concat();
    let mut env = template.clone();
    let mut obs = env.reset(episode_seed(spec.seed, e));
    let mut noise = Stream::new(spec.seed, &path(&[0]));
    let offset = noise.below(spec.branch_every);
    let normed = |v: &[f32]| {
        let mut v = v.to_vec();
        norm.normalize(&mut v);
        v
    };
    let mut out = Vec::new();
    for t in 0.. {
        if t % spec.branch_every == offset {
            let copies = (0..spec.branches as u64)
                .map(|b| {
                    let mut n = Stream::new(spec.seed, &path(&[1 + t as u64, b]));
                    let (seen, a) = roll(data, env.clone(), obs.clone(), spec.horizon - 1, &mut n);
                    (seen.iter().map(|s| normed(s)).collect(), a)
                })
                .collect();
            out.push(Branched {
                s0: normed(&obs),
                copies,
            });
        }
        let a = act(data.0, data.1, &env, &obs, &mut noise);
        let s = env.step(a);
        if s.terminated || s.truncated {
            return out;
        }
        obs = s.obs;
    }
    unreachable!("an episode ends")
}

/// Sums of |a - b| per feature group of an observation of rows x `nf` features (row-major):
/// group 0 all values, group f + 1 feature column f, then the first row (the ego's) and the
/// other rows.
pub fn group_errors(a: &[f32], b: &[f32], nf: usize) -> Vec<f64> {
    let mut out = vec![0.0; nf + 3];
    for (j, (x, y)) in a.iter().zip(b).enumerate() {
        let e = (x - y).abs() as f64;
        out[0] += e;
        out[1 + j % nf] += e;
        out[nf + 1 + usize::from(j >= nf)] += e;
    }
    out
}

/// Values per group of `group_errors` in an observation of `d` values.
pub fn group_dims(d: usize, nf: usize) -> Vec<usize> {
    std::iter::once(d)
        .chain(std::iter::repeat_n(d / nf, nf))
        .chain([nf, d - nf])
        .collect()
}

/// The groups' names: "all", the feature columns, then with `rows` (an observation of more
/// than one row) "ego row" and "other rows"; without, those two groups are left out.
pub fn group_names(features: &[String], rows: bool) -> Vec<String> {
    let row_groups = ["ego row", "other rows"].map(String::from);
    std::iter::once("all".to_string())
        .chain(features.iter().cloned())
        .chain(row_groups.into_iter().filter(|_| rows))
        .collect()
}

/// Sums and value counts of [next, horizon] x [two draws, persistence] per feature group.
struct Totals {
    sum: [[Vec<f64>; 2]; 2],
    count: [[f64; 2]; 2],
    pairs: usize,
    agree: usize,
}

impl Totals {
    fn add(&mut self, w: usize, kind: usize, s: &[f64]) {
        self.sum[w][kind]
            .iter_mut()
            .zip(s)
            .for_each(|(a, b)| *a += b);
        self.count[w][kind] += 1.0;
    }

    fn branch(&mut self, b: &Branched, nf: usize) {
        let c = &b.copies;
        for (i, (ci, ai)) in c.iter().enumerate() {
            for (k, s) in ci.iter().enumerate() {
                let p = group_errors(&b.s0, s, nf);
                if k == 0 {
                    self.add(0, 1, &p);
                }
                self.add(1, 1, &p);
            }
            for (cj, aj) in &c[i + 1..] {
                self.pairs += 1;
                self.agree += usize::from(ai == aj);
                for (k, (x, y)) in ci.iter().zip(cj).enumerate() {
                    let d = group_errors(x, y, nf);
                    if k == 0 {
                        self.add(0, 0, &d);
                    }
                    self.add(1, 0, &d);
                }
            }
        }
    }
}

/// Branches the data policy (`policy` acting as `acting`) in `spec.episodes` new episodes of
/// `template` and measures the copies' spread, in the units of `norm`, per feature column of
/// `features` (the observation is rows x features, row-major).
pub fn spread<E: Env + Clone + Sync>(
    (policy, acting): (&Policy, Acting),
    template: &E,
    norm: &Normalizer,
    features: &[String],
    spec: &SpreadSpec,
) -> Result<Spread> {
    let d = template.obs_dim();
    let nf = features.len();
    if nf == 0 || !d.is_multiple_of(nf) {
        bail!("data spread: {nf} feature names do not divide observations of {d} values");
    }
    if spec.branches < 2 || spec.horizon < 2 || spec.branch_every == 0 || spec.episodes == 0 {
        bail!(
            "data spread: needs at least 2 copies, a horizon of 2 states, a branch interval of 1 and 1 episode (got {spec:?})"
        );
    }
    let per_episode: Vec<Vec<Branched>> = (0..spec.episodes as u64)
        .into_par_iter()
        .map(|e| episode((policy, acting), template, norm, spec, e))
        .collect();
    let dims: Vec<f64> = group_dims(d, nf).into_iter().map(|x| x as f64).collect();
    let zero = || vec![0.0; dims.len()];
    let mut t = Totals {
        sum: std::array::from_fn(|_| std::array::from_fn(|_| zero())),
        count: [[0.0; 2]; 2],
        pairs: 0,
        agree: 0,
    };
    let mut states = 0;
    for b in per_episode.iter().flatten() {
        t.branch(b, nf);
        states += 1;
    }
    let mean =
        |w: usize, kind: usize, g: usize| t.sum[w][kind][g] / (t.count[w][kind] * dims[g]).max(1.0);
    let row = |w: usize, g: usize| Distances {
        two_draws: mean(w, 0, g),
        persistence: mean(w, 1, g),
    };
    let features = group_names(features, d > nf)
        .into_iter()
        .enumerate()
        .map(|(g, feature)| FeatureSpread {
            feature,
            next: row(0, g),
            horizon: row(1, g),
        })
        .collect();
    Ok(Spread {
        states,
        branches: spec.branches,
        features,
        action_agreement: t.agree as f64 / t.pairs.max(1) as f64,
    })
}

impl Spread {
    /// A markdown section for table.md.
    pub fn markdown(&self) -> String {
        let mut rows = String::new();
        for f in &self.features {
            rows += &format!(
                "| {} | {:.4} | {:.4} | {:.4} | {:.4} |\n",
                f.feature,
                f.next.two_draws,
                f.next.persistence,
                f.horizon.two_draws,
                f.horizon.persistence
            );
        }
        format!(
            "### The data policy drawn twice ({} states of new episodes, {} copies each)\n\n\
             Mean absolute distance between two draws of the data policy from the same simulator \
             state, beside \"nothing moves\" at the same states (normalised units). A plan that \
             samples the data policy exactly scores the two-draw distance as its mean error.\n\n\
             | feature | two draws, s_1 | \"nothing moves\", s_1 | two draws, plan | \"nothing moves\", plan |\n\
             |---|---:|---:|---:|---:|\n{rows}\n\
             Two draws take the same effective first action in {:.3} of pairs.\n",
            self.states, self.branches, self.action_agreement
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::normalizer::NormKind;
    use crate::expert::policy::ActMode;
    use crate::rollout::env::EnvStep;

    const STEP: f32 = 0.01;
    /// The policy's fixed action probabilities.
    const P: [f32; 3] = [0.2, 0.3, 0.5];

    /// A walk: action a moves x by a STEP; the observation is (x, 0); 12-step episodes.
    #[derive(Clone)]
    struct Walk {
        x: f32,
        t: usize,
    }
    impl Env for Walk {
        fn obs_dim(&self) -> usize {
            2
        }
        fn n_actions(&self) -> usize {
            3
        }
        fn reset(&mut self, _seed: u64) -> Vec<f32> {
            (self.x, self.t) = (0.0, 0);
            vec![0.0, 0.0]
        }
        fn step(&mut self, action: usize) -> EnvStep {
            self.x += STEP * action as f32;
            self.t += 1;
            EnvStep {
                obs: vec![self.x, 0.0],
                reward: 0.0,
                terminated: false,
                truncated: self.t == 12,
                crashed: false,
                high_speed_reward: 0.0,
            }
        }
    }

    /// A policy whose probabilities are P whatever it sees.
    fn fixed_policy() -> Policy {
        let mut p = Policy::new(2, 3, &[4], &mut Stream::new(1, &[]));
        let last = p.pi.layers.last_mut().unwrap();
        last.w.iter_mut().for_each(|w| *w = 0.0);
        last.b = P.iter().map(|p| p.ln()).collect();
        p
    }

    /// The walk's spread under the fixed policy acting as `mode`, with `spec`'s branches.
    fn walk_spread(mode: ActMode, spec: &SpreadSpec) -> Result<Spread> {
        // min-max over [-1, 1] is the identity
        let norm = Normalizer::fit(NormKind::Minmax, &[-1.0, -1.0, 1.0, 1.0], 2, 8).unwrap();
        let acting = Acting { mode, shield: None };
        let features = ["x".to_string(), "pad".to_string()];
        let walk = Walk { x: 0.0, t: 0 };
        spread((&fixed_policy(), acting), &walk, &norm, &features, spec)
    }

    fn run(mode: ActMode, seed: u64) -> Spread {
        let spec = SpreadSpec {
            episodes: 200,
            branch_every: 3,
            branches: 8,
            horizon: 5,
            seed,
        };
        walk_spread(mode, &spec).unwrap()
    }

    #[test]
    fn two_draws_lie_as_far_apart_as_the_policys_distribution_says() {
        let s = run(ActMode::Sample, 3);
        // four branch states in each 12-step episode
        assert_eq!((s.states, s.branches), (800, 8));
        let x = &s.features[1];
        assert_eq!(x.feature, "x");
        // E|a - a'| = 2 (p0 p1 + p1 p2 + 2 p0 p2) = 0.82 steps; E a = 1.3 steps
        assert!(
            (x.next.two_draws - 0.82 * STEP as f64).abs() < 0.03 * STEP as f64,
            "{s:?}"
        );
        assert!(
            (x.next.persistence - 1.3 * STEP as f64).abs() < 0.03 * STEP as f64,
            "{s:?}"
        );
        // "all" averages x with the constant column
        assert!(
            (s.all().next.two_draws - x.next.two_draws / 2.0).abs() < 1e-9,
            "{s:?}"
        );
        assert_eq!(s.features[2].next.two_draws, 0.0);
        // one row: no ego / other rows split
        assert_eq!(s.features.len(), 3);
        // the walks drift apart over the plan
        assert!(x.horizon.two_draws > 1.3 * x.next.two_draws, "{s:?}");
        // sum of p^2 = 0.38
        assert!((s.action_agreement - 0.38).abs() < 0.02, "{s:?}");
        assert_eq!(s, run(ActMode::Sample, 3), "a seed fixes the spread");
        assert!(s.markdown().contains("| x | 0.00"), "{}", s.markdown());
    }

    #[test]
    fn a_greedy_data_policy_never_disagrees_with_itself() {
        let s = run(ActMode::Greedy, 3);
        assert_eq!(s.all().horizon.two_draws, 0.0);
        assert_eq!(s.action_agreement, 1.0);
        // always action 2: two steps a step
        let x = &s.features[1];
        assert!(
            (x.next.persistence - 2.0 * STEP as f64).abs() < 1e-6,
            "{s:?}"
        );
    }

    #[test]
    fn errors_group_by_feature_and_by_the_ego_row_against_the_others() {
        // two rows of features (a, b)
        let e = group_errors(&[1.0, 2.0, 3.0, 4.0], &[0.0; 4], 2);
        assert_eq!(e, vec![10.0, 4.0, 6.0, 3.0, 7.0]);
        assert_eq!(group_dims(4, 2), vec![4, 2, 2, 2, 2]);
        let names = group_names(&["a".into(), "b".into()], true);
        assert_eq!(names, ["all", "a", "b", "ego row", "other rows"]);
    }

    #[test]
    fn one_copy_is_an_error() {
        let spec = SpreadSpec {
            episodes: 1,
            branch_every: 3,
            branches: 1,
            horizon: 5,
            seed: 0,
        };
        let e = walk_spread(ActMode::Sample, &spec).unwrap_err();
        assert!(e.to_string().contains("at least 2 copies"), "{e}");
    }
}
