//! `[plan]` and `[eval]`: which planners run, on how many episodes, and the sweep grids.

use crate::plan::gate::Uncertainty;
use crate::plan::planner::{PlannerKind, PlannerSpec};
use crate::sim::control::Meta;
use anyhow::{Result, bail};
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct PlanConfig {
    /// Planners `adaplan eval` compares: "continuous", "no-replan", "adaptive",
    /// "fixed-interval", "epistemic", "bc" (the behaviour-cloning baseline), "always-slower"
    /// and "always-idle" (one action every step, no model), or labels such as
    /// "continuous(warm=3)". Default: the first six.
    pub planners: Vec<String>,
    /// Replanning threshold epsilon (nats) of the adaptive planners. Default 0.1 (the paper).
    pub epsilon: f32,
    /// Steps between plans of the fixed-interval planner. Default 8.
    pub fixed_k: usize,
    /// k_w: every replan but an episode's first starts from the last plan, shifted to now and
    /// re-noised to diffusion step k_w, and denoises k_w steps (DDPM only). 0: cold replans,
    /// K steps from noise. Applies to the planners named without a `warm=` label. Default 0.
    pub warm_start_steps: usize,
    /// Plans drawn per replan, the one whose first transition the ensemble reads most surely
    /// kept (NFE counts all of them). Applies to the planners named without an `n=` label.
    /// Default 1.
    pub candidates: usize,
    /// Warm-start steps `adaplan sweep` tries for continuous and adaptive (eps `plan.epsilon`)
    /// beside their cold runs. Default [] (none).
    pub sweep_warm: Vec<usize>,
}

impl Default for PlanConfig {
    fn default() -> Self {
        Self {
            planners: [
                "continuous",
                "no-replan",
                "adaptive",
                "fixed-interval",
                "epistemic",
                "bc",
            ]
            .map(String::from)
            .to_vec(),
            epsilon: 0.1,
            fixed_k: 8,
            warm_start_steps: 0,
            candidates: 1,
            sweep_warm: Vec::new(),
        }
    }
}

impl PlanConfig {
    /// A planner by its `plan.planners` name, replanning as `plan.warm_start_steps` and
    /// `plan.candidates` say.
    pub fn kind(&self, name: &str) -> Result<PlannerSpec> {
        match self.rule(name)? {
            kind if !kind.plans() => Ok(kind.into()),
            kind => {
                Ok(PlannerSpec::warm(kind, self.warm_start_steps).with_candidates(self.candidates))
            }
        }
    }

    fn rule(&self, name: &str) -> Result<PlannerKind> {
        let k = match name {
            "continuous" => PlannerKind::Continuous,
            "no-replan" => PlannerKind::NoReplan,
            "adaptive" => PlannerKind::Adaptive {
                epsilon: self.epsilon,
                uncertainty: Uncertainty::Total,
            },
            "epistemic" => PlannerKind::Adaptive {
                epsilon: self.epsilon,
                uncertainty: Uncertainty::Epistemic,
            },
            "fixed-interval" => PlannerKind::FixedInterval { k: self.fixed_k },
            "bc" => PlannerKind::Bc,
            "always-slower" => PlannerKind::always(Meta::Slower),
            "always-idle" => PlannerKind::always(Meta::Idle),
            other => bail!(
                "key `plan.planners`: unknown planner {other:?}, expected continuous, no-replan, adaptive, fixed-interval, epistemic, bc, always-slower or always-idle"
            ),
        };
        k.validate()
            .map_err(|e| anyhow::anyhow!("section `plan`: {e}"))?;
        Ok(k)
    }

    /// A planner by its `plan.planners` name (`adaptive` uses `plan.epsilon`) or by its
    /// table label: `adaptive(eps=0.3)`, `epistemic(eps=0.3)`, `fixed(k=4)`, and any of them
    /// with warm replans or candidates: `continuous(warm=3)`, `adaptive(eps=0.3, warm=3, n=4)`.
    pub fn named(&self, label: &str) -> Result<PlannerSpec> {
        let (name, Extras { warm, n, vote }) = split_extras(label).ok_or_else(|| {
            anyhow::anyhow!(
                "planner {label:?}: warm= and n= take whole numbers, as in continuous(warm=3, n=4)"
            )
        })?;
        let max = crate::plan::planner::MAX_CANDIDATES;
        if n.is_some_and(|n| !(1..=max).contains(&n)) {
            bail!("planner {label:?}: n (candidates per replan) must be 1 to {max}");
        }
        let kind = self.named_kind(&name)?;
        // bc and the constant policies make no plans: warm starts and candidates do not apply.
        if !kind.plans() {
            return Ok(kind.into());
        }
        let n = n.unwrap_or(self.candidates);
        if vote && n < 2 {
            bail!("planner {label:?}: a vote needs n= of 2 or more candidates per replan");
        }
        Ok(
            PlannerSpec::warm(kind, warm.unwrap_or(self.warm_start_steps))
                .with_candidates(n)
                .with_vote(vote),
        )
    }

    fn named_kind(&self, name: &str) -> Result<PlannerKind> {
        let arg = |prefix: &str| {
            name.strip_prefix(prefix)
                .and_then(|r| r.strip_suffix(')'))
                .map(str::trim)
        };
        let bad = |what: &str| {
            anyhow::anyhow!(
                "planner {name:?}: {what}; expected continuous, no-replan, adaptive, epistemic, fixed-interval, or a label such as adaptive(eps=0.1) or fixed(k=4)"
            )
        };
        let eps = |v: &str| v.parse::<f32>().map_err(|_| bad("epsilon is not a number"));
        let k = if let Some(v) = arg("adaptive(eps=") {
            PlannerKind::Adaptive {
                epsilon: eps(v)?,
                uncertainty: Uncertainty::Total,
            }
        } else if let Some(v) = arg("epistemic(eps=") {
            PlannerKind::Adaptive {
                epsilon: eps(v)?,
                uncertainty: Uncertainty::Epistemic,
            }
        } else if let Some(v) = arg("fixed(k=") {
            PlannerKind::FixedInterval {
                k: v.parse().map_err(|_| bad("k is not a whole number"))?,
            }
        } else if name == "fixed" {
            PlannerKind::FixedInterval { k: self.fixed_k }
        } else {
            return self.rule(name).map_err(|_| bad("unknown name"));
        };
        k.validate().map_err(|e| bad(&e.to_string()))?;
        Ok(k)
    }

    /// Checks every key, also those the listed planners do not use (a sweep may).
    pub fn validate(&self) -> Result<()> {
        if !(self.epsilon.is_finite() && self.epsilon >= 0.0) {
            bail!(
                "key `plan.epsilon`: must be a finite number >= 0 (nats), got {}",
                self.epsilon
            );
        }
        if self.fixed_k == 0 {
            bail!("key `plan.fixed_k`: must be at least 1");
        }
        let max = crate::plan::planner::MAX_CANDIDATES;
        if !(1..=max).contains(&self.candidates) {
            bail!(
                "key `plan.candidates`: 1 to {max} plans per replan, got {}",
                self.candidates
            );
        }
        if self.sweep_warm.contains(&0) {
            bail!(
                "key `plan.sweep_warm`: warm starts take at least 1 step (the cold runs are in the sweep already)"
            );
        }
        self.kinds().map(|_| ())
    }

    /// The planners of `plan.planners`, by name or label.
    pub fn kinds(&self) -> Result<Vec<PlannerSpec>> {
        self.planners
            .iter()
            .map(|p| {
                self.named(p)
                    .map_err(|e| anyhow::anyhow!("key `plan.planners`: {e}"))
            })
            .collect()
    }
}

/// A label's `warm=`, `n=` and `vote` arguments.
#[derive(Debug, Default, PartialEq)]
struct Extras {
    warm: Option<usize>,
    n: Option<usize>,
    vote: bool,
}

/// A label without its `warm=`, `n=` and `vote` arguments, and those arguments:
/// `adaptive(eps=0.1, warm=3)` -> (`adaptive(eps=0.1)`, warm 3), `continuous(n=2, vote)` ->
/// (`continuous`, n 2, vote). None when `warm=` or `n=` is not a whole number.
fn split_extras(label: &str) -> Option<(String, Extras)> {
    let Some(open) = label.find('(') else {
        return Some((label.to_string(), Extras::default()));
    };
    let args = label[open + 1..].strip_suffix(')')?;
    let (mut x, mut rest) = (Extras::default(), Vec::new());
    for arg in args.split(',').map(str::trim) {
        if let Some(v) = arg.strip_prefix("warm=") {
            x.warm = Some(v.trim().parse().ok()?);
        } else if let Some(v) = arg.strip_prefix("n=") {
            x.n = Some(v.trim().parse().ok()?);
        } else if arg == "vote" {
            x.vote = true;
        } else {
            rest.push(arg);
        }
    }
    let head = &label[..open];
    let name = match rest.is_empty() {
        true => head.to_string(),
        false => format!("{head}({})", rest.join(", ")),
    };
    Some((name, x))
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct EvalConfig {
    /// Episodes per planner. Default 1000.
    pub episodes: u64,
    /// Environments stepped (and planned for) together. Default 32.
    pub n_envs: usize,
    /// Epsilon grid of `adaplan sweep`. Default [0, 0.05, 0.1, 0.2, 0.4, 0.8, 1.6].
    pub sweep_epsilons: Vec<f32>,
    /// Fixed-interval grid of `adaplan sweep`. Default [1, 2, 4, 8, 16, 31].
    pub sweep_intervals: Vec<usize>,
    /// Episodes per sweep point (0: `episodes`). Default 0.
    pub sweep_episodes: u64,
    /// Spans kept in the Perfetto trace of the first planner's run. Default 5000.
    pub trace_spans: usize,
    /// Time every kernel of one extra sampling call for the per-kernel table. Default true.
    pub kernel_profile: bool,
    /// Dataset states planned from for the planner-fidelity table (0: none). Default 256.
    pub fidelity_states: usize,
    /// Plans drawn from each of those states (best-of-n and mean-of-n errors). Default 8.
    pub fidelity_plans: usize,
    /// New episodes the data policy is branched in for the "drawn twice" table (how far two
    /// of its draws from one state land apart; `data::spread`; 0: none). Default 0.
    pub spread_episodes: usize,
    /// Copies rolled from each branch state. Default 8.
    pub spread_copies: usize,
    /// Steps between branch states of an episode. Default 10.
    pub spread_every: usize,
}

impl Default for EvalConfig {
    fn default() -> Self {
        Self {
            episodes: 1000,
            n_envs: 32,
            sweep_epsilons: vec![0.0, 0.05, 0.1, 0.2, 0.4, 0.8, 1.6],
            sweep_intervals: vec![1, 2, 4, 8, 16, 31],
            sweep_episodes: 0,
            trace_spans: 5000,
            kernel_profile: true,
            fidelity_states: 256,
            fidelity_plans: 8,
            spread_episodes: 0,
            spread_copies: 8,
            spread_every: 10,
        }
    }
}

impl EvalConfig {
    /// Episodes per sweep point when the evaluation plays `episodes`.
    pub fn sweep_n(&self, episodes: u64) -> u64 {
        if self.sweep_episodes > 0 {
            self.sweep_episodes
        } else {
            episodes
        }
    }

    pub fn validate(&self) -> Result<()> {
        if self.episodes == 0 || self.n_envs == 0 {
            bail!("keys `eval.episodes` and `eval.n_envs` must be at least 1");
        }
        if let Some(e) = self
            .sweep_epsilons
            .iter()
            .find(|e| !(e.is_finite() && **e >= 0.0))
        {
            bail!("key `eval.sweep_epsilons`: {e} is not a number >= 0");
        }
        if self.fidelity_plans == 0 {
            bail!("key `eval.fidelity_plans` must be at least 1");
        }
        if self.spread_episodes > 0 && (self.spread_copies < 2 || self.spread_every == 0) {
            bail!("keys `eval.spread_copies` and `eval.spread_every` must be at least 2 and 1");
        }
        if self.sweep_intervals.contains(&0) {
            bail!("key `eval.sweep_intervals`: intervals must be at least 1");
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn planners_are_found_by_name_and_by_label() {
        let plan = PlanConfig {
            epsilon: 0.25,
            fixed_k: 5,
            ..PlanConfig::default()
        };
        let adaptive = |epsilon, uncertainty| PlannerKind::Adaptive {
            epsilon,
            uncertainty,
        };
        // Every label the tables print names its planner back.
        for k in [
            PlannerKind::Continuous,
            PlannerKind::NoReplan,
            adaptive(0.1, Uncertainty::Total),
            adaptive(1.5, Uncertainty::Epistemic),
            PlannerKind::FixedInterval { k: 4 },
        ] {
            assert_eq!(plan.named(&k.label()).unwrap(), k.into(), "{}", k.label());
        }
        // Short names take the config's settings.
        assert_eq!(
            plan.named("adaptive").unwrap(),
            adaptive(0.25, Uncertainty::Total).into()
        );
        assert_eq!(
            plan.named("fixed").unwrap(),
            PlannerKind::FixedInterval { k: 5 }.into()
        );
        assert_eq!(
            plan.named("fixed-interval").unwrap(),
            PlannerKind::FixedInterval { k: 5 }.into()
        );
        // Warm labels name their planner back, and plan.warm_start_steps warms short names.
        let warm = |k: PlannerKind, w| PlannerSpec::warm(k, w);
        for s in [
            warm(PlannerKind::Continuous, 3),
            warm(adaptive(0.1, Uncertainty::Total), 2),
            warm(adaptive(1.5, Uncertainty::Epistemic), 1),
            warm(PlannerKind::FixedInterval { k: 4 }, 5),
            warm(PlannerKind::NoReplan, 1),
            warm(PlannerKind::Continuous, 0).with_candidates(4),
            warm(adaptive(0.1, Uncertainty::Total), 3).with_candidates(2),
            warm(PlannerKind::Continuous, 0)
                .with_candidates(4)
                .with_vote(true),
            warm(PlannerKind::FixedInterval { k: 4 }, 0)
                .with_candidates(2)
                .with_vote(true),
        ] {
            assert_eq!(plan.named(&s.label()).unwrap(), s, "{}", s.label());
        }
        assert_eq!(
            warm(PlannerKind::Continuous, 0)
                .with_candidates(4)
                .with_vote(true)
                .label(),
            "continuous(n=4, vote)"
        );
        let warmed = PlanConfig {
            warm_start_steps: 4,
            ..plan.clone()
        };
        assert_eq!(
            warmed.named("continuous").unwrap(),
            warm(PlannerKind::Continuous, 4)
        );
        assert_eq!(
            warmed.named("continuous(warm=0)").unwrap(),
            warm(PlannerKind::Continuous, 0)
        );
        // bc plans nothing: the warm and candidate defaults leave it as it is.
        let both = PlanConfig {
            candidates: 3,
            ..warmed.clone()
        };
        assert_eq!(both.named("bc").unwrap(), PlannerKind::Bc.into());
        assert_eq!(both.kind("bc").unwrap(), PlannerKind::Bc.into());
        // nor the constant policies, named by their labels
        let slower = PlannerKind::Always { action: 4 };
        assert_eq!(both.named("always-slower").unwrap(), slower.into());
        assert_eq!(both.kind("always-slower").unwrap(), slower.into());
        let idle = both.named("always-idle").unwrap();
        assert_eq!(
            (idle.kind.label(), idle.candidates),
            ("always-idle".to_string(), 1)
        );
        assert_eq!(both.named("bc").unwrap().label(), "bc");
        for bad in [
            "adaptive(eps=x)",
            "fixed(k=0)",
            "fixed(k=-1)",
            "greedy",
            "",
            "continuous(warm=x)",
            "continuous(warm=3",
            "continuous(n=0)",
            "continuous(n=65)",
            "adaptive(eps=0.1, n=-2)",
            "continuous(vote)",
            "fixed(k=4, n=1, vote)",
        ] {
            let e = plan.named(bad).unwrap_err().to_string();
            assert!(e.contains(&format!("{bad:?}")), "{e}");
        }
    }
}
