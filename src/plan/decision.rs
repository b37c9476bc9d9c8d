//! What the planner decided for one environment in one step, for recorders that want to show
//! it (`adaplan render planner`); evaluation itself never builds these.

use super::gate::Prediction;
use serde::Serialize;

/// Why a plan was made this step.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Replan {
    /// The episode's first step: no plan yet.
    Start,
    /// The plan had no next state left (at most H - 1 steps per plan).
    Exhausted,
    /// The fixed-interval planner's clock.
    Clock,
    /// The continuous planner plans every step.
    EveryStep,
    /// The gate's uncertainty reached epsilon.
    Gate,
}

/// One environment's step as the planner saw it.
#[derive(Clone, Debug, PartialEq)]
pub struct Decision {
    /// The action sent to the environment.
    pub action: usize,
    /// Set when a plan was made this step.
    pub replan: Option<Replan>,
    /// The gate's verdict on (s_t, ŝ_{i+1}) of the plan in force before this step, where the
    /// ensemble read it (every kept plan; a gate-fired replan keeps the verdict that fired it).
    pub check: Option<Prediction>,
    /// The prediction whose action was executed (the check's, or f(s_t, ŝ_1) of a fresh plan).
    pub executed: Prediction,
    /// The plan in force after this step's decision: [H, D] normalised states.
    pub plan: Vec<f32>,
    /// The index in `plan` of the state the environment is in now (0 for a fresh plan).
    pub index: usize,
    /// Plans made so far in this episode, this step's included.
    pub plans_so_far: u32,
}
