//! Judging a policy: N seeded episodes against the random and always-IDLE baselines, so one can
//! see the expert is good before it makes the dataset.

use super::env::Env;
use super::policy::{ActMode, Policy};
use super::runner::{Episode, Runner};
use crate::util::rng::Stream;
use serde::Serialize;

/// Who picks the actions.
pub enum Actor<'a> {
    Policy(&'a Policy, ActMode),
    Random,
    Constant(usize),
}

impl Actor<'_> {
    pub fn label(&self) -> String {
        match self {
            Actor::Policy(_, ActMode::Greedy) => "expert (greedy)".into(),
            Actor::Policy(_, ActMode::Sample) => "expert (sampled)".into(),
            Actor::Policy(_, ActMode::EpsilonGreedy(e)) => format!("expert (eps-greedy {e})"),
            Actor::Random => "random".into(),
            Actor::Constant(1) => "always IDLE".into(),
            Actor::Constant(a) => format!("always action {a}"),
        }
    }
}

/// Plays episodes 0..n with `actor`; returns them in index order.
pub fn play<E: Env>(
    envs: Vec<E>,
    seed: u64,
    n: u64,
    actor: &Actor,
    mut progress: impl FnMut(usize),
) -> Vec<Episode> {
    let k = envs[0].n_actions();
    let mut runner = Runner::new(envs, seed, Some(n));
    let mut streams: Vec<(u64, Stream)> = Vec::new();
    let mut out = Vec::new();
    while runner.any_active() {
        let m = runner.n();
        // Per-episode action streams keep random play independent of env count.
        streams.resize_with(m, || (u64::MAX, Stream::new(0, &[])));
        for (i, s) in streams.iter_mut().enumerate() {
            let e = runner.current_episode(i);
            if s.0 != e {
                *s = (e, Stream::new(seed, &[0xAC7, e]));
            }
        }
        let actions: Vec<usize> = match actor {
            Actor::Policy(p, mode) => {
                let probs = p.probs(&runner.obs, m);
                probs
                    .chunks(k)
                    .zip(streams.iter_mut())
                    .map(|(row, (_, s))| super::policy::choose(row, *mode, s))
                    .collect()
            }
            Actor::Random => streams.iter_mut().map(|(_, s)| s.below(k)).collect(),
            Actor::Constant(a) => vec![*a; m],
        };
        let (_, done) = runner.step(&actions);
        out.extend(done);
        progress(out.len());
    }
    out.sort_by_key(|e| e.index);
    out
}

#[derive(Clone, Debug, Serialize)]
pub struct PolicyScore {
    pub policy: String,
    pub episodes: usize,
    pub mean_length: f64,
    pub collision_rate: f64,
    /// Mean episode return.
    pub mean_reward: f64,
    pub mean_high_speed_reward: f64,
}

pub fn score(label: String, eps: &[Episode]) -> PolicyScore {
    let n = eps.len().max(1) as f64;
    PolicyScore {
        policy: label,
        episodes: eps.len(),
        mean_length: eps.iter().map(|e| e.len as f64).sum::<f64>() / n,
        collision_rate: eps.iter().filter(|e| e.crashed).count() as f64 / n,
        mean_reward: eps.iter().map(|e| e.ret).sum::<f64>() / n,
        mean_high_speed_reward: eps
            .iter()
            .map(|e| e.high_speed / e.len.max(1) as f64)
            .sum::<f64>()
            / n,
    }
}

pub fn table(rows: &[PolicyScore]) -> String {
    let mut s = String::from(
        "| policy | episodes | mean length | collision rate | mean reward | mean high-speed reward |\n|---|---:|---:|---:|---:|---:|\n",
    );
    for r in rows {
        s += &format!(
            "| {} | {} | {:.2} | {:.3} | {:.3} | {:.3} |\n",
            r.policy,
            r.episodes,
            r.mean_length,
            r.collision_rate,
            r.mean_reward,
            r.mean_high_speed_reward
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::expert::env::MatchEnv;

    #[test]
    fn baselines_score_as_expected_on_the_matching_game() {
        let mk = || (0..3).map(|_| MatchEnv::new(4, 10)).collect::<Vec<_>>();
        let idle = score(
            "idle".into(),
            &play(mk(), 1, 40, &Actor::Constant(1), |_| {}),
        );
        let random = score("random".into(), &play(mk(), 1, 40, &Actor::Random, |_| {}));
        // Either earns about 1 in 4 steps of a 10-step episode.
        assert!((idle.mean_reward - 2.5).abs() < 0.6, "{idle:?}");
        assert!((random.mean_reward - 2.5).abs() < 0.6, "{random:?}");
        assert_eq!(idle.mean_length, 10.0);
        assert!(table(&[idle, random]).contains("| random | 40 |"));
    }
}
