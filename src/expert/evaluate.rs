//! Judging a policy: N seeded episodes against the random, always-IDLE and always-SLOWER
//! baselines, so one can see the data policy is good before it makes the dataset.

use super::policy::{ActMode, Policy};
use super::shield::{ShieldConfig, verdicts};
use crate::rollout::env::Env;
use crate::rollout::runner::{Episode, Runner};
use crate::util::rng::Stream;
use anyhow::Result;
use serde::Serialize;

/// Who picks the actions.
pub enum Actor<'a> {
    Policy(&'a Policy, ActMode),
    /// The policy's proposals (drawn as the mode says) through the lookahead shield.
    Shielded(&'a Policy, ActMode, &'a ShieldConfig),
    Random,
    Constant(usize),
}

impl Actor<'_> {
    pub fn label(&self) -> String {
        match self {
            Actor::Policy(_, ActMode::Greedy) => "expert (greedy)".into(),
            Actor::Policy(_, ActMode::Sample) => "expert (sampled)".into(),
            Actor::Policy(_, ActMode::EpsilonGreedy(e)) => format!("expert (eps-greedy {e})"),
            Actor::Shielded(p, mode, _) => {
                let base = Actor::Policy(p, *mode).label();
                format!("shielded {}", base.trim_start_matches("expert "))
            }
            Actor::Random => "random".into(),
            Actor::Constant(1) => "always IDLE".into(),
            Actor::Constant(4) => "always SLOWER".into(),
            Actor::Constant(a) => format!("always action {a}"),
        }
    }
}

/// Episodes played, and the shield's share of vetoed proposals where the actor has one.
pub struct Played {
    pub episodes: Vec<Episode>,
    pub veto_rate: Option<f64>,
}

/// Plays episodes 0..n with `actor`; returns them in index order.
pub fn play<E: Env + Sync>(
    envs: Vec<E>,
    seed: u64,
    n: u64,
    actor: &Actor,
    mut progress: impl FnMut(usize),
) -> Result<Played> {
    let k = envs[0].n_actions();
    let mut runner = Runner::new(envs, seed, Some(n));
    let mut streams: Vec<(u64, Stream)> = Vec::new();
    let mut out = Vec::new();
    let (mut vetoes, mut decisions) = (0u64, 0u64);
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
            Actor::Policy(p, mode) | Actor::Shielded(p, mode, _) => {
                let probs = p.probs(&runner.obs, m);
                let proposed: Vec<usize> = probs
                    .chunks(k)
                    .zip(streams.iter_mut())
                    .map(|(row, (_, s))| super::policy::choose(row, *mode, s))
                    .collect();
                match actor {
                    Actor::Shielded(_, _, cfg) => {
                        let v = verdicts(&runner.envs, &proposed, &probs, cfg)?;
                        // idle environments (past the last episode) are not decisions
                        for (i, v) in v.iter().enumerate() {
                            if runner.is_active(i) {
                                vetoes += v.vetoed as u64;
                                decisions += 1;
                            }
                        }
                        v.iter().map(|v| v.action).collect()
                    }
                    _ => proposed,
                }
            }
            Actor::Random => streams.iter_mut().map(|(_, s)| s.below(k)).collect(),
            Actor::Constant(a) => vec![*a; m],
        };
        let (_, done) = runner.step(&actions);
        out.extend(done);
        progress(out.len());
    }
    out.sort_by_key(|e| e.index);
    Ok(Played {
        episodes: out,
        veto_rate: matches!(actor, Actor::Shielded(..))
            .then(|| vetoes as f64 / decisions.max(1) as f64),
    })
}

#[derive(Clone, Debug, Serialize)]
pub struct PolicyScore {
    pub policy: String,
    /// The policy that makes the dataset (`[data]`).
    pub data_policy: bool,
    pub episodes: usize,
    pub mean_length: f64,
    pub collision_rate: f64,
    /// Mean episode return.
    pub mean_reward: f64,
    pub mean_high_speed_reward: f64,
    /// The shield's share of vetoed proposals (null for a policy without one).
    pub veto_rate: Option<f64>,
}

pub fn score(label: String, eps: &[Episode]) -> PolicyScore {
    let n = eps.len().max(1) as f64;
    PolicyScore {
        policy: label,
        data_policy: false,
        veto_rate: None,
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
        "| policy | episodes | mean length | collision rate | mean reward | mean high-speed reward | shield veto rate |\n|---|---:|---:|---:|---:|---:|---:|\n",
    );
    for r in rows {
        let name = if r.data_policy {
            format!("**{}** (data policy)", r.policy)
        } else {
            r.policy.clone()
        };
        s += &format!(
            "| {name} | {} | {:.2} | {:.3} | {:.3} | {:.3} | {} |\n",
            r.episodes,
            r.mean_length,
            r.collision_rate,
            r.mean_reward,
            r.mean_high_speed_reward,
            r.veto_rate
                .map_or("-".to_string(), |v| format!("{:.2} %", 100.0 * v))
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rollout::env::MatchEnv;

    #[test]
    fn baselines_score_as_expected_on_the_matching_game() {
        let mk = || (0..3).map(|_| MatchEnv::new(4, 10)).collect::<Vec<_>>();
        let eps = |a: &Actor| play(mk(), 1, 40, a, |_| {}).unwrap().episodes;
        let idle = score("idle".into(), &eps(&Actor::Constant(1)));
        let random = score("random".into(), &eps(&Actor::Random));
        // Either earns about 1 in 4 steps of a 10-step episode.
        assert!((idle.mean_reward - 2.5).abs() < 0.6, "{idle:?}");
        assert!((random.mean_reward - 2.5).abs() < 0.6, "{random:?}");
        assert_eq!(idle.mean_length, 10.0);
        assert!(table(&[idle, random]).contains("| random | 40 |"));
    }

    #[test]
    fn a_shield_needs_an_environment_that_looks_ahead() {
        let mk = || (0..2).map(|_| MatchEnv::new(4, 5)).collect::<Vec<_>>();
        let mut rng = Stream::new(3, &[]);
        let p = Policy::new(4, 4, &[8], &mut rng);
        let sh = ShieldConfig::default();
        let e = play(
            mk(),
            1,
            4,
            &Actor::Shielded(&p, ActMode::Sample, &sh),
            |_| {},
        )
        .err()
        .unwrap();
        assert!(e.to_string().contains("cannot look ahead"), "{e}");
    }

    #[test]
    fn the_shielded_expert_on_the_highway_reports_its_veto_rate() {
        let cfg = crate::sim::EnvConfig::default();
        let envs = crate::rollout::env::highway_envs(&cfg, 2).unwrap();
        let mut rng = Stream::new(3, &[]);
        let p = Policy::new(25, 5, &[16], &mut rng);
        let sh = ShieldConfig {
            horizon: 2,
            ..Default::default()
        };
        let actor = Actor::Shielded(&p, ActMode::Sample, &sh);
        assert_eq!(actor.label(), "shielded (sampled)");
        let played = play(envs, 5, 2, &actor, |_| {}).unwrap();
        assert_eq!(played.episodes.len(), 2);
        let v = played.veto_rate.unwrap();
        assert!((0.0..=1.0).contains(&v), "{v}");
        let mut row = score(actor.label(), &played.episodes);
        row.data_policy = true;
        row.veto_rate = played.veto_rate;
        let json = serde_json::to_string(&[row]).unwrap();
        for k in [
            "\"policy\":\"shielded (sampled)\"",
            "\"data_policy\":true",
            "\"episodes\":2",
            "\"mean_length\"",
            "\"collision_rate\"",
            "\"mean_reward\"",
            "\"mean_high_speed_reward\"",
            "\"veto_rate\"",
        ] {
            assert!(json.contains(k), "{k} missing from {json}");
        }
    }
}
