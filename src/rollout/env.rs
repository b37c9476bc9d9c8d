//! What the expert needs from an environment, so PPO can train on the highway simulator and
//! on small test environments alike.

/// One transition's outcome.
#[derive(Clone, Debug, PartialEq)]
pub struct EnvStep {
    pub obs: Vec<f32>,
    pub reward: f64,
    pub terminated: bool,
    pub truncated: bool,
    pub crashed: bool,
    /// highway-env's `high_speed_reward` part of the reward (0 where it has no meaning).
    pub high_speed_reward: f64,
}

pub trait Env: Send {
    fn obs_dim(&self) -> usize;
    fn n_actions(&self) -> usize;
    /// Starts an episode from `seed` and returns its first observation.
    fn reset(&mut self, seed: u64) -> Vec<f32>;
    fn step(&mut self, action: usize) -> EnvStep;
    /// The action as (s_t, s_t+1) shows it: IDLE where `action` would change nothing (see
    /// `HighwayEnv::effective_action`); the action itself where the environment cannot tell.
    fn effective_action(&self, action: usize) -> usize {
        action
    }
    /// The shield's choice among `ranked` (proposal first), where the environment can look
    /// ahead; None where it cannot.
    fn shielded(
        &self,
        _ranked: &[usize],
        _cfg: &crate::expert::shield::ShieldConfig,
    ) -> Option<crate::expert::shield::Verdict> {
        None
    }
}

impl Env for crate::sim::HighwayEnv {
    fn obs_dim(&self) -> usize {
        let [rows, cols] = self.obs_shape();
        rows * cols
    }
    fn n_actions(&self) -> usize {
        crate::sim::HighwayEnv::n_actions(self)
    }
    fn reset(&mut self, seed: u64) -> Vec<f32> {
        crate::sim::HighwayEnv::reset(self, seed)
    }
    fn step(&mut self, action: usize) -> EnvStep {
        // Actions come from our own policies, always in 0..n_actions.
        let s = crate::sim::HighwayEnv::step(self, action).expect("action within the action space");
        EnvStep {
            obs: s.obs,
            reward: s.reward,
            terminated: s.terminated,
            truncated: s.truncated,
            crashed: s.info.crashed,
            high_speed_reward: s.info.rewards.high_speed_reward,
        }
    }
    fn effective_action(&self, action: usize) -> usize {
        crate::sim::HighwayEnv::effective_action(self, action)
    }
    fn shielded(
        &self,
        ranked: &[usize],
        cfg: &crate::expert::shield::ShieldConfig,
    ) -> Option<crate::expert::shield::Verdict> {
        Some(crate::expert::shield::shield(self, ranked, cfg))
    }
}

/// `n` highway environments for the stages that roll them.
pub fn highway_envs(
    cfg: &crate::sim::EnvConfig,
    n: usize,
) -> anyhow::Result<Vec<crate::sim::HighwayEnv>> {
    (0..n).map(|_| crate::sim::HighwayEnv::new(cfg)).collect()
}

/// A tiny environment for tests: the observation one-hot encodes the rewarded action, which
/// changes every step; an episode lasts `len` steps. A policy that reads the observation earns
/// `len`, a random one `len / n`.
pub struct MatchEnv {
    pub n: usize,
    pub len: usize,
    t: usize,
    target: usize,
    rng: crate::util::rng::Stream,
}

impl MatchEnv {
    pub fn new(n: usize, len: usize) -> MatchEnv {
        MatchEnv {
            n,
            len,
            t: 0,
            target: 0,
            rng: crate::util::rng::Stream::new(0, &[]),
        }
    }

    fn obs(&self) -> Vec<f32> {
        (0..self.n)
            .map(|i| (i == self.target) as u8 as f32)
            .collect()
    }
}

impl Env for MatchEnv {
    fn obs_dim(&self) -> usize {
        self.n
    }
    fn n_actions(&self) -> usize {
        self.n
    }
    fn reset(&mut self, seed: u64) -> Vec<f32> {
        self.rng = crate::util::rng::Stream::new(seed, &[]);
        self.t = 0;
        self.target = self.rng.below(self.n);
        self.obs()
    }
    fn step(&mut self, action: usize) -> EnvStep {
        let reward = (action == self.target) as u8 as f64;
        self.t += 1;
        self.target = self.rng.below(self.n);
        EnvStep {
            obs: self.obs(),
            reward,
            terminated: false,
            truncated: self.t >= self.len,
            crashed: false,
            high_speed_reward: 0.0,
        }
    }
}
