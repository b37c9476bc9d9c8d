//! Rolling the expert in many environments until the dataset holds enough steps.
//!
//! Episode `e` is played from `episode_seed(seed, e)` with action noise from its own stream, so
//! the dataset is the first E episodes in index order whatever the number of environments.
//! With a shield, each proposed action is checked by lookahead first (`expert::shield`); the
//! dataset records what was executed, and its effective action (IDLE where it changed nothing).

use super::dataset::{Dataset, EpisodeData};
use crate::expert::policy::{ActMode, Policy, choose};
use crate::expert::shield::{ShieldConfig, verdicts};
use crate::rollout::env::Env;
use crate::rollout::runner::Runner;
use crate::util::rng::Stream;
use anyhow::Result;
use std::collections::BTreeMap;

/// How the data policy acted, over every step it took (including episodes past the dataset).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct GenStats {
    pub decisions: u64,
    /// Proposals the shield replaced.
    pub vetoes: u64,
    /// Steps where no action's lookahead was crash-free.
    pub unsafe_steps: u64,
}

impl GenStats {
    pub fn veto_rate(&self) -> f64 {
        self.vetoes as f64 / self.decisions.max(1) as f64
    }
}

/// How the data policy acts: the expert's actions drawn as `mode` says, through `shield` where
/// there is one.
#[derive(Clone, Copy)]
pub struct Acting<'a> {
    pub mode: ActMode,
    pub shield: Option<&'a ShieldConfig>,
}

/// Plays episodes until the first E complete episodes hold at least `target_steps` transitions.
/// `on_progress(steps_done)` is called after every batch step.
pub fn generate<E: Env + Sync>(
    policy: &Policy,
    Acting { mode, shield }: Acting,
    envs: Vec<E>,
    seed: u64,
    target_steps: usize,
    source: String,
    mut on_progress: impl FnMut(usize),
) -> Result<(Dataset, GenStats)> {
    let n = envs.len();
    let (d, k) = (envs[0].obs_dim(), envs[0].n_actions());
    let mut runner = Runner::new(envs, seed, None);
    let noise = |e: u64| Stream::new(seed, &[0xDA7A, e]);
    let mut streams: Vec<(u64, Stream)> = (0..n as u64).map(|i| (i, noise(i))).collect();
    let mut open: Vec<EpisodeData> = (0..n).map(|i| fresh(runner.current_seed(i))).collect();
    let mut done: BTreeMap<u64, EpisodeData> = BTreeMap::new();
    let mut collected = 0usize;
    let mut stats = GenStats::default();
    loop {
        // The prefix 0..E of finished episodes, once it is long enough, is the dataset.
        let mut prefix = 0usize;
        let mut count = 0u64;
        while let Some(ep) = done.get(&count) {
            prefix += ep.actions.len();
            count += 1;
            if prefix >= target_steps {
                break;
            }
        }
        if prefix >= target_steps {
            let mut ds = Dataset::new(d, k, source);
            for (_, ep) in done.into_iter().take(count as usize) {
                ds.push(ep);
            }
            return Ok((ds, stats));
        }
        let obs = runner.obs.clone();
        let probs = policy.probs(&obs, n);
        let mut proposed = Vec::with_capacity(n);
        for i in 0..n {
            let ep = runner.current_episode(i);
            if streams[i].0 != ep {
                streams[i] = (ep, noise(ep));
            }
            let row = &probs[i * k..(i + 1) * k];
            proposed.push(choose(row, mode, &mut streams[i].1));
        }
        let actions: Vec<usize> = match shield {
            None => proposed,
            Some(cfg) => {
                let mut out = Vec::with_capacity(n);
                for v in verdicts(&runner.envs, &proposed, &probs, cfg)? {
                    stats.vetoes += v.vetoed as u64;
                    stats.unsafe_steps += !v.safe as u64;
                    out.push(v.action);
                }
                out
            }
        };
        stats.decisions += n as u64;
        let effective: Vec<usize> = (0..n)
            .map(|i| runner.envs[i].effective_action(actions[i]))
            .collect();
        let index: Vec<u64> = (0..n).map(|i| runner.current_episode(i)).collect();
        let (steps, _) = runner.step(&actions);
        for (i, s) in steps.into_iter().enumerate() {
            let s = s.expect("dataset envs never go idle");
            let ep = &mut open[i];
            ep.observations.extend_from_slice(&obs[i * d..(i + 1) * d]);
            ep.actions.push(actions[i] as i64);
            ep.effective.push(effective[i] as i64);
            ep.rewards.push(s.reward as f32);
            collected += 1;
            if s.terminated || s.truncated {
                ep.terminated = s.terminated;
                ep.truncated = s.truncated;
                let next = fresh(runner.current_seed(i));
                done.insert(index[i], std::mem::replace(ep, next));
            }
        }
        on_progress(collected);
    }
}

fn fresh(seed: u64) -> EpisodeData {
    EpisodeData {
        seed,
        ..Default::default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rollout::env::MatchEnv;

    fn make(n_envs: usize) -> Dataset {
        let mut rng = Stream::new(2, &[]);
        let policy = Policy::new(3, 3, &[8], &mut rng);
        let envs = (0..n_envs).map(|_| MatchEnv::new(3, 5)).collect();
        generate(
            &policy,
            Acting {
                mode: ActMode::Sample,
                shield: None,
            },
            envs,
            11,
            23,
            "{}".into(),
            |_| {},
        )
        .unwrap()
        .0
    }

    #[test]
    fn same_dataset_for_any_env_count() {
        let a = make(2);
        let b = make(5);
        assert_eq!(a, b);
        // 23 steps of 5-step episodes: the first 5 episodes.
        assert_eq!((a.n_episodes(), a.len()), (5, 25));
        assert!(a.timeouts.iter().filter(|&&t| t).count() == 5);
        // Observations are those seen before acting: the one-hot of the rewarded action.
        let hits = (0..a.len())
            .filter(|&t| a.obs(t)[a.actions[t] as usize] == 1.0)
            .count();
        let rewarded = a.rewards.iter().filter(|&&r| r == 1.0).count();
        assert_eq!(hits, rewarded);
    }
}
