//! Many environments stepped together with rayon, each resetting itself when its episode ends.
//!
//! Episode `e` always starts from seed `derive(seed, [e])`, and environment `i` plays episodes
//! `i, i + n, i + 2n, ...`, so results do not depend on thread count or completion order, and
//! two policies evaluated with the same seed meet the same traffic.

use super::env::{Env, EnvStep};
use crate::util::rng::derive;
use rayon::prelude::*;

/// Summary of one finished episode.
#[derive(Clone, Debug, PartialEq)]
pub struct Episode {
    pub index: u64,
    pub seed: u64,
    pub env: usize,
    pub ret: f64,
    pub len: usize,
    pub crashed: bool,
    /// Sum of the `high_speed_reward` parts (divide by `len` for the mean).
    pub high_speed: f64,
    pub truncated: bool,
}

pub struct Runner<E: Env> {
    pub envs: Vec<E>,
    /// Current observation of every env, `[n, obs_dim]` row-major.
    pub obs: Vec<f32>,
    seed: u64,
    episode: Vec<u64>,
    ret: Vec<f64>,
    len: Vec<usize>,
    high_speed: Vec<f64>,
    /// Episodes at or past this index are not started (the env goes idle).
    limit: Option<u64>,
    active: Vec<bool>,
}

pub fn episode_seed(seed: u64, index: u64) -> u64 {
    derive(seed, &[index])
}

impl<E: Env> Runner<E> {
    /// Starts episode `i` in env `i`; with `limit`, only episodes below it are ever played.
    pub fn new(envs: Vec<E>, seed: u64, limit: Option<u64>) -> Runner<E> {
        Self::starting_at(envs, seed, 0, limit)
    }

    /// Starts episode `first + i` in env `i` (a shard's block of episodes).
    pub fn starting_at(mut envs: Vec<E>, seed: u64, first: u64, limit: Option<u64>) -> Runner<E> {
        let n = envs.len();
        let obs_dim = envs[0].obs_dim();
        let active: Vec<bool> = (first..first + n as u64)
            .map(|i| limit.is_none_or(|l| i < l))
            .collect();
        let firsts: Vec<Vec<f32>> = envs
            .par_iter_mut()
            .enumerate()
            .map(|(i, e)| {
                if active[i] {
                    e.reset(episode_seed(seed, first + i as u64))
                } else {
                    vec![0.0; obs_dim]
                }
            })
            .collect();
        Runner {
            envs,
            obs: firsts.concat(),
            seed,
            episode: (first..first + n as u64).collect(),
            ret: vec![0.0; n],
            len: vec![0; n],
            high_speed: vec![0.0; n],
            limit,
            active,
        }
    }

    pub fn n(&self) -> usize {
        self.envs.len()
    }

    pub fn obs_dim(&self) -> usize {
        self.envs[0].obs_dim()
    }

    pub fn is_active(&self, i: usize) -> bool {
        self.active[i]
    }

    pub fn any_active(&self) -> bool {
        self.active.iter().any(|a| *a)
    }

    /// The seed of the episode env `i` is playing.
    pub fn current_seed(&self, i: usize) -> u64 {
        episode_seed(self.seed, self.episode[i])
    }

    pub fn current_episode(&self, i: usize) -> u64 {
        self.episode[i]
    }

    /// Steps every active env with its action (idle envs ignore theirs). Returns each env's
    /// step (None when idle) and the episodes that ended; ended envs are already reset, so
    /// `self.obs` holds their next episode's first observation while the returned step keeps
    /// the terminal one.
    pub fn step(&mut self, actions: &[usize]) -> (Vec<Option<EnvStep>>, Vec<Episode>) {
        let active = &self.active;
        let steps: Vec<Option<EnvStep>> = self
            .envs
            .par_iter_mut()
            .zip(actions.par_iter())
            .enumerate()
            .map(|(i, (e, &a))| active[i].then(|| e.step(a)))
            .collect();
        let n = self.n();
        let d = self.obs_dim();
        let mut done = Vec::new();
        let mut to_reset = Vec::new();
        for (i, s) in steps.iter().enumerate() {
            let Some(s) = s else { continue };
            self.ret[i] += s.reward;
            self.len[i] += 1;
            self.high_speed[i] += s.high_speed_reward;
            self.obs[i * d..(i + 1) * d].copy_from_slice(&s.obs);
            if s.terminated || s.truncated {
                done.push(Episode {
                    index: self.episode[i],
                    seed: self.current_seed(i),
                    env: i,
                    ret: self.ret[i],
                    len: self.len[i],
                    crashed: s.crashed,
                    high_speed: self.high_speed[i],
                    truncated: s.truncated && !s.terminated,
                });
                self.ret[i] = 0.0;
                self.len[i] = 0;
                self.high_speed[i] = 0.0;
                self.episode[i] += n as u64;
                if self.limit.is_some_and(|l| self.episode[i] >= l) {
                    self.active[i] = false;
                } else {
                    to_reset.push(i);
                }
            }
        }
        let seeds: Vec<(usize, u64)> = to_reset
            .iter()
            .map(|&i| (i, self.current_seed(i)))
            .collect();
        let firsts: Vec<(usize, Vec<f32>)> = self
            .envs
            .par_iter_mut()
            .enumerate()
            .filter_map(|(i, e)| {
                seeds
                    .iter()
                    .find(|(j, _)| *j == i)
                    .map(|&(_, s)| (i, e.reset(s)))
            })
            .collect();
        for (i, o) in firsts {
            self.obs[i * d..(i + 1) * d].copy_from_slice(&o);
        }
        (steps, done)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rollout::env::MatchEnv;

    fn play(n_envs: usize, threads: usize) -> Vec<Episode> {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let envs = (0..n_envs).map(|_| MatchEnv::new(3, 4)).collect();
            let mut r = Runner::new(envs, 9, Some(10));
            let mut all = Vec::new();
            while r.any_active() {
                // Always action 0: earns whenever the target is 0.
                let (_, done) = r.step(&vec![0; n_envs]);
                all.extend(done);
            }
            all.sort_by_key(|e| e.index);
            all
        })
    }

    #[test]
    fn episodes_do_not_depend_on_env_or_thread_count() {
        let a = play(3, 1);
        let b = play(4, 2);
        assert_eq!(a.len(), 10);
        let strip = |v: &[Episode]| -> Vec<(u64, u64, f64, usize)> {
            v.iter().map(|e| (e.index, e.seed, e.ret, e.len)).collect()
        };
        assert_eq!(strip(&a), strip(&b));
        assert!(a.iter().all(|e| e.len == 4 && e.truncated));
    }
}
