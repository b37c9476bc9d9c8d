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
