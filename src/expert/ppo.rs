//! Clipped PPO with GAE on vectorised environments (the paper's expert, trained with
//! Stable-Baselines3 there). Defaults follow highway-env's own SB3 PPO example
//! (`scripts/sb3_highway_ppo.py`: net_arch pi=[256,256] vf=[256,256], lr 5e-4, batch 64,
//! 10 epochs, gamma 0.8, n_steps = 64 * 12 / n_cpu with n_cpu = 6, total 2e4 steps) and SB3's
//! PPO defaults for the rest (gae_lambda 0.95, clip 0.2, ent_coef 0, vf_coef 0.5,
//! max_grad_norm 0.5, Adam eps 1e-5, advantages normalised per minibatch, timeouts bootstrapped).

use super::mlp::Mlp;
use super::optim::Adam;
use super::policy::{Policy, softmax_rows};
use crate::rollout::env::Env;
use crate::rollout::runner::{Episode, Runner};
use crate::util::rng::Stream;
use anyhow::{Result, bail};
use serde::{Deserialize, Serialize};

/// `[expert]`: the PPO expert.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ExpertConfig {
    /// Environments stepped in parallel. Default 6 (the SB3 example's n_cpu).
    pub n_envs: usize,
    /// Steps per environment per rollout. Default 128 (64 * 12 / 6).
    pub n_steps: usize,
    /// Minibatch size. Default 64.
    pub batch_size: usize,
    /// Passes over each rollout. Default 10.
    pub n_epochs: usize,
    /// Adam learning rate. Default 5e-4.
    pub learning_rate: f32,
    /// Discount. Default 0.8.
    pub gamma: f64,
    /// GAE lambda. Default 0.95.
    pub gae_lambda: f64,
    /// PPO clip range. Default 0.2.
    pub clip_range: f32,
    /// Entropy bonus weight. Default 0.0.
    pub ent_coef: f32,
    /// Value loss weight. Default 0.5.
    pub vf_coef: f32,
    /// Global gradient-norm clip. Default 0.5.
    pub max_grad_norm: f32,
    /// Adam epsilon. Default 1e-5.
    pub adam_eps: f32,
    /// Hidden layer widths of both nets. Default [256, 256].
    pub hidden: Vec<usize>,
    /// Environment steps to train for. Default 20000.
    pub total_timesteps: usize,
    /// Write a checkpoint every this many rollouts (0: only at the end). Default 10.
    pub checkpoint_every: usize,
    /// Episodes per policy in `adaplan eval expert`. Default 100.
    pub eval_episodes: usize,
}

impl Default for ExpertConfig {
    fn default() -> Self {
        Self {
            n_envs: 6,
            n_steps: 128,
            batch_size: 64,
            n_epochs: 10,
            learning_rate: 5e-4,
            gamma: 0.8,
            gae_lambda: 0.95,
            clip_range: 0.2,
            ent_coef: 0.0,
            vf_coef: 0.5,
            max_grad_norm: 0.5,
            adam_eps: 1e-5,
            hidden: vec![256, 256],
            total_timesteps: 20_000,
            checkpoint_every: 10,
            eval_episodes: 100,
        }
    }
}

impl ExpertConfig {
    pub fn validate(&self) -> Result<()> {
        let pos = [
            ("n_envs", self.n_envs),
            ("n_steps", self.n_steps),
            ("batch_size", self.batch_size),
            ("n_epochs", self.n_epochs),
            ("total_timesteps", self.total_timesteps),
        ];
        for (k, v) in pos {
            if v == 0 {
                bail!("key `expert.{k}`: must be at least 1");
            }
        }
        if self.hidden.is_empty() || self.hidden.contains(&0) {
            bail!(
                "key `expert.hidden`: needs one or more positive widths, got {:?}",
                self.hidden
            );
        }
        let unit = [("gamma", self.gamma), ("gae_lambda", self.gae_lambda)];
        for (k, v) in unit {
            if !(0.0..=1.0).contains(&v) {
                bail!("key `expert.{k}`: must be in [0, 1], got {v}");
            }
        }
        let finite = [
            ("learning_rate", self.learning_rate),
            ("clip_range", self.clip_range),
            ("max_grad_norm", self.max_grad_norm),
            ("adam_eps", self.adam_eps),
        ];
        for (k, v) in finite {
            if !(v.is_finite() && v > 0.0) {
                bail!("key `expert.{k}`: must be a positive number, got {v}");
            }
        }
        Ok(())
    }
}

/// One row of the learning curve.
#[derive(Clone, Debug, Serialize)]
pub struct CurveRow {
    pub timesteps: usize,
    pub episodes: usize,
    /// Mean return and length of the last (up to) 100 finished episodes.
    pub mean_return: f64,
    pub mean_length: f64,
    pub policy_loss: f64,
    pub value_loss: f64,
    pub entropy: f64,
    pub approx_kl: f64,
    pub clip_fraction: f64,
    pub steps_per_s: f64,
}

impl CurveRow {
    pub const CSV_HEADER: &str = "timesteps,episodes,mean_return,mean_length,policy_loss,value_loss,entropy,approx_kl,clip_fraction,steps_per_s";

    pub fn csv(&self) -> String {
        format!(
            "{},{},{:.5},{:.3},{:.6},{:.6},{:.5},{:.6},{:.4},{:.1}",
            self.timesteps,
            self.episodes,
            self.mean_return,
            self.mean_length,
            self.policy_loss,
            self.value_loss,
            self.entropy,
            self.approx_kl,
            self.clip_fraction,
            self.steps_per_s
        )
    }
}

/// The rollout buffer: `[n_steps, n_envs]` in time-major order.
struct Rollout {
    obs: Vec<f32>,
    actions: Vec<usize>,
    logp: Vec<f32>,
    values: Vec<f32>,
    rewards: Vec<f64>,
    /// The episode ended at this step (terminated or truncated).
    dones: Vec<bool>,
    advantages: Vec<f32>,
    returns: Vec<f32>,
}

/// The training state: policy, optimiser, environments, counters.
pub struct Ppo<E: Env> {
    pub cfg: ExpertConfig,
    pub policy: Policy,
    adam: Adam,
    runner: Runner<E>,
    streams: Vec<Stream>,
    shuffle: Stream,
    pub timesteps: usize,
    pub recent: std::collections::VecDeque<Episode>,
    pub episodes: usize,
}

fn flat_grads(pi: &Mlp, vf: &Mlp) -> Vec<f32> {
    pi.params().chain(vf.params()).copied().collect()
}

impl<E: Env> Ppo<E> {
    pub fn new(cfg: &ExpertConfig, seed: u64, envs: Vec<E>) -> Result<Ppo<E>> {
        cfg.validate()?;
        if envs.len() != cfg.n_envs {
            bail!(
                "PPO: {} environments given, config says {}",
                envs.len(),
                cfg.n_envs
            );
        }
        let (obs_dim, n_act) = (envs[0].obs_dim(), envs[0].n_actions());
        let mut init = Stream::new(seed, &[0x1417]);
        let policy = Policy::new(obs_dim, n_act, &cfg.hidden, &mut init);
        let n_params = policy.pi.n_params() + policy.vf.n_params();
        Ok(Ppo {
            adam: Adam::new(n_params, cfg.learning_rate, cfg.adam_eps),
            runner: Runner::new(envs, seed, None),
            streams: (0..cfg.n_envs as u64)
                .map(|i| Stream::new(seed, &[0xAC7, i]))
                .collect(),
            shuffle: Stream::new(seed, &[0x5F1]),
            cfg: cfg.clone(),
            policy,
            timesteps: 0,
            recent: Default::default(),
            episodes: 0,
        })
    }

    fn collect(&mut self) -> Rollout {
        let (n, t) = (self.cfg.n_envs, self.cfg.n_steps);
        let d = self.runner.obs_dim();
        let k = self.policy.n_actions();
        let mut r = Rollout {
            obs: Vec::with_capacity(n * t * d),
            actions: Vec::with_capacity(n * t),
            logp: Vec::with_capacity(n * t),
            values: Vec::with_capacity(n * t),
            rewards: Vec::with_capacity(n * t),
            dones: Vec::with_capacity(n * t),
            advantages: vec![0.0; n * t],
            returns: vec![0.0; n * t],
        };
        for _ in 0..t {
            let obs = self.runner.obs.clone();
            let probs = self.policy.probs(&obs, n);
            let values = self.policy.values(&obs, n);
            let actions: Vec<usize> = probs
                .chunks(k)
                .zip(self.streams.iter_mut())
                .map(|(p, s)| s.categorical(p))
                .collect();
            let (steps, done) = self.runner.step(&actions);
            for (i, s) in steps.into_iter().enumerate() {
                let s = s.expect("training envs never go idle");
                let mut reward = s.reward;
                if s.truncated && !s.terminated {
                    // A time limit is not a real end: bootstrap from the value of the state
                    // the episode was cut at.
                    reward += self.cfg.gamma * self.policy.values(&s.obs, 1)[0] as f64;
                }
                r.rewards.push(reward);
                r.dones.push(s.terminated || s.truncated);
                r.actions.push(actions[i]);
                r.logp.push(probs[i * k + actions[i]].max(1e-30).ln());
            }
            r.values.extend_from_slice(&values);
            r.obs.extend_from_slice(&obs);
            for e in done {
                self.episodes += 1;
                self.recent.push_back(e);
                if self.recent.len() > 100 {
                    self.recent.pop_front();
                }
            }
        }
        self.timesteps += n * t;
        // GAE backwards in time; `next` is the value after the last step.
        let last = self.policy.values(&self.runner.obs, n);
        let mut gae = vec![0f64; n];
        for step in (0..t).rev() {
            for i in 0..n {
                let j = step * n + i;
                let not_done = if r.dones[j] { 0.0 } else { 1.0 };
                let next_v = if step + 1 == t {
                    last[i] as f64
                } else {
                    r.values[j + n] as f64
                };
                let delta = r.rewards[j] + self.cfg.gamma * next_v * not_done - r.values[j] as f64;
                gae[i] = delta + self.cfg.gamma * self.cfg.gae_lambda * not_done * gae[i];
                r.advantages[j] = gae[i] as f32;
                r.returns[j] = (gae[i] + r.values[j] as f64) as f32;
            }
        }
        r
    }

    /// One rollout and its update; returns the curve row.
    pub fn iterate(&mut self) -> CurveRow {
        let t0 = std::time::Instant::now();
        let r = self.collect();
        let stats = self.update(&r);
        let (mean_return, mean_length) = if self.recent.is_empty() {
            (f64::NAN, f64::NAN)
        } else {
            let m = self.recent.len() as f64;
            (
                self.recent.iter().map(|e| e.ret).sum::<f64>() / m,
                self.recent.iter().map(|e| e.len as f64).sum::<f64>() / m,
            )
        };
        CurveRow {
            timesteps: self.timesteps,
            episodes: self.episodes,
            mean_return,
            mean_length,
            policy_loss: stats[0],
            value_loss: stats[1],
            entropy: stats[2],
            approx_kl: stats[3],
            clip_fraction: stats[4],
            steps_per_s: (self.cfg.n_envs * self.cfg.n_steps) as f64 / t0.elapsed().as_secs_f64(),
        }
    }

    /// Minibatch epochs over the rollout; returns mean [pg loss, v loss, entropy, kl, clip frac].
    fn update(&mut self, r: &Rollout) -> [f64; 5] {
        let total = r.actions.len();
        let d = self.policy.obs_dim();
        let k = self.policy.n_actions();
        let clip = self.cfg.clip_range;
        let mut idx: Vec<usize> = (0..total).collect();
        let mut sums = [0f64; 5];
        let mut batches = 0;
        for _ in 0..self.cfg.n_epochs {
            self.shuffle.shuffle(&mut idx);
            for mb in idx.chunks(self.cfg.batch_size) {
                let b = mb.len();
                let obs: Vec<f32> = mb
                    .iter()
                    .flat_map(|&j| r.obs[j * d..(j + 1) * d].iter().copied())
                    .collect();
                let mut adv: Vec<f32> = mb.iter().map(|&j| r.advantages[j]).collect();
                if b > 1 {
                    let mean = adv.iter().sum::<f32>() / b as f32;
                    let var = adv.iter().map(|a| (a - mean).powi(2)).sum::<f32>() / (b - 1) as f32;
                    let std = var.sqrt() + 1e-8;
                    adv.iter_mut().for_each(|a| *a = (*a - mean) / std);
                }
                let pt = self.policy.pi.forward(&obs, b);
                let probs = softmax_rows(pt.output(), k);
                let vt = self.policy.vf.forward(&obs, b);
                let mut dlogits = vec![0f32; b * k];
                let mut dv = vec![0f32; b];
                let mut s = [0f64; 5];
                for (row, &j) in mb.iter().enumerate() {
                    let p = &probs[row * k..(row + 1) * k];
                    let a = r.actions[j];
                    let logp = p[a].max(1e-30).ln();
                    let ratio = (logp - r.logp[j]).exp();
                    let a_n = adv[row];
                    let unclipped = ratio * a_n;
                    let clipped = ratio.clamp(1.0 - clip, 1.0 + clip) * a_n;
                    s[0] += -(unclipped.min(clipped)) as f64;
                    // Gradient flows only where the unclipped term is the minimum.
                    let active = unclipped <= clipped;
                    let c = if active { -a_n * ratio / b as f32 } else { 0.0 };
                    let ent: f32 = -p
                        .iter()
                        .map(|&q| if q > 0.0 { q * q.ln() } else { 0.0 })
                        .sum::<f32>();
                    s[2] += ent as f64;
                    for (m, &q) in p.iter().enumerate() {
                        let onehot = (m == a) as u8 as f32;
                        let lq = if q > 0.0 { q.ln() } else { 0.0 };
                        // d(-ent_coef * H)/dz_m = ent_coef * q_m (ln q_m + H)
                        dlogits[row * k + m] =
                            c * (onehot - q) + self.cfg.ent_coef * q * (lq + ent) / b as f32;
                    }
                    let v = vt.output()[row];
                    let ret = r.returns[j];
                    s[1] += ((ret - v) * (ret - v)) as f64;
                    dv[row] = self.cfg.vf_coef * 2.0 * (v - ret) / b as f32;
                    s[3] += ((ratio - 1.0) - (logp - r.logp[j])) as f64;
                    s[4] += ((ratio - 1.0).abs() > clip) as u8 as f64;
                }
                let gp = self.policy.pi.backward(&pt, &dlogits);
                let gv = self.policy.vf.backward(&vt, &dv);
                let mut g = flat_grads(&gp, &gv);
                let norm = g.iter().map(|x| (*x as f64).powi(2)).sum::<f64>().sqrt() as f32;
                if norm > self.cfg.max_grad_norm {
                    let scale = self.cfg.max_grad_norm / (norm + 1e-6);
                    g.iter_mut().for_each(|x| *x *= scale);
                }
                let mut params = self.policy.pi.param_slices_mut();
                params.extend(self.policy.vf.param_slices_mut());
                self.adam.update(params, &g);
                for (acc, v) in sums.iter_mut().zip(s) {
                    *acc += v / b as f64;
                }
                batches += 1;
            }
        }
        sums.map(|v| v / batches.max(1) as f64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rollout::env::MatchEnv;

    #[test]
    fn learns_to_read_the_observation() {
        let cfg = ExpertConfig {
            n_envs: 4,
            n_steps: 64,
            hidden: vec![32, 32],
            learning_rate: 3e-3,
            ..Default::default()
        };
        let envs = (0..4).map(|_| MatchEnv::new(3, 8)).collect();
        let mut ppo = Ppo::new(&cfg, 1, envs).unwrap();
        let first = ppo.iterate();
        let mut last = first.clone();
        for _ in 0..25 {
            last = ppo.iterate();
        }
        // Random play earns 8/3 per episode; a policy that reads the one-hot earns 8.
        assert!(first.mean_return < 4.0, "{first:?}");
        assert!(last.mean_return > 7.0, "{last:?}");
    }

    #[test]
    fn same_seed_same_policy() {
        let cfg = ExpertConfig {
            n_envs: 2,
            n_steps: 16,
            hidden: vec![8],
            ..Default::default()
        };
        let run = || {
            let envs = (0..2).map(|_| MatchEnv::new(3, 5)).collect();
            let mut p = Ppo::new(&cfg, 5, envs).unwrap();
            p.iterate();
            p.iterate();
            p.policy
        };
        assert_eq!(run(), run());
    }

    #[test]
    fn bad_config_values_are_named() {
        let cfg = ExpertConfig {
            gamma: 1.5,
            ..Default::default()
        };
        assert!(
            cfg.validate()
                .unwrap_err()
                .to_string()
                .contains("expert.gamma")
        );
    }
}
