//! `HighwayEnv`: one highway-v0 environment: reset from a seed (highway-env's `_reset`,
//! `_create_vehicles`), `step` (`AbstractEnv.step` / `_simulate`), observation, reward,
//! termination, truncation and info.

use super::collision::Sweep;
use super::config::EnvConfig;
use super::control::{Meta, ego_act, meta_actions, speed_to_index};
use super::idm::{DELTA_RANGE, idm_act};
use super::observe::Observer;
use super::reward::{RewardParts, on_road, parts, total};
use super::rng::Pcg64;
use super::road::{LaneIndex, SPEED_LIMIT};
use super::vehicle::{Driver, Vehicle};
use anyhow::{Result, bail};
use std::f64::consts::PI;

/// What `step` reports besides the observation (highway-env's `info`).
#[derive(Clone, Debug, PartialEq)]
pub struct Info {
    /// Ego speed, m/s.
    pub speed: f64,
    pub crashed: bool,
    /// The action index that was applied.
    pub action: usize,
    pub rewards: RewardParts,
}

/// The result of one policy step.
#[derive(Clone, Debug, PartialEq)]
pub struct Step {
    /// Kinematics observation, rows x features flattened row-major (5 x 5 by default).
    pub obs: Vec<f32>,
    pub reward: f64,
    pub terminated: bool,
    pub truncated: bool,
    pub info: Info,
    /// With auto-reset (`VecEnv`): the last observation of the episode that just ended; `obs`
    /// is then the first one of the next episode.
    pub final_obs: Option<Vec<f32>>,
}

impl Step {
    pub fn done(&self) -> bool {
        self.terminated || self.truncated
    }
}

/// One environment. The ego is always `vehicles()[0]`.
#[derive(Clone, Debug)]
pub struct HighwayEnv {
    cfg: EnvConfig,
    vehicles: Vec<Vehicle>,
    rng: Pcg64,
    targets: Vec<f64>,
    actions: Vec<Meta>,
    observer: Observer,
    index: LaneIndex,
    sweep: Sweep,
    time: f64,
    steps: u64,
}

impl HighwayEnv {
    /// An environment for `cfg`, reset once without a seed (as highway-env's constructor
    /// does), from the generator of seed 0.
    pub fn new(cfg: &EnvConfig) -> Result<HighwayEnv> {
        cfg.validate()?;
        let mut env = HighwayEnv {
            cfg: cfg.clone(),
            vehicles: Vec::new(),
            rng: Pcg64::from_seed(0),
            targets: cfg.target_speeds(),
            actions: meta_actions(cfg.action.longitudinal, cfg.action.lateral),
            observer: Observer::new(&cfg.observation, cfg.lanes_count),
            index: LaneIndex::default(),
            sweep: Sweep::default(),
            time: 0.0,
            steps: 0,
        };
        env.reset_unseeded();
        Ok(env)
    }

    /// `reset(seed=seed)`: a fresh `Generator(PCG64(SeedSequence(seed)))`, then the traffic.
    pub fn reset(&mut self, seed: u64) -> Vec<f32> {
        self.rng = Pcg64::from_seed(seed);
        self.reset_unseeded()
    }

    /// `reset()` without a seed: the generator goes on from where it was.
    pub fn reset_unseeded(&mut self) -> Vec<f32> {
        self.time = 0.0;
        self.steps = 0;
        self.create_vehicles();
        self.observe()
    }

    /// Starts from a given state (a golden trace's reset snapshot): time 0, nothing drawn.
    pub fn from_state(cfg: &EnvConfig, vehicles: Vec<Vehicle>) -> Result<HighwayEnv> {
        let mut env = Self::new(cfg)?;
        if vehicles.is_empty() || !vehicles[0].is_ego() || vehicles[1..].iter().any(|v| v.is_ego())
        {
            bail!("state: vehicle 0 must be the ego and the only MDP vehicle");
        }
        if let Some((i, _)) = vehicles
            .iter()
            .enumerate()
            .find(|(_, v)| v.lane >= cfg.lanes_count || v.target_lane >= cfg.lanes_count)
        {
            bail!(
                "state: vehicle {i} is on a lane >= lanes_count {}",
                cfg.lanes_count
            );
        }
        let finite = |v: &Vehicle| {
            [
                v.x,
                v.y,
                v.heading,
                v.speed,
                v.target_speed,
                v.steering,
                v.acceleration,
            ]
            .iter()
            .all(|f| f.is_finite())
        };
        if let Some(i) = vehicles.iter().position(|v| !finite(v)) {
            bail!("state: vehicle {i} has a non-finite position, heading, speed or action");
        }
        env.vehicles = vehicles;
        env.time = 0.0;
        env.steps = 0;
        Ok(env)
    }

    /// `_create_vehicles` with `Vehicle.create_random` / `IDMVehicle.create_random` and
    /// `randomize_behavior`, drawing in highway-env's order.
    fn create_vehicles(&mut self) {
        let lanes = self.cfg.lanes_count;
        self.vehicles.clear();
        let (x, y) = self
            .spawn_point(Some(25.0), self.cfg.initial_lane_id, self.cfg.ego_spacing)
            .1;
        let mut ego = Vehicle::new(lanes, x, y, 0.0, 25.0, Driver::Mdp { speed_index: 0 });
        let idx = speed_to_index(ego.target_speed, &self.targets);
        ego.driver = Driver::Mdp { speed_index: idx };
        ego.target_speed = self.targets[idx];
        self.vehicles.push(ego);
        for _ in 0..self.cfg.vehicles_count {
            let (speed, (x, y)) = self.spawn_point(None, None, 1.0 / self.cfg.vehicles_density);
            let timer = super::num::py_mod((x + y) * PI, 1.0);
            let delta = self.rng.uniform(DELTA_RANGE[0], DELTA_RANGE[1]);
            let mut v = Vehicle::new(
                lanes,
                x,
                y,
                0.0,
                speed,
                Driver::Idm {
                    timer,
                    delta,
                    enable_lane_change: true,
                },
            );
            v.check_collisions = self.cfg.other_vehicles_check_collisions;
            self.vehicles.push(v);
        }
    }

    /// `create_random`'s lane, speed and position: ahead of the frontmost vehicle so far.
    fn spawn_point(
        &mut self,
        speed: Option<f64>,
        lane: Option<usize>,
        spacing: f64,
    ) -> (f64, (f64, f64)) {
        let lanes = self.cfg.lanes_count;
        let lane = lane.unwrap_or_else(|| self.rng.choice(lanes as u64) as usize);
        let speed = speed.unwrap_or_else(|| self.rng.uniform(0.7 * SPEED_LIMIT, 0.8 * SPEED_LIMIT));
        let default_spacing = 12.0 + 1.0 * speed;
        let offset = (spacing * default_spacing) * (-5.0 / 40.0 * lanes as f64).exp();
        let mut x0 = match self.vehicles.iter().map(|v| v.x).reduce(super::num::py_max) {
            Some(x) => x,
            None => 3.0 * offset,
        };
        x0 += offset * self.rng.uniform(0.9, 1.1);
        (speed, (x0, 4.0 * lane as f64))
    }

    /// One policy step with action index `action` (see `meta_actions`).
    pub fn step(&mut self, action: usize) -> Result<Step> {
        self.step_observed(action, |_, _| {})
    }

    /// `step`, calling `each_substep(substep, vehicles)` after every `road.step(dt)`.
    pub fn step_observed(
        &mut self,
        action: usize,
        mut each_substep: impl FnMut(u64, &[Vehicle]),
    ) -> Result<Step> {
        let Some(&meta) = self.actions.get(action) else {
            bail!(
                "action {action}: out of range, the action space has {} actions",
                self.actions.len()
            );
        };
        let frames = self.cfg.frames() as u64;
        let dt = 1.0 / self.cfg.simulation_frequency as f64;
        let lanes = self.cfg.lanes_count;
        self.time += 1.0 / self.cfg.policy_frequency as f64;
        for _ in 0..frames {
            if self.steps.is_multiple_of(frames) {
                ego_act(&mut self.vehicles[0], Some(meta), &self.targets, lanes);
            }
            self.road_act();
            for v in &mut self.vehicles {
                v.step(dt, lanes);
            }
            self.sweep.handle_collisions(&mut self.vehicles, dt);
            self.steps += 1;
            each_substep(self.steps, &self.vehicles);
        }
        let obs = self.observe();
        let ego = &self.vehicles[0];
        let rewards = parts(&self.cfg, ego);
        Ok(Step {
            obs,
            reward: total(&self.cfg, &rewards),
            terminated: ego.crashed || (self.cfg.offroad_terminal && !on_road(ego)),
            truncated: self.time >= self.cfg.duration,
            info: Info {
                speed: ego.speed,
                crashed: ego.crashed,
                action,
                rewards,
            },
            final_obs: None,
        })
    }

    /// `road.act()`: every vehicle in list order, the ego first.
    fn road_act(&mut self) {
        let lanes = self.cfg.lanes_count;
        self.index.rebuild(lanes, &self.vehicles);
        for i in 0..self.vehicles.len() {
            if self.vehicles[i].is_ego() {
                ego_act(&mut self.vehicles[i], None, &self.targets, lanes);
            } else {
                idm_act(&mut self.vehicles, i, &self.index, lanes);
            }
        }
    }

    pub fn observe(&self) -> Vec<f32> {
        let mut out = Vec::new();
        self.observer.observe(&self.vehicles, 0, &mut out);
        out
    }

    /// Which vehicle (list index; the ego is 0) each row of `observe()` shows.
    pub fn observed_vehicles(&self) -> Vec<usize> {
        self.observer.observed(&self.vehicles, 0)
    }

    /// The reward parts and total for the current state (what `step` reports).
    pub fn rewards(&self) -> (RewardParts, f64) {
        let p = parts(&self.cfg, &self.vehicles[0]);
        (p, total(&self.cfg, &p))
    }

    pub fn vehicles(&self) -> &[Vehicle] {
        &self.vehicles
    }

    pub fn config(&self) -> &EnvConfig {
        &self.cfg
    }

    /// Simulated seconds since the reset.
    pub fn time(&self) -> f64 {
        self.time
    }

    /// The action space size.
    pub fn n_actions(&self) -> usize {
        self.actions.len()
    }

    /// Observation shape (rows, features).
    /// How observations are encoded (features, ranges).
    pub fn observer(&self) -> &Observer {
        &self.observer
    }

    pub fn obs_shape(&self) -> [usize; 2] {
        self.observer.shape()
    }

    /// The generator (for checks against numpy's state).
    pub fn rng(&self) -> &Pcg64 {
        &self.rng
    }

    /// The index of a meta-action in this action space, if it has one.
    pub fn action_index(&self, meta: Meta) -> Option<usize> {
        self.actions.iter().position(|&m| m == meta)
    }

    /// What `action` would do now: itself, or IDLE's index where it would leave the ego's
    /// target speed and lane as they are (FASTER at the top target speed, SLOWER at the lowest, a
    /// lane change towards the road's edge), since (s_t, s_t+1) cannot tell those from IDLE.
    pub fn effective_action(&self, action: usize) -> usize {
        let (Some(&meta), Some(idle)) = (self.actions.get(action), self.action_index(Meta::Idle))
        else {
            return action;
        };
        let before = &self.vehicles[0];
        let mut after = before.clone();
        ego_act(&mut after, Some(meta), &self.targets, self.cfg.lanes_count);
        let same =
            after.target_speed == before.target_speed && after.target_lane == before.target_lane;
        if same { idle } else { action }
    }

    /// A copy holding only the ego and the vehicles within `radius` metres of it along the road
    /// (highway-env's `simplify()` idea): the scene a short lookahead needs, at a fraction of
    /// the full road's cost.
    pub fn local_scene(&self, radius: f64) -> HighwayEnv {
        let x = self.vehicles[0].x;
        let mut env = self.clone();
        env.vehicles = self
            .vehicles
            .iter()
            .enumerate()
            .filter(|(i, v)| *i == 0 || (v.x - x).abs() <= radius)
            .map(|(_, v)| v.clone())
            .collect();
        env
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The ego alone at `speed` (target `target`) in `lane` of the default 4-lane road.
    fn ego_at(lane: usize, speed: f64, target: f64) -> HighwayEnv {
        let cfg = EnvConfig::default();
        let mut ego = Vehicle::new(
            4,
            100.0,
            4.0 * lane as f64,
            0.0,
            speed,
            Driver::Mdp { speed_index: 0 },
        );
        ego.target_speed = target;
        HighwayEnv::from_state(&cfg, vec![ego]).unwrap()
    }

    #[test]
    fn actions_without_effect_are_idle_at_the_speed_and_lane_limits() {
        let idx = |env: &HighwayEnv, m| env.action_index(m).unwrap();
        let env = ego_at(1, 25.0, 25.0);
        let idle = idx(&env, Meta::Idle);
        for m in [Meta::LaneLeft, Meta::LaneRight, Meta::Faster, Meta::Slower] {
            assert_eq!(
                env.effective_action(idx(&env, m)),
                idx(&env, m),
                "{m:?} mid-road"
            );
        }
        assert_eq!(env.effective_action(idle), idle);
        let no_effect = |env: &HighwayEnv, m| env.effective_action(idx(env, m)) == idle;
        // top target speed: FASTER does nothing; lowest: SLOWER does nothing
        let top = ego_at(1, 30.0, 30.0);
        assert!(no_effect(&top, Meta::Faster) && !no_effect(&top, Meta::Slower));
        assert!(no_effect(&ego_at(1, 20.0, 20.0), Meta::Slower));
        // FASTER while still speeding up towards the next target: already its target
        assert!(no_effect(&ego_at(1, 21.0, 25.0), Meta::Faster));
        // the road's edges: lane 0 has no left, lane 3 no right
        let left_edge = ego_at(0, 25.0, 25.0);
        assert!(no_effect(&left_edge, Meta::LaneLeft) && !no_effect(&left_edge, Meta::LaneRight));
        assert!(no_effect(&ego_at(3, 25.0, 25.0), Meta::LaneRight));
    }

    #[test]
    fn the_local_scene_keeps_the_ego_and_its_neighbours_only() {
        let mut env = HighwayEnv::new(&EnvConfig::default()).unwrap();
        env.reset(3);
        let x = env.vehicles()[0].x;
        let local = env.local_scene(100.0);
        assert!(local.vehicles()[0].is_ego());
        assert!(local.vehicles().len() < env.vehicles().len());
        assert!(local.vehicles().iter().all(|v| (v.x - x).abs() <= 100.0));
        let near = env
            .vehicles()
            .iter()
            .filter(|v| (v.x - x).abs() <= 100.0)
            .count();
        assert_eq!(local.vehicles().len(), near);
    }
}
