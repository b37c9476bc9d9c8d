//! Playing evaluation episodes: a planner over many environments, each episode seeded by its
//! index so every planner meets the same traffic.

use crate::data::normalizer::Normalizer;
use crate::plan::decision::Decision;
use crate::plan::planner::{Accounting, ActionSource, PlanSource, Planner, PlannerSpec};
use crate::rollout::env::Env;
use crate::rollout::runner::Runner;
use anyhow::Result;
use serde::{Deserialize, Serialize};

/// One finished evaluation episode.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    pub index: u64,
    pub seed: u64,
    pub len: usize,
    pub crashed: bool,
    /// Sum of rewards.
    pub ret: f64,
    /// Mean of the per-step high-speed reward.
    pub high_speed: f64,
    pub plans: u64,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct EvalRun {
    pub planner: String,
    pub kind: PlannerSpec,
    pub episodes: Vec<EpisodeRecord>,
    pub acct: Accounting,
    /// U-Net forwards per cold sampling call (K, or the DDIM step count).
    pub nfe_per_plan: usize,
    pub wall_s: f64,
    /// Perfetto trace JSON of the first steps, when asked for.
    #[serde(skip)]
    pub trace: Option<String>,
}

/// Sees every step of `run_planner`, for drawing an episode; evaluation has none.
pub trait StepObserver<E> {
    /// After the planner decided and before the envs step: the envs as they are, and per env
    /// the decision (None for idle envs).
    fn decided(&mut self, envs: &[E], decisions: &[Option<Decision>]);
    /// After the last step. An env whose last episode has ended was not reset, so it still
    /// holds that episode's final state.
    fn finished(&mut self, envs: &[E]);
}

/// The normaliser and the two sources the planner plays with.
pub struct Models<'a> {
    pub norm: &'a Normalizer,
    pub plans: &'a mut dyn PlanSource,
    pub actions: &'a mut dyn ActionSource,
}

/// Plays episodes `episodes` (e.g. 0..n, or a shard's block) of the seed stream `seed` with
/// `kind` and returns them in index order.
/// `observer` sees every step (drawing an episode); the evaluation passes None.
pub fn run_planner<E: Env>(
    envs: Vec<E>,
    (seed, episodes): (u64, std::ops::Range<u64>),
    kind: impl Into<PlannerSpec>,
    models: Models,
    trace_spans: usize,
    mut progress: impl FnMut(usize),
    mut observer: Option<&mut dyn StepObserver<E>>,
) -> Result<EvalRun> {
    let Models {
        norm,
        plans,
        actions,
    } = models;
    let t_start = std::time::Instant::now();
    let n = envs.len();
    let mut runner = Runner::starting_at(envs, seed, episodes.start, Some(episodes.end));
    let d = runner.obs_dim();
    let kind = kind.into();
    let mut planner = Planner::new(kind, n, d)?;
    if trace_spans > 0 {
        planner.tracer = Some(crate::report::perfetto::Tracer::new(trace_spans));
    }
    let mut records = Vec::with_capacity(episodes.clone().count());
    let mut decisions = Vec::new();
    while runner.any_active() {
        let mut obs = runner.obs.clone();
        norm.normalize(&mut obs);
        let active: Vec<bool> = (0..n).map(|i| runner.is_active(i)).collect();
        let episode: Vec<u64> = (0..n).map(|i| runner.current_episode(i)).collect();
        let rec = observer.is_some().then_some(&mut decisions);
        let acts = planner.act_recorded(&obs, &active, &episode, plans, actions, rec)?;
        if let Some(o) = observer.as_deref_mut() {
            o.decided(&runner.envs, &decisions);
        }
        let t0 = std::time::Instant::now();
        let (_, done) = runner.step(&acts);
        planner.timed("sim step", t0, |a, s| a.sim_s += s);
        for e in done {
            records.push(EpisodeRecord {
                index: e.index,
                seed: e.seed,
                len: e.len,
                crashed: e.crashed,
                ret: e.ret,
                high_speed: e.high_speed / e.len.max(1) as f64,
                plans: planner.plans_in_episode(e.env),
            });
            planner.reset_env(e.env);
            progress(records.len());
        }
    }
    if let Some(o) = observer {
        o.finished(&runner.envs);
    }
    records.sort_by_key(|r| r.index);
    Ok(EvalRun {
        planner: kind.label(),
        kind,
        episodes: records,
        acct: planner.acct,
        nfe_per_plan: plans.nfe_per_call(),
        wall_s: t_start.elapsed().as_secs_f64(),
        trace: planner.tracer.as_ref().map(|t| t.to_json()),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::normalizer::NormKind;
    use crate::plan::gate::Prediction;
    use crate::rollout::env::MatchEnv;

    /// Plans that repeat the current state.
    struct Still(usize);
    impl PlanSource for Still {
        fn horizon(&self) -> usize {
            self.0
        }
        fn plan(&mut self, s0: &[f32], requests: &[u32]) -> Result<Vec<f32>> {
            let d = s0.len() / requests.len();
            Ok(s0.chunks(d).flat_map(|s| s.repeat(self.0)).collect())
        }
        fn nfe_per_call(&self) -> usize {
            20
        }
    }

    /// Acts on the observed half of the pair: the one-hot's position (normalised to +1).
    struct ReadObs(usize);
    impl ActionSource for ReadObs {
        fn predict(&mut self, pairs: &[f32]) -> Result<Vec<Prediction>> {
            Ok(pairs
                .chunks(2 * self.0)
                .map(|p| Prediction {
                    action: crate::expert::policy::argmax(&p[..self.0]),
                    entropy: 0.0,
                    aleatoric: 0.0,
                })
                .collect())
        }
    }

    #[test]
    fn continuous_and_long_horizon_play_the_same_episodes() {
        let norm =
            Normalizer::fit(NormKind::Minmax, &[0.0, 1.0, 0.0, 1.0, 0.0, 1.0], 3, 8).unwrap();
        let go = |kind| {
            let envs = (0..3).map(|_| MatchEnv::new(3, 6)).collect();
            let models = Models {
                norm: &norm,
                plans: &mut Still(4),
                actions: &mut ReadObs(3),
            };
            run_planner(envs, (4, 0..7), kind, models, 100, |_| {}, None).unwrap()
        };
        use crate::plan::planner::PlannerKind;
        let cont = go(PlannerKind::Continuous);
        let long = go(PlannerKind::NoReplan);
        assert_eq!(cont.episodes.len(), 7);
        let idx: Vec<u64> = cont.episodes.iter().map(|e| e.index).collect();
        assert_eq!(idx, (0..7).collect::<Vec<_>>());
        // Reading the observation earns every step, whatever the planner.
        assert!(cont.episodes.iter().all(|e| e.ret == 6.0 && e.len == 6));
        assert_eq!(cont.acct.plans, 42);
        // H = 4: a plan lasts 3 steps, so 2 per 6-step episode.
        assert_eq!(long.acct.plans, 14);
        assert!(long.episodes.iter().all(|e| e.plans == 2));
        let trace: serde_json::Value = serde_json::from_str(cont.trace.as_ref().unwrap()).unwrap();
        let names: Vec<&str> = trace["traceEvents"]
            .as_array()
            .unwrap()
            .iter()
            .map(|e| e["name"].as_str().unwrap())
            .collect();
        assert!(
            names.contains(&"sim step") && names.contains(&"sampling"),
            "{names:?}"
        );
        let m = crate::eval::metrics::Metrics::from_run(&long, 0);
        assert!((m.saved_nfe_pct - 100.0 * (1.0 - 14.0 / 42.0)).abs() < 1e-9);
        assert!((m.nfe_per_step - 14.0 * 20.0 / 42.0).abs() < 1e-9);
    }
}
