//! The uncertainty gate: statistics of an ensemble's predictions for one state pair, and the
//! rule that turns them into "execute" or "replan".

use serde::{Deserialize, Serialize};

/// The ensemble's verdict on one (observed state, planned next state) pair.
#[derive(Clone, Debug, PartialEq)]
pub struct Prediction {
    /// argmax of the mean probabilities.
    pub action: usize,
    /// Entropy of the mean probabilities (natural log): total predictive uncertainty.
    pub entropy: f32,
    /// Mean of the members' entropies (aleatoric part).
    pub aleatoric: f32,
}

impl Prediction {
    /// Mutual information between the prediction and the member: the epistemic part.
    pub fn epistemic(&self) -> f32 {
        (self.entropy - self.aleatoric).max(0.0)
    }

    /// From M members' probabilities `[M, A]` (CPU reference of the ensemble kernels).
    pub fn from_members(probs: &[f32], n_actions: usize) -> Prediction {
        let m = probs.len() / n_actions;
        let mut mean = vec![0f32; n_actions];
        let mut aleatoric = 0f32;
        for row in probs.chunks(n_actions) {
            mean.iter_mut()
                .zip(row)
                .for_each(|(a, p)| *a += p / m as f32);
            aleatoric += entropy(row) / m as f32;
        }
        Prediction {
            action: crate::expert::policy::argmax(&mean),
            entropy: entropy(&mean),
            aleatoric,
        }
    }
}

pub fn entropy(p: &[f32]) -> f32 {
    -p.iter()
        .filter(|&&q| q > 0.0)
        .map(|&q| q * q.ln())
        .sum::<f32>()
}

/// Which uncertainty the gate thresholds.
#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum Uncertainty {
    /// Entropy of the ensemble mean (the paper's u_t).
    #[default]
    Total,
    /// Mutual information (total minus mean member entropy).
    Epistemic,
}

impl Uncertainty {
    pub fn of(self, p: &Prediction) -> f32 {
        match self {
            Uncertainty::Total => p.entropy,
            Uncertainty::Epistemic => p.epistemic(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn agreement_is_certain_and_disagreement_is_epistemic() {
        let sure = Prediction::from_members(&[0.0, 1.0, 0.0, 0.0, 1.0, 0.0], 3);
        assert_eq!(sure.action, 1);
        assert!(sure.entropy.abs() < 1e-6 && sure.epistemic().abs() < 1e-6);
        // Two confident members that disagree: total = ln 2, aleatoric 0, all epistemic.
        let split = Prediction::from_members(&[1.0, 0.0, 0.0, 0.0, 1.0, 0.0], 3);
        assert!((split.entropy - 2f32.ln()).abs() < 1e-6);
        assert!((split.epistemic() - 2f32.ln()).abs() < 1e-6);
        // Two members that agree on a flat distribution: all aleatoric.
        let flat = Prediction::from_members(&[0.5, 0.5, 0.0, 0.5, 0.5, 0.0], 3);
        assert!((flat.entropy - 2f32.ln()).abs() < 1e-6 && flat.epistemic() < 1e-6);
    }
}
