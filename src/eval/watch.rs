//! One evaluation episode played alone with everything recorded, for drawing it: per step the
//! scene, the planner's decision, and each plan's ego path in world coordinates.
//!
//! The episode is the one `adaplan eval planners` plays as the same index: the same seed
//! (`Runner::starting_at` seeds episode e from (seed, e) whatever env plays it) and the same
//! plan noise (keyed by (episode, plan number), not by batch position); the sampler and the
//! ensemble treat every row on its own, so one env alone meets what a batch of them met.

pub use super::episodes::Models;
use super::episodes::{EpisodeRecord, StepObserver, run_planner};
use crate::data::normalizer::Normalizer;
use crate::plan::decision::{Decision, Replan};
use crate::plan::gate::Uncertainty;
use crate::plan::planner::{PlannerKind, PlannerSpec};
use crate::rollout::env::Env;
use crate::sim::observe::Observer;
use crate::sim::vehicle::Vehicle;
use crate::sim::{EnvConfig, HighwayEnv};
use anyhow::{Result, bail};

/// The vehicles of an environment's current state (ego first), for drawing.
pub trait Scene {
    fn scene(&self) -> Vec<Vehicle>;
}

impl Scene for HighwayEnv {
    fn scene(&self) -> Vec<Vehicle> {
        self.vehicles().to_vec()
    }
}

/// What drawing needs to know about the environment: how to read an observation back into
/// world units, the policy period, the lanes and the action names.
#[derive(Clone, Debug)]
pub struct EnvView {
    observer: Observer,
    /// Values per vehicle row of an observation.
    row: usize,
    /// Seconds per policy step.
    pub dt: f64,
    pub lanes: usize,
    pub actions: Vec<&'static str>,
}

impl EnvView {
    pub fn new(env: &EnvConfig) -> Result<EnvView> {
        let o = &env.observation;
        for f in ["y", "vx"] {
            if !o.features.iter().any(|g| g == f) {
                bail!(
                    "key `env.observation.features`: drawing the planned path needs `{f}`, the features are {:?}",
                    o.features
                );
            }
        }
        let actions =
            crate::sim::control::meta_actions(env.action.longitudinal, env.action.lateral)
                .into_iter()
                .map(|m| m.name())
                .collect();
        Ok(EnvView {
            observer: Observer::new(o, env.lanes_count),
            row: o.features.len(),
            dt: 1.0 / f64::from(env.policy_frequency),
            lanes: env.lanes_count,
            actions,
        })
    }

    /// The ego's path through a plan ([H, D] normalised states) in world coordinates, from
    /// the ego's real position `start` when the plan was made. y is the plan's own (the ego
    /// row holds the absolute lateral position); x is `start`'s advanced by the plan's
    /// speeds (trapezoids over `dt`), because the ego row's absolute x is clipped at 200 m
    /// and so reads 200 m on nearly every step of an episode.
    pub fn ego_path(&self, plan: &[f32], norm: &Normalizer, start_x: f64) -> Vec<[f64; 2]> {
        let mut raw = plan.to_vec();
        norm.unnormalize(&mut raw);
        let mut x = start_x;
        let mut last_vx: Option<f64> = None;
        raw.chunks(norm.dim())
            .map(|s| {
                let ego = &s[..self.row];
                let vx = self.observer.unmap(ego, "vx").unwrap_or(0.0);
                if let Some(v) = last_vx {
                    x += self.dt * (v + vx) / 2.0;
                }
                last_vx = Some(vx);
                [x, self.observer.unmap(ego, "y").unwrap_or(0.0)]
            })
            .collect()
    }
}

/// One plan as drawn: the step it was made at, why, and the ego's path through it.
#[derive(Clone, Debug, PartialEq)]
pub struct DrawnPlan {
    pub step: usize,
    pub why: Replan,
    pub path: Vec<[f64; 2]>,
}

/// One step: the scene before it and what the planner decided.
#[derive(Clone, Debug)]
pub struct WatchedStep {
    pub vehicles: Vec<Vehicle>,
    pub decision: Decision,
}

/// The crash, as the last state shows it.
#[derive(Clone, Debug, PartialEq)]
pub struct Crash {
    /// The step whose outcome was the crash (0-based).
    pub step: usize,
    /// The vehicle the ego collided with (index in the scene), where one crashed with it.
    pub other: Option<usize>,
    /// The other's position relative to the ego's, m (x along the road, y to the right).
    pub offset: [f64; 2],
}

/// A recorded episode.
#[derive(Clone, Debug)]
pub struct Watched {
    pub kind: PlannerSpec,
    /// What the evaluation reports for this episode.
    pub record: EpisodeRecord,
    pub steps: Vec<WatchedStep>,
    /// Every plan made, in order (as many as `record.plans`).
    pub plans: Vec<DrawnPlan>,
    /// The scene after the last step.
    pub last: Vec<Vehicle>,
    pub view: EnvView,
}

impl Watched {
    /// The scene before step `t`, or after the last step for `t = len`.
    pub fn scene(&self, t: usize) -> &[Vehicle] {
        self.steps.get(t).map_or(&self.last, |s| &s.vehicles)
    }

    /// The index in `plans` of the plan in force at step `t` (the last one's after the end).
    pub fn plan_at(&self, t: usize) -> Option<usize> {
        let d = &self.steps.get(t).or(self.steps.last())?.decision;
        (d.plans_so_far as usize).checked_sub(1)
    }

    /// The threshold and the uncertainty it applies to, for planners with a gate.
    pub fn gate(&self) -> Option<(f32, Uncertainty)> {
        match self.kind.kind {
            PlannerKind::Adaptive {
                epsilon,
                uncertainty,
            } => Some((epsilon, uncertainty)),
            _ => None,
        }
    }

    /// Which vehicle the ego hit, and when. None when the episode did not crash.
    pub fn crash(&self) -> Option<Crash> {
        let len = self.steps.len();
        let k = (0..=len).find(|&t| self.scene(t).first().is_some_and(|e| e.crashed))?;
        let now = self.scene(k);
        let before = self.scene(k.saturating_sub(1));
        let ego = &now[0];
        let dist = |v: &Vehicle| (v.x - ego.x).hypot(v.y - ego.y);
        let nearest = |newly: bool| {
            (1..now.len())
                .filter(|&j| now[j].crashed && !(newly && before.get(j).is_some_and(|b| b.crashed)))
                .min_by(|&a, &b| dist(&now[a]).total_cmp(&dist(&now[b])))
        };
        // The partner crashed in the same step; else the ego ran into an earlier wreck.
        let other = nearest(true).or_else(|| nearest(false));
        Some(Crash {
            step: k.saturating_sub(1),
            other,
            offset: other.map_or([0.0; 2], |j| [now[j].x - ego.x, now[j].y - ego.y]),
        })
    }
}

/// Plays evaluation episode `index` of the seed stream `seed` alone in `env`, recording it.
pub fn watch_episode<E: Env + Scene>(
    env: E,
    seed: u64,
    index: u64,
    kind: impl Into<PlannerSpec>,
    models: Models,
    view: &EnvView,
) -> Result<Watched> {
    let mut rec = Recorder {
        view,
        norm: models.norm,
        steps: Vec::new(),
        plans: Vec::new(),
        last: Vec::new(),
    };
    let run = run_planner(
        vec![env],
        (seed, index..index + 1),
        kind.into(),
        models,
        0,
        |_| {},
        Some(&mut rec),
    )?;
    let Some(record) = run.episodes.into_iter().next() else {
        bail!("episode {index} was not played");
    };
    Ok(Watched {
        kind: run.kind,
        record,
        steps: rec.steps,
        plans: rec.plans,
        last: rec.last,
        view: view.clone(),
    })
}

/// Keeps env 0's steps (the only env `watch_episode` plays).
struct Recorder<'a> {
    view: &'a EnvView,
    norm: &'a Normalizer,
    steps: Vec<WatchedStep>,
    plans: Vec<DrawnPlan>,
    last: Vec<Vehicle>,
}

impl<E: Scene> StepObserver<E> for Recorder<'_> {
    fn decided(&mut self, envs: &[E], decisions: &[Option<Decision>]) {
        let Some(d) = decisions.first().cloned().flatten() else {
            return;
        };
        let vehicles = envs[0].scene();
        if let Some(why) = d.replan {
            let x = vehicles.first().map_or(0.0, |e| e.x);
            self.plans.push(DrawnPlan {
                step: self.steps.len(),
                why,
                path: self.view.ego_path(&d.plan, self.norm, x),
            });
        }
        self.steps.push(WatchedStep {
            vehicles,
            decision: d,
        });
    }

    fn finished(&mut self, envs: &[E]) {
        self.last = envs[0].scene();
    }
}

/// Stand-in models for tests of the recording and of the drawing: a one-hot environment, a
/// planner that drives a known path, and an ensemble that doubts some states.
#[cfg(test)]
pub(crate) mod stand_in {
    use super::*;
    use crate::data::normalizer::NormKind;
    use crate::plan::gate::{Prediction, Uncertainty};
    use crate::plan::planner::{ActionSource, PlanSource};
    use crate::rollout::env::MatchEnv;
    use crate::sim::vehicle::Driver;

    /// Where the stand-in ego always is.
    pub const EGO: [f64; 2] = [50.0, 4.0];
    pub const H: usize = 5;
    pub const SEED: u64 = 11;

    impl Scene for MatchEnv {
        fn scene(&self) -> Vec<Vehicle> {
            let driver = Driver::Mdp { speed_index: 1 };
            vec![Vehicle::new(4, EGO[0], EGO[1], 0.0, 20.0, driver)]
        }
    }

    /// A one-hot env of 5 values, read as one Kinematics row (presence, x, y, vx, vy).
    pub fn env() -> MatchEnv {
        MatchEnv::new(5, 12)
    }

    pub fn view() -> EnvView {
        let mut cfg = EnvConfig::preset("paper").unwrap();
        cfg.observation.vehicles_count = 1;
        EnvView::new(&cfg).unwrap()
    }

    /// Maps [0, 1] to [-1, 1] in every column.
    pub fn norm() -> Normalizer {
        Normalizer::fit(NormKind::Minmax, &[[0.0; 5], [1.0; 5]].concat(), 5, 8).unwrap()
    }

    /// The world path every plan of `Drive` describes from the stand-in ego: y = 4 + j / 2,
    /// vx = 20 + 4 j, so x = 50 + 20 j + 2 j^2 (trapezoids over 1 s steps).
    pub fn planned_world(j: usize) -> [f64; 2] {
        let j = j as f64;
        [EGO[0] + 20.0 * j + 2.0 * j * j, EGO[1] + 0.5 * j]
    }

    /// Plans the `planned_world` path whatever the state; remembers the noise keys it got.
    pub struct Drive {
        pub norm: Normalizer,
        pub requests: Vec<u32>,
    }

    impl PlanSource for Drive {
        fn horizon(&self) -> usize {
            H
        }
        fn plan(&mut self, _s0: &[f32], requests: &[u32]) -> Result<Vec<f32>> {
            self.requests.extend_from_slice(requests);
            // Observation units: y over [-16, 16] m, vx over [-80, 80] m/s (4 lanes).
            let mut one: Vec<f32> = (0..H)
                .flat_map(|j| {
                    let [_, y] = planned_world(j);
                    let vx = 20.0 + 4.0 * j as f64;
                    [1.0, 1.0, (y / 16.0) as f32, (vx / 80.0) as f32, 0.0]
                })
                .collect();
            self.norm.normalize(&mut one);
            Ok(one.repeat(requests.len()))
        }
        fn nfe_per_call(&self) -> usize {
            3
        }
    }

    /// Acts on the observed target (wrongly when it is 4); uncertain (1 nat, half of it
    /// epistemic) when the target is 0.
    pub struct Doubt;

    impl ActionSource for Doubt {
        fn predict(&mut self, pairs: &[f32]) -> Result<Vec<Prediction>> {
            Ok(pairs
                .chunks(10)
                .map(|p| {
                    let target = crate::expert::policy::argmax(&p[..5]);
                    let u = if target == 0 { 1.0 } else { 0.0 };
                    Prediction {
                        action: if target == 4 { 0 } else { target },
                        entropy: u,
                        aleatoric: u / 2.0,
                    }
                })
                .collect())
        }
    }

    pub fn adaptive() -> PlannerKind {
        PlannerKind::Adaptive {
            epsilon: 0.5,
            uncertainty: Uncertainty::Total,
        }
    }

    /// Episode `index` with the stand-ins, and the noise keys its plans asked for.
    pub fn watched(kind: PlannerKind, index: u64) -> (Watched, Vec<u32>) {
        let norm = norm();
        let mut plans = Drive {
            norm: norm.clone(),
            requests: Vec::new(),
        };
        let models = Models {
            norm: &norm,
            plans: &mut plans,
            actions: &mut Doubt,
        };
        let w = watch_episode(env(), SEED, index, kind, models, &view()).unwrap();
        (w, plans.requests)
    }
}

#[cfg(test)]
mod tests {
    use super::stand_in::*;
    use super::*;
    use crate::eval::episodes::run_planner;
    use crate::plan::planner::request_id;

    #[test]
    fn an_episode_played_alone_is_the_evaluations_episode() {
        let norm = norm();
        let mut plans = Drive {
            norm: norm.clone(),
            requests: Vec::new(),
        };
        let envs = (0..3).map(|_| env()).collect();
        let kind = adaptive();
        let models = Models {
            norm: &norm,
            plans: &mut plans,
            actions: &mut Doubt,
        };
        let batched = run_planner(envs, (SEED, 0..7), kind, models, 0, |_| {}, None).unwrap();
        // The episodes differ from each other, so a wrong seed or index shows.
        let rets: std::collections::BTreeSet<u64> =
            batched.episodes.iter().map(|e| e.ret as u64).collect();
        assert!(rets.len() > 1, "{:?}", batched.episodes);
        for index in [0, 4, 6] {
            let (w, requests) = watched(kind, index);
            assert_eq!(
                w.record, batched.episodes[index as usize],
                "episode {index}"
            );
            assert_eq!(w.steps.len(), w.record.len);
            // Every plan is drawn once, and its noise key is the one the batch used for it.
            assert_eq!(w.plans.len() as u64, w.record.plans);
            let keys: Vec<u32> = (0..w.record.plans as u32)
                .map(|p| request_id(index, p))
                .collect();
            assert_eq!(requests, keys);
            assert!(keys.iter().all(|k| plans.requests.contains(k)));
            let made = w.steps.iter().filter(|s| s.decision.replan.is_some());
            assert_eq!(made.count() as u64, w.record.plans);
        }
    }

    #[test]
    fn plans_are_recorded_with_their_reasons_and_world_paths() {
        let (w, _) = watched(adaptive(), 2);
        let why: Vec<Replan> = w.plans.iter().map(|p| p.why).collect();
        assert_eq!(why[0], Replan::Start);
        assert!(why.contains(&Replan::Gate), "{why:?}");
        // H = 5: a plan lasts at most 4 steps.
        let steps: Vec<usize> = w.plans.iter().map(|p| p.step).collect();
        assert!(steps.windows(2).all(|s| s[1] > s[0] && s[1] - s[0] < H));
        for p in &w.plans {
            assert_eq!(p.path.len(), H);
            for (j, q) in p.path.iter().enumerate() {
                let want = planned_world(j);
                assert!(
                    (q[0] - want[0]).abs() < 1e-3 && (q[1] - want[1]).abs() < 1e-4,
                    "state {j}: {q:?} vs {want:?}"
                );
            }
        }
        // The gate's verdict is kept where the ensemble was asked, with its epistemic part.
        let checked: Vec<&Decision> = w
            .steps
            .iter()
            .map(|s| &s.decision)
            .filter(|d| d.check.is_some())
            .collect();
        assert!(!checked.is_empty());
        for d in checked {
            let c = d.check.as_ref().unwrap();
            assert_eq!(c.epistemic(), c.entropy / 2.0);
            assert_eq!(d.replan == Some(Replan::Gate), c.entropy >= 0.5);
        }
        assert!(w.crash().is_none() && !w.record.crashed);
    }
}
