//! `VecEnv`: N independent environments stepped in parallel with rayon. Each environment has
//! its own generator; results come back in environment order and do not depend on the number
//! of threads (nothing is shared between environments while they step).

use super::config::EnvConfig;
use super::env::{HighwayEnv, Step};
use anyhow::{Result, bail};
use rayon::prelude::*;

/// N environments of one config.
#[derive(Clone, Debug)]
pub struct VecEnv {
    envs: Vec<HighwayEnv>,
    auto_reset: bool,
}

/// splitmix64: decorrelates consecutive integers into seeds.
fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// Per-environment reset seeds derived from one master seed: environment `i` gets the same
/// seed whatever the number of environments.
pub fn env_seeds(master: u64, n: usize) -> Vec<u64> {
    (0..n as u64)
        .map(|i| splitmix64(splitmix64(master) ^ i))
        .collect()
}

impl VecEnv {
    pub fn new(cfg: &EnvConfig, n: usize) -> Result<VecEnv> {
        if n == 0 {
            bail!("VecEnv: needs at least one environment");
        }
        let env = HighwayEnv::new(cfg)?;
        Ok(VecEnv {
            envs: vec![env; n],
            auto_reset: false,
        })
    }

    /// With auto-reset, an environment whose episode ends is reset (without a seed: its
    /// generator goes on) inside `step`; that `Step` then carries the new episode's first
    /// observation in `obs` and the last one in `final_obs`.
    pub fn with_auto_reset(mut self, on: bool) -> Self {
        self.auto_reset = on;
        self
    }

    pub fn len(&self) -> usize {
        self.envs.len()
    }

    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }

    pub fn envs(&self) -> &[HighwayEnv] {
        &self.envs
    }

    /// `reset(seed)` of every environment; one seed per environment.
    pub fn reset(&mut self, seeds: &[u64]) -> Result<Vec<Vec<f32>>> {
        if seeds.len() != self.envs.len() {
            bail!(
                "VecEnv.reset: {} seeds for {} environments",
                seeds.len(),
                self.envs.len()
            );
        }
        Ok(self
            .envs
            .par_iter_mut()
            .zip(seeds.par_iter())
            .map(|(e, &s)| e.reset(s))
            .collect())
    }

    /// One policy step of every environment; one action per environment.
    pub fn step(&mut self, actions: &[usize]) -> Result<Vec<Step>> {
        if actions.len() != self.envs.len() {
            bail!(
                "VecEnv.step: {} actions for {} environments",
                actions.len(),
                self.envs.len()
            );
        }
        let auto = self.auto_reset;
        self.envs
            .par_iter_mut()
            .zip(actions.par_iter())
            .map(|(e, &a)| {
                let mut s = e.step(a)?;
                if auto && s.done() {
                    s.final_obs = Some(std::mem::replace(&mut s.obs, e.reset_unseeded()));
                }
                Ok(s)
            })
            .collect()
    }
}

/// The observations of `steps` stacked into one `[N, rows, features]` buffer, row-major.
pub fn stack_obs(steps: &[Step]) -> Vec<f32> {
    steps.iter().flat_map(|s| s.obs.iter().copied()).collect()
}

/// One `VecEnv` step as flat per-environment arrays (what a learner consumes).
#[derive(Clone, Debug, PartialEq)]
pub struct Batch {
    /// `[N, rows, features]` float32, row-major (for auto-reset steps: the new episode's first).
    pub obs: Vec<f32>,
    pub reward: Vec<f64>,
    pub terminated: Vec<bool>,
    pub truncated: Vec<bool>,
    pub crashed: Vec<bool>,
}

impl Batch {
    pub fn from_steps(steps: &[Step]) -> Batch {
        Batch {
            obs: stack_obs(steps),
            reward: steps.iter().map(|s| s.reward).collect(),
            terminated: steps.iter().map(|s| s.terminated).collect(),
            truncated: steps.iter().map(|s| s.truncated).collect(),
            crashed: steps.iter().map(|s| s.info.crashed).collect(),
        }
    }
}
