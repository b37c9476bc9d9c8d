//! highway-v0's reward (`HighwayEnv._rewards` and `_reward`): the four parts, their weighted sum, normalisation.

use super::config::EnvConfig;
use super::num::{clip, lmap};
use super::road::on_lane;
use super::vehicle::Vehicle;

/// `_rewards`, in highway-env's dict order (the order of the sum).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct RewardParts {
    pub collision_reward: f64,
    /// Uses the ego's *target* lane.
    pub right_lane_reward: f64,
    pub high_speed_reward: f64,
    pub on_road_reward: f64,
}

/// Whether the ego is on its closest lane (`on_road`, margin 0).
pub fn on_road(ego: &Vehicle) -> bool {
    on_lane(ego.x, ego.y, ego.lane, 0.0)
}

pub fn parts(cfg: &EnvConfig, ego: &Vehicle) -> RewardParts {
    let forward_speed = ego.speed * ego.heading.cos();
    let scaled = lmap(forward_speed, cfg.reward_speed_range, [0.0, 1.0]);
    let denom = (cfg.lanes_count as f64 - 1.0).max(1.0);
    RewardParts {
        collision_reward: if ego.crashed { 1.0 } else { 0.0 },
        right_lane_reward: ego.target_lane as f64 / denom,
        high_speed_reward: clip(scaled, 0.0, 1.0),
        on_road_reward: if on_road(ego) { 1.0 } else { 0.0 },
    }
}

/// `_reward`: the weighted sum (on_road has no weight, so counts 0), mapped to [0, 1] when
/// `normalize_reward`, then multiplied by `on_road`.
pub fn total(cfg: &EnvConfig, p: &RewardParts) -> f64 {
    let mut r = 0.0 + cfg.collision_reward * p.collision_reward;
    r += cfg.right_lane_reward * p.right_lane_reward;
    r += cfg.high_speed_reward * p.high_speed_reward;
    r += 0.0 * p.on_road_reward;
    if cfg.normalize_reward {
        let hi = cfg.high_speed_reward + cfg.right_lane_reward;
        r = lmap(r, [cfg.collision_reward, hi], [0.0, 1.0]);
    }
    r * p.on_road_reward
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crash_caps_the_reward_at_one_third() {
        let cfg = EnvConfig::default();
        let mut ego = Vehicle::test_at(100.0, 12.0);
        ego.speed = 30.0;
        let p = parts(&cfg, &ego);
        assert_eq!(
            p,
            RewardParts {
                collision_reward: 0.0,
                right_lane_reward: 1.0,
                high_speed_reward: 1.0,
                on_road_reward: 1.0
            }
        );
        assert_eq!(total(&cfg, &p), 1.0);
        ego.crashed = true;
        assert_eq!(
            total(&cfg, &parts(&cfg, &ego)),
            (-1.0 + 0.1 + 0.4 + 1.0) / 1.5
        );
    }

    #[test]
    fn right_lane_uses_the_target_lane_and_off_road_zeroes() {
        let cfg = EnvConfig::default();
        let mut ego = Vehicle::test_at(100.0, 0.0);
        ego.target_lane = 3;
        assert_eq!(parts(&cfg, &ego).right_lane_reward, 1.0);
        ego.y = -2.5;
        assert_eq!(total(&cfg, &parts(&cfg, &ego)), 0.0);
    }
}
