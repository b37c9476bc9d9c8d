//! `[data]`: how the offline dataset is made.

use super::normalizer::NormKind;
use crate::expert::policy::ActMode;
use crate::expert::shield::ShieldConfig;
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
    /// "epsilon" (greedy with a random action with probability `epsilon`), or "shield" (the
    /// expert proposes as `propose` says and a lookahead shield vetoes actions that crash, see
    /// `[data.shield]`). Default "sample".
    pub policy: String,
    /// With policy = "shield": how the expert proposes ("sample", "greedy" or "epsilon"), the
    /// variety the data keeps where the shield finds it safe. Default "sample".
    pub propose: String,
    /// The shield's lookahead (policy = "shield").
    pub shield: ShieldConfig,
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
            propose: "sample".into(),
            shield: ShieldConfig::default(),
            epsilon: 0.1,
            normalizer: NormKind::Cdf,
            knots: 1024,
        }
    }
}

impl DataConfig {
    /// How the expert's actions are drawn (with the shield: its proposals).
    pub fn mode(&self) -> ActMode {
        let how = if self.policy == "shield" {
            &self.propose
        } else {
            &self.policy
        };
        match how.as_str() {
            "greedy" => ActMode::Greedy,
            "epsilon" => ActMode::EpsilonGreedy(self.epsilon),
            _ => ActMode::Sample,
        }
    }

    /// The shield, where the data policy has one.
    pub fn shield(&self) -> Option<&ShieldConfig> {
        (self.policy == "shield").then_some(&self.shield)
    }

    pub fn validate(&self) -> Result<()> {
        if !["sample", "greedy", "epsilon", "shield"].contains(&self.policy.as_str()) {
            bail!(
                "key `data.policy`: expected \"sample\", \"greedy\", \"epsilon\" or \"shield\", got {:?}",
                self.policy
            );
        }
        if !["sample", "greedy", "epsilon"].contains(&self.propose.as_str()) {
            bail!(
                "key `data.propose`: expected \"sample\", \"greedy\" or \"epsilon\", got {:?}",
                self.propose
            );
        }
        self.shield.validate()?;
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
