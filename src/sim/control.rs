//! `ControlledVehicle` / `MDPVehicle` (the ego) and `DiscreteMetaAction`.

use super::num::{asin, atan, clip, not_zero, tan, wrap_to_pi};
use super::road::{is_reachable_from, lateral};
use super::vehicle::{Driver, LENGTH, Vehicle};
use std::f64::consts::PI;

const TAU_ACC: f64 = 0.6;
const TAU_HEADING: f64 = 0.2;
const TAU_LATERAL: f64 = 0.6;
pub const MAX_STEERING_ANGLE: f64 = PI / 3.0;

/// A meta-action of `DiscreteMetaAction`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Meta {
    LaneLeft,
    Idle,
    LaneRight,
    Faster,
    Slower,
}

impl Meta {
    pub fn name(self) -> &'static str {
        match self {
            Meta::LaneLeft => "LANE_LEFT",
            Meta::Idle => "IDLE",
            Meta::LaneRight => "LANE_RIGHT",
            Meta::Faster => "FASTER",
            Meta::Slower => "SLOWER",
        }
    }
}

/// The action list for the `longitudinal` / `lateral` options: index -> meta-action.
pub fn meta_actions(longitudinal: bool, lateral: bool) -> Vec<Meta> {
    use Meta::*;
    match (longitudinal, lateral) {
        (true, true) => vec![LaneLeft, Idle, LaneRight, Faster, Slower],
        (true, false) => vec![Slower, Idle, Faster],
        (false, true) => vec![LaneLeft, Idle, LaneRight],
        (false, false) => vec![Idle],
    }
}

/// `steering_control(target_lane)`: lateral position -> heading -> steering, clipped to ±π/3.
/// The lane heading is 0 everywhere, so the pursuit point does not matter.
pub fn steering_control(v: &Vehicle, target_lane: usize) -> f64 {
    let kp_lateral = 1.0 / TAU_LATERAL;
    let kp_heading = 1.0 / TAU_HEADING;
    let r = lateral(v.y, target_lane);
    let lateral_speed_command = (-kp_lateral) * r;
    let heading_command = asin(clip(lateral_speed_command / not_zero(v.speed), -1.0, 1.0));
    let heading_ref = 0.0 + clip(heading_command, -PI / 4.0, PI / 4.0);
    let heading_rate_command = kp_heading * wrap_to_pi(heading_ref - v.heading);
    let slip = asin(clip(
        ((LENGTH / 2.0) / not_zero(v.speed)) * heading_rate_command,
        -1.0,
        1.0,
    ));
    let steering = atan(2.0 * tan(slip));
    clip(steering, -MAX_STEERING_ANGLE, MAX_STEERING_ANGLE)
}

/// `speed_control(target_speed)`: proportional, not clipped.
pub fn speed_control(v: &Vehicle, target_speed: f64) -> f64 {
    (1.0 / TAU_ACC) * (target_speed - v.speed)
}

/// `speed_to_index`: the nearest of evenly spaced target speeds (ties to even), clipped.
pub fn speed_to_index(speed: f64, targets: &[f64]) -> usize {
    let n = targets.len();
    let x = (speed - targets[0]) / (targets[n - 1] - targets[0]);
    clip((x * (n - 1) as f64).round_ties_even(), 0.0, (n - 1) as f64) as usize
}

/// `MDPVehicle.act(action)` (`None` = recompute the controls only). FASTER / SLOWER start from
/// the current speed; lane changes from the target lane.
pub fn ego_act(v: &mut Vehicle, action: Option<Meta>, targets: &[f64], lanes: usize) {
    match action {
        Some(m @ (Meta::Faster | Meta::Slower)) => {
            let base = speed_to_index(v.speed, targets) as i64;
            let idx = if m == Meta::Faster {
                base + 1
            } else {
                base - 1
            };
            let idx = idx.clamp(0, targets.len() as i64 - 1) as usize;
            v.driver = Driver::Mdp { speed_index: idx };
            v.target_speed = targets[idx];
        }
        Some(m @ (Meta::LaneLeft | Meta::LaneRight)) => {
            let cand = if m == Meta::LaneRight {
                (v.target_lane + 1).min(lanes - 1)
            } else {
                v.target_lane.saturating_sub(1)
            };
            if is_reachable_from(v.x, v.y, cand) {
                v.target_lane = cand;
            }
        }
        Some(Meta::Idle) | None => {}
    }
    v.steering = steering_control(v, v.target_lane);
    v.acceleration = speed_control(v, v.target_speed);
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ego(y: f64, speed: f64) -> Vehicle {
        Vehicle::new(4, 100.0, y, 0.0, speed, Driver::Mdp { speed_index: 1 })
    }

    #[test]
    fn lane_change_steps_from_the_target_lane() {
        let mut v = ego(4.0, 25.0);
        ego_act(&mut v, Some(Meta::LaneLeft), &[20.0, 25.0, 30.0], 4);
        assert_eq!(v.target_lane, 0);
        let mut v = ego(4.0, 25.0);
        v.target_lane = 2;
        ego_act(&mut v, Some(Meta::LaneRight), &[20.0, 25.0, 30.0], 4);
        assert_eq!(v.target_lane, 3, "two lanes away from the current one");
        ego_act(&mut v, Some(Meta::LaneRight), &[20.0, 25.0, 30.0], 4);
        assert_eq!(v.target_lane, 3, "clipped at the last lane");
        assert!(v.steering > 0.0, "steers towards higher y");
    }

    #[test]
    fn faster_slower_requantise_the_current_speed() {
        let t = [20.0, 25.0, 30.0];
        let mut v = ego(4.0, 21.0);
        v.target_speed = 30.0;
        v.driver = Driver::Mdp { speed_index: 2 };
        ego_act(&mut v, Some(Meta::Faster), &t, 4);
        assert_eq!(
            (v.target_speed, v.driver.clone()),
            (25.0, Driver::Mdp { speed_index: 1 })
        );
        ego_act(&mut v, Some(Meta::Slower), &t, 4);
        assert_eq!(v.target_speed, 20.0);
        ego_act(&mut v, Some(Meta::Slower), &t, 4);
        assert_eq!(v.target_speed, 20.0, "clipped at the lowest");
        assert_eq!(speed_to_index(22.5, &t), 0, "half to even");
        assert_eq!(speed_to_index(27.5, &t), 2, "half to even");
    }

    #[test]
    fn steering_is_clipped_and_zero_on_the_centre_line() {
        let v = ego(4.0, 25.0);
        assert_eq!(steering_control(&v, 1), 0.0);
        let slow = ego(0.0, 0.5);
        assert_eq!(steering_control(&slow, 3), MAX_STEERING_ANGLE);
    }
}
