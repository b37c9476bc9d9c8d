//! The planners (Algorithm 1 and its baselines) over many environments at once.
//!
//! Each env holds a plan of H normalised states. After a plan is made from s_t, its first
//! action a = f(s_t, ŝ_1) is executed without a check. At plan index i >= 1 the observed
//! state s_t and the plan's ŝ_{i+1} go to the ensemble; the planner decides whether to keep
//! executing or to replan from s_t. A plan lasts at most H - 1 steps. Every step, the
//! environments that need a plan are served by one batched sampling call.

use super::decision::{Decision, Replan};
use super::gate::{Prediction, Uncertainty};
use crate::sim::control::{Meta, meta_actions};
use anyhow::{Result, bail};
use serde::{Deserialize, Serialize};

/// When to replan.
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq)]
#[serde(tag = "kind", rename_all = "kebab-case")]
pub enum PlannerKind {
    /// Replan every step (Decision Diffuser as published).
    Continuous,
    /// Replan only when the plan is exhausted (long-horizon planning).
    NoReplan,
    /// Algorithm 1: replan when the uncertainty reaches `epsilon`.
    Adaptive {
        epsilon: f32,
        #[serde(default)]
        uncertainty: Uncertainty,
    },
    /// Replan every `k` steps (the clock baseline, for equal-NFE comparisons).
    FixedInterval { k: usize },
    /// No plans: the behaviour-cloning policy's action for the observed state (`crate::bc`),
    /// read through the action source as the pair (s_t, s_t).
    Bc,
    /// No model: the same action every step (an index of highway-env's five meta-actions),
    /// the reference rows "always SLOWER" and "always IDLE": the length and collisions of a
    /// driver that never speeds up, or never reacts.
    Always { action: usize },
}

impl PlannerKind {
    /// The constant policy of meta-action `m`, indexed as highway-env's default action space
    /// (`DiscreteMetaAction` with longitudinal and lateral actions).
    pub fn always(m: Meta) -> PlannerKind {
        let action = meta_actions(true, true).iter().position(|a| *a == m);
        PlannerKind::Always {
            action: action.expect("the default action space holds every meta-action"),
        }
    }

    pub fn validate(&self) -> Result<()> {
        match *self {
            // A negative epsilon is allowed: it replans every step (the continuous extreme).
            PlannerKind::Adaptive { epsilon, .. } if epsilon.is_nan() => {
                bail!("planner epsilon must be a number, got {epsilon}")
            }
            PlannerKind::FixedInterval { k: 0 } => {
                bail!("planner fixed-interval k must be at least 1")
            }
            PlannerKind::Always { action } if action >= meta_actions(true, true).len() => {
                bail!(
                    "planner always: action {action} is not one of the {} meta-actions",
                    meta_actions(true, true).len()
                )
            }
            _ => Ok(()),
        }
    }

    /// A short label for tables and plots.
    pub fn label(&self) -> String {
        match self {
            PlannerKind::Continuous => "continuous".into(),
            PlannerKind::NoReplan => "no-replan".into(),
            PlannerKind::Adaptive {
                epsilon,
                uncertainty: Uncertainty::Total,
            } => format!("adaptive(eps={epsilon})"),
            PlannerKind::Adaptive {
                epsilon,
                uncertainty: Uncertainty::Epistemic,
            } => format!("epistemic(eps={epsilon})"),
            PlannerKind::FixedInterval { k } => format!("fixed(k={k})"),
            PlannerKind::Bc => "bc".into(),
            PlannerKind::Always { action } => format!(
                "always-{}",
                meta_actions(true, true)
                    .get(*action)
                    .map_or("?", |m| m.name())
                    .to_lowercase()
            ),
        }
    }

    /// Whether the planner draws plans (bc and the constant policies do not).
    pub fn plans(&self) -> bool {
        !matches!(self, PlannerKind::Bc | PlannerKind::Always { .. })
    }

    /// Whether the ensemble must be consulted at plan index `i` (>= 1).
    fn needs_gate(&self) -> bool {
        matches!(self, PlannerKind::Adaptive { .. })
    }
}

/// A planner: when it replans (`kind`), where a replan starts and how many plans it draws.
/// With `warm_start_steps` k_w > 0 every replan but an episode's first starts from the env's
/// last plan, shifted to now and re-noised to diffusion step k_w, and runs k_w denoising
/// steps instead of K. With `candidates` N > 1 each replan draws N plans in the same call and
/// keeps the one whose first transition the ensemble reads most surely (lowest entropy).
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq)]
pub struct PlannerSpec {
    #[serde(flatten)]
    pub kind: PlannerKind,
    #[serde(default)]
    pub warm_start_steps: usize,
    #[serde(default = "one")]
    pub candidates: usize,
    /// Keep the surest candidate among those whose first action is the most common one (the
    /// candidates' vote), instead of the surest of all.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub vote: bool,
}

fn one() -> usize {
    1
}

impl From<PlannerKind> for PlannerSpec {
    fn from(kind: PlannerKind) -> PlannerSpec {
        PlannerSpec::warm(kind, 0)
    }
}

impl PlannerSpec {
    pub fn warm(kind: PlannerKind, warm_start_steps: usize) -> PlannerSpec {
        PlannerSpec {
            kind,
            warm_start_steps,
            candidates: 1,
            vote: false,
        }
    }

    pub fn with_candidates(self, candidates: usize) -> PlannerSpec {
        PlannerSpec { candidates, ..self }
    }

    pub fn with_vote(self, vote: bool) -> PlannerSpec {
        PlannerSpec { vote, ..self }
    }

    /// The kind's label, with `warm=k_w` and `n=N` among its arguments where they are not
    /// the defaults: `continuous(warm=3)`, `adaptive(eps=0.1, warm=3, n=4)`.
    pub fn label(&self) -> String {
        let base = self.kind.label();
        let mut extra = Vec::new();
        if self.warm_start_steps > 0 {
            extra.push(format!("warm={}", self.warm_start_steps));
        }
        if self.candidates != 1 {
            extra.push(format!("n={}", self.candidates));
        }
        if self.vote {
            extra.push("vote".into());
        }
        if extra.is_empty() {
            return base;
        }
        let extra = extra.join(", ");
        match base.strip_suffix(')') {
            Some(open) => format!("{open}, {extra})"),
            None => format!("{base}({extra})"),
        }
    }
}

/// Draws plans: [B, H, D] for B normalised states; `requests` key each plan's noise.
pub trait PlanSource {
    fn horizon(&self) -> usize;
    fn plan(&mut self, s0: &[f32], requests: &[u32]) -> Result<Vec<f32>>;
    /// U-Net forwards per sampling call.
    fn nfe_per_call(&self) -> usize;
    /// Plans that start from `start` [B, H, D] (each row's first state is its `s0`) re-noised
    /// to diffusion step `steps`, denoised in `steps` steps. Sources without it refuse.
    fn plan_warm(
        &mut self,
        _s0: &[f32],
        _requests: &[u32],
        _start: &[f32],
        steps: usize,
    ) -> Result<Vec<f32>> {
        bail!("this plan source cannot start a plan warm (warm_start_steps = {steps})")
    }
}

/// Env `plan` ([H, D]) as it stands `shift` steps after it was made, padded with its last
/// state, with `now` as its first state: a warm replan's starting point.
pub fn shifted_plan(plan: &[f32], dim: usize, shift: usize, now: &[f32]) -> Vec<f32> {
    let h = plan.len() / dim;
    let mut out = Vec::with_capacity(plan.len());
    out.extend_from_slice(now);
    for j in 1..h {
        let from = (j + shift).min(h - 1);
        out.extend_from_slice(&plan[from * dim..(from + 1) * dim]);
    }
    out
}

/// Predicts actions: one `Prediction` per (s_t, s_t+1) pair, pairs given as [N, 2D].
pub trait ActionSource {
    fn predict(&mut self, pairs: &[f32]) -> Result<Vec<Prediction>>;
}

#[derive(Clone, Debug, Default)]
struct EnvPlan {
    plan: Vec<f32>,
    /// Index in the plan of the state the env is in now.
    index: usize,
    /// Plans made in the current episode (keys the plan's noise).
    plans_this_episode: u32,
}

/// Counters over all environments.
#[derive(Clone, Debug, Default, PartialEq, Serialize, serde::Deserialize)]
pub struct Accounting {
    pub env_steps: u64,
    pub plans: u64,
    /// Sampling calls (each serves every env that asked in that step).
    pub sample_calls: u64,
    pub nfe: u64,
    pub ensemble_evals: u64,
    pub replans_by_gate: u64,
    pub replans_by_exhaustion: u64,
    /// Plans started from the env's last plan (`warm_start_steps` NFE each, not K).
    #[serde(default)]
    pub warm_plans: u64,
    pub sim_s: f64,
    pub ensemble_s: f64,
    pub sampling_s: f64,
}

impl Accounting {
    /// Adds another run's counts and times (shards of one evaluation).
    pub fn add(&mut self, o: &Accounting) {
        self.env_steps += o.env_steps;
        self.plans += o.plans;
        self.sample_calls += o.sample_calls;
        self.nfe += o.nfe;
        self.ensemble_evals += o.ensemble_evals;
        self.replans_by_gate += o.replans_by_gate;
        self.replans_by_exhaustion += o.replans_by_exhaustion;
        self.warm_plans += o.warm_plans;
        self.sim_s += o.sim_s;
        self.ensemble_s += o.ensemble_s;
        self.sampling_s += o.sampling_s;
    }

    /// U-Net forwards per plan summed over plans: K for a cold plan, k_w for a warm one,
    /// times the candidates drawn for each.
    pub fn plan_nfe(&self, k: usize, spec: &PlannerSpec) -> u64 {
        let warm = self.warm_plans.min(self.plans);
        let one = (self.plans - warm) * k as u64 + warm * spec.warm_start_steps as u64;
        one * spec.candidates.max(1) as u64
    }

    /// The paper's Saved NFE (%) against cold replanning at every step (K NFE a step):
    /// 100 (1 - plan NFE / (K steps)), i.e. 100 (1 - plans / steps) when every plan is cold
    /// and drawn alone.
    pub fn saved_nfe_pct(&self, k: usize, spec: &PlannerSpec) -> f64 {
        if self.env_steps == 0 || k == 0 {
            0.0
        } else {
            let full = (k as u64 * self.env_steps) as f64;
            100.0 * (1.0 - self.plan_nfe(k, spec) as f64 / full)
        }
    }
}

/// What one `act` call decided per env, kept only when a recorder asks for it.
struct StepLog {
    why: Vec<Option<Replan>>,
    checks: Vec<Option<Prediction>>,
    executed: Vec<Option<Prediction>>,
}

impl StepLog {
    fn new(n: usize) -> StepLog {
        StepLog {
            why: vec![None; n],
            checks: vec![None; n],
            executed: vec![None; n],
        }
    }

    /// Applies `f` when recording (no allocation or clone otherwise).
    fn set(log: &mut Option<StepLog>, f: impl FnOnce(&mut StepLog)) {
        if let Some(l) = log {
            f(l);
        }
    }
}

/// The planner state of every environment.
pub struct Planner {
    pub kind: PlannerKind,
    /// k_w: denoising steps of a warm replan (0: every replan cold).
    pub warm_start_steps: usize,
    /// Plans drawn per replan (the surest kept).
    pub candidates: usize,
    /// Keep the surest of the candidates that agree with the most common first action.
    pub vote: bool,
    pub dim: usize,
    envs: Vec<EnvPlan>,
    pub acct: Accounting,
    /// Spans of gate and sampling calls, when a trace is wanted.
    pub tracer: Option<crate::report::perfetto::Tracer>,
}

/// For each run of `n` predictions (one env's candidates), the index of the one kept: the
/// lowest entropy, among all (`vote` false) or among those whose action is the most common
/// (ties between actions go to the one with the surest candidate); the first on ties.
pub fn pick_candidates(preds: &[Prediction], n: usize, vote: bool) -> Vec<usize> {
    let surest = |rows: &mut dyn Iterator<Item = usize>| {
        rows.min_by(|&a, &b| preds[a].entropy.total_cmp(&preds[b].entropy))
    };
    (0..preds.len() / n)
        .map(|j| {
            let rows = j * n..(j + 1) * n;
            let best = surest(&mut rows.clone()).expect("n >= 1");
            if !vote {
                return best;
            }
            let count = |a: usize| rows.clone().filter(|&r| preds[r].action == a).count();
            let top = rows
                .clone()
                .map(|r| count(preds[r].action))
                .max()
                .unwrap_or(0);
            surest(&mut rows.clone().filter(|&r| count(preds[r].action) == top)).unwrap_or(best)
        })
        .collect()
}

/// Most plans one replan may draw (a bound on the sampling call's rows per env).
pub const MAX_CANDIDATES: usize = 64;

/// The noise key of candidate `c` of a plan keyed `base` (candidate 0 is the plan's own).
pub fn candidate_id(base: u32, c: u32) -> u32 {
    match c {
        0 => base,
        // Salted, so that no candidate's key is another episode's plan key by construction.
        c => {
            let h = crate::diffusion::noise::hash32;
            h(h(base ^ 0xC4A1_D1D7) ^ c)
        }
    }
}

/// A 32-bit noise key for plan `p` of episode `e`.
pub fn request_id(episode: u64, plan: u32) -> u32 {
    crate::diffusion::noise::hash32(
        crate::diffusion::noise::hash32(episode as u32 ^ (episode >> 32) as u32) ^ plan,
    )
}

impl Planner {
    pub fn new(spec: impl Into<PlannerSpec>, n_envs: usize, dim: usize) -> Result<Planner> {
        let PlannerSpec {
            kind,
            warm_start_steps,
            candidates,
            vote,
        } = spec.into();
        kind.validate()?;
        if !(1..=MAX_CANDIDATES).contains(&candidates) {
            bail!("planner candidates must be 1 to {MAX_CANDIDATES}, got {candidates}");
        }
        if vote && candidates < 2 {
            bail!("planner: a vote needs 2 or more candidates per replan, got {candidates}");
        }
        Ok(Planner {
            kind,
            warm_start_steps,
            candidates,
            vote,
            dim,
            envs: vec![EnvPlan::default(); n_envs],
            acct: Accounting::default(),
            tracer: None,
        })
    }

    /// Plans made so far in env `i`'s current episode.
    pub fn plans_in_episode(&self, i: usize) -> u64 {
        self.envs[i].plans_this_episode as u64
    }

    /// Forgets env `i`'s plan (its episode ended).
    pub fn reset_env(&mut self, i: usize) {
        self.envs[i] = EnvPlan::default();
    }

    /// Actions for the `active` envs given their normalised observations `obs` [N, D]
    /// (`episode[i]` is the episode index env i is playing). Inactive envs get action 0.
    pub fn act(
        &mut self,
        obs: &[f32],
        active: &[bool],
        episode: &[u64],
        plans: &mut dyn PlanSource,
        actions: &mut dyn ActionSource,
    ) -> Result<Vec<usize>> {
        self.act_recorded(obs, active, episode, plans, actions, None)
    }

    /// `act`, and with `decisions` also what was decided per env (None for inactive envs).
    /// Recording changes no decision: the same actions, plans and counters.
    pub fn act_recorded(
        &mut self,
        obs: &[f32],
        active: &[bool],
        episode: &[u64],
        plans: &mut dyn PlanSource,
        actions: &mut dyn ActionSource,
        decisions: Option<&mut Vec<Option<Decision>>>,
    ) -> Result<Vec<usize>> {
        if self.kind == PlannerKind::Bc {
            return self.act_policy(obs, active, actions, decisions);
        }
        if let PlannerKind::Always { action } = self.kind {
            return Ok(self.act_always(action, active, decisions));
        }
        let n = self.envs.len();
        let h = plans.horizon();
        let mut out = vec![0usize; n];
        let mut replan: Vec<usize> = Vec::new();
        let mut gated: Vec<usize> = Vec::new();
        // Per env, only when recording: why it replans, the gate's verdict, what was executed.
        let mut log = decisions.is_some().then(|| StepLog::new(n));
        for i in (0..n).filter(|&i| active[i]) {
            let e = &mut self.envs[i];
            if e.plan.is_empty() {
                StepLog::set(&mut log, |l| l.why[i] = Some(Replan::Start));
                replan.push(i);
                continue;
            }
            e.index += 1;
            let exhausted = e.index + 1 >= h;
            let clock = matches!(self.kind, PlannerKind::FixedInterval { k } if e.index >= k);
            let always = self.kind == PlannerKind::Continuous;
            if exhausted || clock || always {
                let reason = if always {
                    Replan::EveryStep
                } else if clock {
                    Replan::Clock
                } else {
                    self.acct.replans_by_exhaustion += 1;
                    Replan::Exhausted
                };
                StepLog::set(&mut log, |l| l.why[i] = Some(reason));
                replan.push(i);
            } else {
                gated.push(i);
            }
        }
        // Envs that keep their plan: the ensemble reads (s_t, ŝ_{i+1}).
        if !gated.is_empty() {
            let pairs = self.pairs(&gated, obs, |p: &EnvPlan| p.index + 1);
            let t0 = std::time::Instant::now();
            let preds = actions.predict(&pairs)?;
            self.timed("gate", t0, |a, s| a.ensemble_s += s);
            self.acct.ensemble_evals += gated.len() as u64;
            for (&i, p) in gated.iter().zip(&preds) {
                let keep = match self.kind {
                    PlannerKind::Adaptive {
                        epsilon,
                        uncertainty,
                    } => uncertainty.of(p) < epsilon,
                    _ => true,
                };
                StepLog::set(&mut log, |l| l.checks[i] = Some(p.clone()));
                if keep || !self.kind.needs_gate() {
                    out[i] = p.action;
                    StepLog::set(&mut log, |l| l.executed[i] = Some(p.clone()));
                } else {
                    self.acct.replans_by_gate += 1;
                    StepLog::set(&mut log, |l| l.why[i] = Some(Replan::Gate));
                    replan.push(i);
                }
            }
        }
        if !replan.is_empty() {
            replan.sort_unstable();
            // An episode's first plan is cold; with warm starts on, every later one is warm.
            let (warm, cold): (Vec<usize>, Vec<usize>) = replan
                .iter()
                .copied()
                .partition(|&i| self.warm_start_steps > 0 && !self.envs[i].plan.is_empty());
            for (group, is_warm) in [(cold, false), (warm, true)] {
                if !group.is_empty() {
                    self.sample_group((&group, is_warm), obs, episode, plans, actions)?;
                }
            }
            // The first action of a fresh plan, f(s_t, ŝ_1), is executed unconditionally.
            let pairs = self.pairs(&replan, obs, |_| 1);
            let t0 = std::time::Instant::now();
            let preds = actions.predict(&pairs)?;
            self.timed("first action", t0, |a, s| a.ensemble_s += s);
            self.acct.ensemble_evals += replan.len() as u64;
            for (&i, p) in replan.iter().zip(&preds) {
                out[i] = p.action;
                StepLog::set(&mut log, |l| l.executed[i] = Some(p.clone()));
            }
        }
        self.acct.env_steps += active.iter().filter(|&&a| a).count() as u64;
        if let (Some(rec), Some(mut log)) = (decisions, log) {
            rec.clear();
            rec.extend((0..n).map(|i| {
                let e = &self.envs[i];
                Some(Decision {
                    action: out[i],
                    replan: log.why[i],
                    check: log.checks[i].take(),
                    executed: log.executed[i].take()?,
                    plan: e.plan.clone(),
                    index: e.index,
                    plans_so_far: e.plans_this_episode,
                })
            }));
        }
        Ok(out)
    }

    /// The bc row: every active env's action from (s_t, s_t), no plan.
    /// `action` for every active env; no model is asked.
    fn act_always(
        &mut self,
        action: usize,
        active: &[bool],
        decisions: Option<&mut Vec<Option<Decision>>>,
    ) -> Vec<usize> {
        let n = active.iter().filter(|&&a| a).count();
        self.acct.env_steps += n as u64;
        if let Some(rec) = decisions {
            rec.clear();
            rec.resize(active.len(), None);
        }
        vec![action; active.len()]
    }

    fn act_policy(
        &mut self,
        obs: &[f32],
        active: &[bool],
        policy: &mut dyn ActionSource,
        decisions: Option<&mut Vec<Option<Decision>>>,
    ) -> Result<Vec<usize>> {
        let d = self.dim;
        let idx: Vec<usize> = (0..self.envs.len()).filter(|&i| active[i]).collect();
        let pairs: Vec<f32> = idx
            .iter()
            .flat_map(|&i| obs[i * d..(i + 1) * d].repeat(2))
            .collect();
        let mut out = vec![0usize; self.envs.len()];
        let mut preds = vec![None; self.envs.len()];
        if !idx.is_empty() {
            let t0 = std::time::Instant::now();
            let got = policy.predict(&pairs)?;
            if got.len() != idx.len() {
                bail!(
                    "policy returned {} actions for {} states",
                    got.len(),
                    idx.len()
                );
            }
            self.timed("policy", t0, |a, s| a.ensemble_s += s);
            for (&i, p) in idx.iter().zip(got) {
                out[i] = p.action;
                preds[i] = Some(p);
            }
        }
        self.acct.ensemble_evals += idx.len() as u64;
        self.acct.env_steps += idx.len() as u64;
        if let Some(rec) = decisions {
            rec.clear();
            rec.extend(preds.into_iter().map(|p| {
                Some(Decision {
                    action: p.as_ref()?.action,
                    replan: None,
                    check: None,
                    executed: p?,
                    plan: Vec::new(),
                    index: 0,
                    plans_so_far: 0,
                })
            }));
        }
        Ok(out)
    }

    /// One sampling call for the listed envs (sorted), cold from noise or warm from each
    /// env's last plan, N candidates an env; installs each env's surest candidate.
    fn sample_group(
        &mut self,
        (group, warm): (&[usize], bool),
        obs: &[f32],
        episode: &[u64],
        plans: &mut dyn PlanSource,
        actions: &mut dyn ActionSource,
    ) -> Result<()> {
        let (d, h, n) = (self.dim, plans.horizon(), self.candidates);
        let now = |i: usize| &obs[i * d..(i + 1) * d];
        // Row j * n + c is env group[j]'s candidate c; candidate 0 keeps the plan's own noise.
        let s0: Vec<f32> = group.iter().flat_map(|&i| now(i).repeat(n)).collect();
        let reqs: Vec<u32> = group
            .iter()
            .flat_map(|&i| {
                let base = request_id(episode[i], self.envs[i].plans_this_episode);
                (0..n as u32).map(move |c| candidate_id(base, c))
            })
            .collect();
        let t0 = std::time::Instant::now();
        let (new, nfe) = if warm {
            let start: Vec<f32> = group
                .iter()
                .flat_map(|&i| {
                    let e = &self.envs[i];
                    shifted_plan(&e.plan, d, e.index, now(i)).repeat(n)
                })
                .collect();
            let k_w = self.warm_start_steps;
            (plans.plan_warm(&s0, &reqs, &start, k_w)?, k_w)
        } else {
            (plans.plan(&s0, &reqs)?, plans.nfe_per_call())
        };
        self.timed("sampling", t0, |a, s| a.sampling_s += s);
        if new.len() != reqs.len() * h * d {
            bail!(
                "plan source returned {} values for {} plans of [{h}, {d}]",
                new.len(),
                reqs.len()
            );
        }
        let chosen = if n > 1 {
            self.surest(&s0, &new, actions)?
        } else {
            (0..group.len()).collect()
        };
        self.acct.plans += group.len() as u64;
        if warm {
            self.acct.warm_plans += group.len() as u64;
        }
        self.acct.sample_calls += 1;
        self.acct.nfe += nfe as u64;
        for (&i, &row) in group.iter().zip(&chosen) {
            let e = &mut self.envs[i];
            e.plan = new[row * h * d..(row + 1) * h * d].to_vec();
            e.index = 0;
            e.plans_this_episode += 1;
        }
        Ok(())
    }

    /// For each env's N candidate rows of `new` ([rows, H, D], `s0` [rows, D]), the row whose
    /// first transition f(s_t, ŝ_1) has the lowest entropy (the first on ties).
    fn surest(
        &mut self,
        s0: &[f32],
        new: &[f32],
        actions: &mut dyn ActionSource,
    ) -> Result<Vec<usize>> {
        let (d, n) = (self.dim, self.candidates);
        let rows = s0.len() / d;
        let hd = new.len() / rows;
        let pairs: Vec<f32> = (0..rows)
            .flat_map(|r| {
                let s = &s0[r * d..(r + 1) * d];
                let next = &new[r * hd + d..r * hd + 2 * d];
                s.iter().chain(next).copied()
            })
            .collect();
        let t0 = std::time::Instant::now();
        let preds = actions.predict(&pairs)?;
        self.timed("candidates", t0, |a, s| a.ensemble_s += s);
        self.acct.ensemble_evals += rows as u64;
        Ok(pick_candidates(&preds, n, self.vote))
    }

    /// Adds the time since `t0` to a counter and, when tracing, records the span.
    pub fn timed(
        &mut self,
        name: &str,
        t0: std::time::Instant,
        add: impl FnOnce(&mut Accounting, f64),
    ) {
        add(&mut self.acct, t0.elapsed().as_secs_f64());
        if let Some(t) = &mut self.tracer {
            t.span(name, "plan", t0);
        }
    }

    /// [len, 2D] pairs (observed s_t, plan row `next(plan)`) for the listed envs.
    fn pairs(&self, envs: &[usize], obs: &[f32], next: impl Fn(&EnvPlan) -> usize) -> Vec<f32> {
        let d = self.dim;
        let mut v = Vec::with_capacity(envs.len() * 2 * d);
        for &i in envs {
            let e = &self.envs[i];
            let j = next(e);
            v.extend_from_slice(&obs[i * d..(i + 1) * d]);
            v.extend_from_slice(&e.plan[j * d..(j + 1) * d]);
        }
        v
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn candidates_are_kept_by_entropy_or_by_their_vote() {
        let p = |action: usize, entropy: f32| Prediction {
            action,
            entropy,
            aleatoric: 0.0,
        };
        // env 0: actions 1, 2, 2, 3; env 1: a tie of two actions two each
        let preds = [
            p(1, 0.1),
            p(2, 0.5),
            p(2, 0.4),
            p(3, 0.2),
            p(0, 0.3),
            p(4, 0.6),
            p(4, 0.2),
            p(0, 0.25),
        ];
        assert_eq!(pick_candidates(&preds, 4, false), [0, 6]);
        // the most common action (2), its surest candidate; the tie goes to the surest (4)
        assert_eq!(pick_candidates(&preds, 4, true), [2, 6]);
        // no majority: every action once, the surest of all
        assert_eq!(pick_candidates(&preds[..2], 2, true), [0]);
    }

    use super::*;

    /// Plans a straight line: ŝ_j = s0 + j (every dimension); warm calls are recorded.
    struct Line {
        h: usize,
        calls: Vec<usize>,
        warm: Vec<(Vec<f32>, usize)>,
    }
    impl Line {
        fn new(h: usize) -> Line {
            Line {
                h,
                calls: vec![],
                warm: vec![],
            }
        }
    }
    impl PlanSource for Line {
        fn horizon(&self) -> usize {
            self.h
        }
        fn plan(&mut self, s0: &[f32], requests: &[u32]) -> Result<Vec<f32>> {
            self.calls.push(requests.len());
            let d = s0.len() / requests.len();
            Ok((0..requests.len())
                .flat_map(|b| (0..self.h).flat_map(move |j| (0..d).map(move |k| (b, j, k))))
                .map(|(b, j, k)| s0[b * d + k] + j as f32)
                .collect())
        }
        fn nfe_per_call(&self) -> usize {
            10
        }
        fn plan_warm(
            &mut self,
            s0: &[f32],
            requests: &[u32],
            start: &[f32],
            steps: usize,
        ) -> Result<Vec<f32>> {
            self.warm.push((start.to_vec(), steps));
            let cold_calls = self.calls.len();
            let plans = self.plan(s0, requests);
            self.calls.truncate(cold_calls);
            plans
        }
    }

    /// Certain (action 1) when the planned next state is observed + 1, uncertain otherwise.
    struct Checker;
    impl ActionSource for Checker {
        fn predict(&mut self, pairs: &[f32]) -> Result<Vec<Prediction>> {
            Ok(pairs
                .chunks(2)
                .map(|p| {
                    let ok = (p[1] - p[0] - 1.0).abs() < 1e-6;
                    Prediction {
                        action: 1,
                        entropy: if ok { 0.0 } else { 1.0 },
                        aleatoric: 0.0,
                    }
                })
                .collect())
        }
    }

    /// Runs `steps` steps of one env whose state advances by 1 per step, except that at
    /// `jump` it jumps by 5 (the world diverges from the plan).
    fn run(kind: PlannerKind, steps: usize, jump: usize) -> (Accounting, Vec<usize>) {
        let mut p = Planner::new(kind, 1, 1).unwrap();
        let mut src = Line::new(6);
        let mut s = 0.0f32;
        for t in 0..steps {
            p.act(&[s], &[true], &[0], &mut src, &mut Checker).unwrap();
            s += if t + 1 == jump { 5.0 } else { 1.0 };
        }
        (p.acct, src.calls)
    }

    #[test]
    fn baselines_replan_on_their_schedule() {
        let (a, _) = run(PlannerKind::Continuous, 10, 99);
        assert_eq!((a.plans, a.env_steps, a.nfe), (10, 10, 100));
        // H = 6: a plan lasts 5 steps.
        let (a, _) = run(PlannerKind::NoReplan, 10, 3);
        assert_eq!(a.plans, 2);
        assert_eq!(a.replans_by_exhaustion, 1);
        let (a, _) = run(PlannerKind::FixedInterval { k: 2 }, 10, 99);
        assert_eq!(a.plans, 5);
        assert!(
            (a.saved_nfe_pct(10, &PlannerKind::FixedInterval { k: 2 }.into()) - 50.0).abs() < 1e-9
        );
    }

    #[test]
    fn a_constant_policy_acts_alike_asks_no_model_and_is_named_by_its_action() {
        let slower = PlannerKind::Always { action: 4 };
        let mut p = Planner::new(slower, 1, 3).unwrap();
        let mut src = Line::new(6);
        for _ in 0..4 {
            let a = p
                .act(
                    &[0.0, 1.0, 2.0],
                    &[true, false, true],
                    &[0; 3],
                    &mut src,
                    &mut Checker,
                )
                .unwrap();
            assert_eq!((a[0], a[2]), (4, 4));
        }
        assert!(src.calls.is_empty(), "no plan drawn");
        let a = &p.acct;
        assert_eq!(
            (a.env_steps, a.plans, a.nfe, a.ensemble_evals),
            (8, 0, 0, 0)
        );
        assert_eq!(slower.label(), "always-slower");
        assert_eq!(PlannerKind::Always { action: 1 }.label(), "always-idle");
        assert!(!slower.plans() && !PlannerKind::Bc.plans() && PlannerKind::Continuous.plans());
        assert!(PlannerKind::Always { action: 5 }.validate().is_err());
    }

    #[test]
    fn adaptive_replans_when_the_world_leaves_the_plan() {
        let adaptive = PlannerKind::Adaptive {
            epsilon: 0.5,
            uncertainty: Uncertainty::Total,
        };
        // No surprise: plans are renewed only when exhausted (every 5 steps).
        let (a, _) = run(adaptive, 10, 99);
        assert_eq!((a.plans, a.replans_by_gate), (2, 0));
        // A jump after step 2 makes the next check uncertain: one extra plan, made at once.
        let (a, _) = run(adaptive, 10, 2);
        assert_eq!(a.replans_by_gate, 1);
        assert_eq!(a.plans, 3);
    }

    #[test]
    fn replans_of_many_envs_share_one_call() {
        let mut p = Planner::new(PlannerKind::Continuous, 4, 1).unwrap();
        let mut src = Line::new(4);
        let active = [true, false, true, true];
        let a = p
            .act(&[0.0; 4], &active, &[0, 1, 2, 3], &mut src, &mut Checker)
            .unwrap();
        assert_eq!(src.calls, vec![3]);
        assert_eq!(a, vec![1, 0, 1, 1]);
        assert_eq!(p.acct.env_steps, 3);
    }

    #[test]
    fn a_shifted_plan_moves_up_pads_with_its_last_state_and_starts_now() {
        // H 4, D 2: rows (j, 10 j).
        let plan: Vec<f32> = (0..4).flat_map(|j| [j as f32, 10.0 * j as f32]).collect();
        let now = [9.0, 9.0];
        let got = |shift| shifted_plan(&plan, 2, shift, &now);
        assert_eq!(got(0), [9., 9., 1., 10., 2., 20., 3., 30.]);
        assert_eq!(got(1), [9., 9., 2., 20., 3., 30., 3., 30.]);
        assert_eq!(got(2), [9., 9., 3., 30., 3., 30., 3., 30.]);
        assert_eq!(got(7), [9., 9., 3., 30., 3., 30., 3., 30.]);
    }

    #[test]
    fn warm_replans_start_from_the_shifted_plan_and_count_k_w_each() {
        let spec = PlannerSpec::warm(PlannerKind::Continuous, 2);
        assert_eq!(spec.label(), "continuous(warm=2)");
        let mut p = Planner::new(spec, 1, 1).unwrap();
        let mut src = Line::new(6);
        for t in 0..5 {
            let s = [t as f32];
            p.act(&s, &[true], &[0], &mut src, &mut Checker).unwrap();
        }
        // The first plan is cold, the four after it warm, one call each.
        assert_eq!(src.calls, vec![1]);
        assert_eq!(src.warm.len(), 4);
        assert!(src.warm.iter().all(|(_, k)| *k == 2));
        // At step 1 the plan made at 0 (0, 1, ..., 5) is shifted by one, with the state now
        // (1) first and its last state repeated.
        assert_eq!(src.warm[0].0, [1., 2., 3., 4., 5., 5.]);
        let a = &p.acct;
        assert_eq!(
            (a.plans, a.warm_plans, a.nfe, a.sample_calls),
            (5, 4, 18, 5)
        );
        assert_eq!(a.plan_nfe(10, &spec), 18);
        assert!((a.saved_nfe_pct(10, &spec) - 64.0).abs() < 1e-9);
        // Cold, the same run would save nothing.
        let (cold, _) = run(PlannerKind::Continuous, 5, 99);
        let cold_spec = PlannerKind::Continuous.into();
        assert_eq!(
            (cold.warm_plans, cold.saved_nfe_pct(10, &cold_spec)),
            (0, 0.0)
        );
        // A new episode starts cold again.
        p.reset_env(0);
        p.act(&[0.0], &[true], &[1], &mut src, &mut Checker)
            .unwrap();
        assert_eq!((src.calls.len(), src.warm.len()), (2, 4));
    }

    /// Answers every check with the entropy and aleatoric part it was made with.
    struct Fixed(f32, f32);
    impl ActionSource for Fixed {
        fn predict(&mut self, pairs: &[f32]) -> Result<Vec<Prediction>> {
            Ok((0..pairs.len() / 2)
                .map(|_| Prediction {
                    action: 1,
                    entropy: self.0,
                    aleatoric: self.1,
                })
                .collect())
        }
    }

    /// Gate-fired replans over 4 steps of one env (H 6: no plan runs out).
    fn gate_replans(uncertainty: Uncertainty, epsilon: f32, answer: Fixed) -> u64 {
        let kind = PlannerKind::Adaptive {
            epsilon,
            uncertainty,
        };
        let mut p = Planner::new(kind, 1, 1).unwrap();
        let mut src = Line::new(6);
        let mut answer = answer;
        for t in 0..4 {
            p.act(&[t as f32], &[true], &[0], &mut src, &mut answer)
                .unwrap();
        }
        p.acct.replans_by_gate
    }

    #[test]
    fn the_gate_replans_at_u_equal_epsilon_and_reads_the_uncertainty_it_names() {
        let total = Uncertainty::Total;
        // Executes while u < epsilon: u = epsilon replans (3 checks after the first plan).
        assert_eq!(gate_replans(total, 0.5, Fixed(0.5, 0.0)), 3);
        assert_eq!(gate_replans(total, 0.5, Fixed(0.499, 0.0)), 0);
        assert_eq!(gate_replans(total, 0.5, Fixed(0.501, 0.0)), 3);
        // Epistemic: total 0.75 of which aleatoric 0.5 leaves 0.25 of disagreement.
        let epi = Uncertainty::Epistemic;
        assert_eq!(gate_replans(epi, 0.5, Fixed(0.75, 0.5)), 0);
        assert_eq!(gate_replans(total, 0.5, Fixed(0.75, 0.5)), 3);
        assert_eq!(gate_replans(epi, 0.25, Fixed(0.75, 0.5)), 3);
        assert_eq!(gate_replans(epi, 0.26, Fixed(0.75, 0.5)), 0);
        // Aleatoric above total (rounding) reads as no disagreement, never negative.
        assert_eq!(gate_replans(epi, 0.0, Fixed(0.2, 0.3)), 3);
        assert_eq!(gate_replans(epi, 1e-9, Fixed(0.2, 0.3)), 0);
    }

    /// Row r of a call (candidate c = r % n of its env) plans ŝ_j = s0 + j (2 - c / 2).
    struct Slopes {
        n: usize,
        requests: Vec<u32>,
    }
    impl PlanSource for Slopes {
        fn horizon(&self) -> usize {
            4
        }
        fn plan(&mut self, s0: &[f32], requests: &[u32]) -> Result<Vec<f32>> {
            self.requests.extend_from_slice(requests);
            let n = self.n;
            Ok((0..requests.len())
                .flat_map(|r| (0..4).map(move |j| (r, j)))
                .map(|(r, j)| s0[r] + j as f32 * (2.0 - (r % n) as f32 / 2.0))
                .collect())
        }
        fn nfe_per_call(&self) -> usize {
            10
        }
    }

    /// Entropy |ŝ_1 - s - 1|: a plan that moves by 1 a step reads surely.
    struct Distance;
    impl ActionSource for Distance {
        fn predict(&mut self, pairs: &[f32]) -> Result<Vec<Prediction>> {
            Ok(pairs
                .chunks(2)
                .map(|p| Prediction {
                    action: 1,
                    entropy: (p[1] - p[0] - 1.0).abs(),
                    aleatoric: 0.0,
                })
                .collect())
        }
    }

    #[test]
    fn candidates_share_a_call_and_the_surest_is_kept() {
        let spec = PlannerSpec::from(PlannerKind::Continuous).with_candidates(3);
        assert_eq!(spec.label(), "continuous(n=3)");
        let mut p = Planner::new(spec, 2, 1).unwrap();
        let mut src = Slopes {
            n: 3,
            requests: vec![],
        };
        let mut rec = Vec::new();
        p.act_recorded(
            &[0.0, 5.0],
            &[true, true],
            &[0, 1],
            &mut src,
            &mut Distance,
            Some(&mut rec),
        )
        .unwrap();
        // Six rows in one call; each env keeps its slope-1 candidate (c = 2).
        assert_eq!(src.requests.len(), 6);
        assert_eq!(src.requests[0], request_id(0, 0));
        assert_eq!(src.requests[3], request_id(1, 0));
        let distinct: std::collections::BTreeSet<u32> = src.requests.iter().copied().collect();
        assert_eq!(distinct.len(), 6, "{:?}", src.requests);
        let plan = |i: usize| rec[i].as_ref().unwrap().plan.clone();
        assert_eq!(plan(0), [0.0, 1.0, 2.0, 3.0]);
        assert_eq!(plan(1), [5.0, 6.0, 7.0, 8.0]);
        let a = &p.acct;
        assert_eq!((a.plans, a.sample_calls, a.nfe), (2, 1, 10));
        // 6 candidate reads, then the 2 first actions.
        assert_eq!(a.ensemble_evals, 8);
        // NFE counts every candidate: 2 plans x K 10 x 3.
        assert_eq!(a.plan_nfe(10, &spec), 60);
        assert!(Planner::new(spec.with_candidates(0), 1, 1).is_err());
    }

    #[test]
    fn runs_written_before_warm_starts_read_as_cold_single_plans() {
        let old: PlannerSpec = serde_json::from_str(r#"{"kind": "continuous"}"#).unwrap();
        assert_eq!(old, PlannerKind::Continuous.into());
        let old: PlannerSpec = serde_json::from_str(
            r#"{"kind": "adaptive", "epsilon": 0.5, "uncertainty": "epistemic"}"#,
        )
        .unwrap();
        let kind = PlannerKind::Adaptive {
            epsilon: 0.5,
            uncertainty: Uncertainty::Epistemic,
        };
        assert_eq!(old, kind.into());
        let spec = PlannerSpec::warm(kind, 3).with_candidates(2);
        let json = serde_json::to_string(&spec).unwrap();
        assert_eq!(serde_json::from_str::<PlannerSpec>(&json).unwrap(), spec);
    }

    #[test]
    fn labels_carry_the_warm_start() {
        let adaptive = PlannerKind::Adaptive {
            epsilon: 0.1,
            uncertainty: Uncertainty::Total,
        };
        assert_eq!(
            PlannerSpec::warm(adaptive, 3).label(),
            "adaptive(eps=0.1, warm=3)"
        );
        assert_eq!(PlannerSpec::warm(adaptive, 0).label(), "adaptive(eps=0.1)");
        let fixed = PlannerKind::FixedInterval { k: 4 };
        assert_eq!(PlannerSpec::warm(fixed, 1).label(), "fixed(k=4, warm=1)");
    }

    #[test]
    fn bad_settings_are_errors() {
        let k = PlannerKind::Adaptive {
            epsilon: f32::NAN,
            uncertainty: Uncertainty::Total,
        };
        assert!(Planner::new(k, 1, 1).is_err());
        assert!(Planner::new(PlannerKind::FixedInterval { k: 0 }, 1, 1).is_err());
    }
}
