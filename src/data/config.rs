//! `[data]`: how the offline dataset is made.

use super::normalizer::NormKind;
use crate::expert::policy::ActMode;
use anyhow::{Result, bail};
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct DataConfig {
    /// Transitions to collect (whole episodes, so slightly more). Default 1000000 (the paper's
    /// N ~ 1e6).
    pub steps: usize,
    /// Environments rolled in parallel. Default 16.
    pub n_envs: usize,
    /// How the expert acts: "sample" (from its distribution: sub-optimal, diverse), "greedy",
    /// or "epsilon" (greedy with a random action with probability `epsilon`). Default "sample".
    pub policy: String,
    /// Random-action probability for policy = "epsilon". Default 0.1.
    pub epsilon: f64,
    /// Normaliser fitted on the observations: "cdf" or "minmax". Default "cdf".
    pub normalizer: NormKind,
    /// Quantile-table size per dimension for the CDF normaliser. Default 1024.
    pub knots: usize,
}

impl Default for DataConfig {
    fn default() -> Self {
        Self {
            steps: 1_000_000,
            n_envs: 16,
            policy: "sample".into(),
            epsilon: 0.1,
            normalizer: NormKind::Cdf,
            knots: 1024,
        }
    }
}

impl DataConfig {
    pub fn mode(&self) -> ActMode {
        match self.policy.as_str() {
            "greedy" => ActMode::Greedy,
            "epsilon" => ActMode::EpsilonGreedy(self.epsilon),
            _ => ActMode::Sample,
        }
    }

    pub fn validate(&self) -> Result<()> {
        if !["sample", "greedy", "epsilon"].contains(&self.policy.as_str()) {
            bail!(
                "key `data.policy`: expected \"sample\", \"greedy\" or \"epsilon\", got {:?}",
                self.policy
            );
        }
        if self.steps == 0 || self.n_envs == 0 {
            bail!("keys `data.steps` and `data.n_envs` must be at least 1");
        }
        if !(0.0..=1.0).contains(&self.epsilon) {
            bail!(
                "key `data.epsilon`: must be in [0, 1], got {}",
                self.epsilon
            );
        }
        if self.knots < 2 {
            bail!("key `data.knots`: must be at least 2, got {}", self.knots);
        }
        Ok(())
    }
}
