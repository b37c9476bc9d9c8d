//! `IDMVehicle`: IDM longitudinal control and MOBIL lane changes (highway-env's `IDMVehicle.acceleration`, `mobil`).

use super::control::{MAX_STEERING_ANGLE, steering_control};
use super::num::{clip, dot2, not_zero, py_min};
use super::road::{LaneIndex, SPEED_LIMIT, is_reachable_from, side_lanes};
use super::vehicle::{Driver, LENGTH, Vehicle};

const ACC_MAX: f64 = 6.0;
const COMFORT_ACC_MAX: f64 = 3.0;
const COMFORT_ACC_MIN: f64 = -5.0;
const DISTANCE_WANTED: f64 = 5.0 + LENGTH;
const TIME_WANTED: f64 = 1.5;
const LANE_CHANGE_MIN_ACC_GAIN: f64 = 0.2;
const LANE_CHANGE_MAX_BRAKING_IMPOSED: f64 = 2.0;
const LANE_CHANGE_DELAY: f64 = 1.0;
/// The range `randomize_behavior` draws DELTA from.
pub const DELTA_RANGE: [f64; 2] = [3.5, 4.5];

/// `desired_gap(ego, front)`: no `max(0, ·)`, so it can be negative.
pub fn desired_gap(ego: &Vehicle, front: &Vehicle) -> f64 {
    let ab = -COMFORT_ACC_MAX * COMFORT_ACC_MIN;
    // ego.velocity and ego.direction share one cos/sin.
    let dir = ego.direction();
    let ve = [ego.speed * dir[0], ego.speed * dir[1]];
    let vf = front.velocity();
    let dv = dot2([ve[0] - vf[0], ve[1] - vf[1]], dir);
    DISTANCE_WANTED + ego.speed * TIME_WANTED + (ego.speed * dv) / (2.0 * ab.sqrt())
}

/// `acceleration(ego, front)` with the *caller's* exponent `delta`.
pub fn acceleration(delta: f64, ego: Option<&Vehicle>, front: Option<&Vehicle>) -> f64 {
    let Some(ego) = ego else { return 0.0 };
    behind(free_road(delta, ego), ego, front)
}

/// The free-road term of `acceleration`, `COMFORT_ACC_MAX (1 - (v / v0)^delta)`: the same for
/// every front vehicle, so a decision computes its `powf` once.
fn free_road(delta: f64, ego: &Vehicle) -> f64 {
    let v0 = clip(ego.target_speed, 0.0, SPEED_LIMIT);
    let ratio = if 0.0 > ego.speed { 0.0 } else { ego.speed } / not_zero(v0).abs();
    COMFORT_ACC_MAX * (1.0 - ratio.powf(delta))
}

/// `acceleration` from its free-road term `free` and the interaction with `front`.
fn behind(free: f64, ego: &Vehicle, front: Option<&Vehicle>) -> f64 {
    let mut a = free;
    if let Some(front) = front {
        let d = front.x - ego.x;
        let q = desired_gap(ego, front) / not_zero(d);
        a -= COMFORT_ACC_MAX * (q * q);
    }
    a
}

/// What `IDMVehicle.act()` decides for vehicle `i`; positions do not change meanwhile.
struct Decision {
    target_lane: usize,
    timer: f64,
    steering: f64,
    acceleration: f64,
}

/// `IDMVehicle.act()` for `vehicles[i]`, applied in place. Reads other vehicles' current
/// targets, so calls must go in list order.
pub fn idm_act(vehicles: &mut [Vehicle], i: usize, index: &LaneIndex, lanes: usize) {
    let Some(d) = decide(vehicles, i, index, lanes) else {
        return;
    };
    let v = &mut vehicles[i];
    v.target_lane = d.target_lane;
    v.steering = d.steering;
    v.acceleration = d.acceleration;
    if let Driver::Idm { timer, .. } = &mut v.driver {
        *timer = d.timer;
    }
}

fn decide(vs: &[Vehicle], i: usize, index: &LaneIndex, lanes: usize) -> Option<Decision> {
    let me = &vs[i];
    let Driver::Idm {
        timer,
        delta,
        enable_lane_change,
    } = me.driver
    else {
        return None;
    };
    if me.crashed {
        return None;
    }
    let mut d = Decision {
        target_lane: me.target_lane,
        timer,
        steering: 0.0,
        acceleration: 0.0,
    };
    let free = free_road(delta, me);
    if enable_lane_change {
        change_lane_policy(vs, i, delta, free, index, lanes, &mut d);
    }
    d.steering = clip(
        steering_control(me, d.target_lane),
        -MAX_STEERING_ANGLE,
        MAX_STEERING_ANGLE,
    );
    let (front, _) = index.neighbours(vs, i, me.lane);
    let mut acc = behind(free, me, front.map(|f| &vs[f]));
    if me.lane != d.target_lane {
        let (front, _) = index.neighbours(vs, i, d.target_lane);
        acc = py_min(acc, behind(free, me, front.map(|f| &vs[f])));
    }
    d.acceleration = clip(acc, -ACC_MAX, ACC_MAX);
    Some(d)
}

/// `change_lane_policy()`: abort a lane change someone else is also making (every call), or
/// once the timer exceeds the delay (strictly), consider both sides; the right one wins ties.
fn change_lane_policy(
    vs: &[Vehicle],
    i: usize,
    delta: f64,
    free: f64,
    index: &LaneIndex,
    lanes: usize,
    d: &mut Decision,
) {
    let me = &vs[i];
    if me.lane != d.target_lane {
        for (j, v) in vs.iter().enumerate() {
            if j != i && v.lane != d.target_lane && v.target_lane == d.target_lane {
                let dist = v.x - me.x;
                if 0.0 < dist && dist < desired_gap(me, v) {
                    d.target_lane = me.lane;
                    break;
                }
            }
        }
        return;
    }
    // `do_every`: strictly more than the delay (and not NaN).
    if LANE_CHANGE_DELAY.partial_cmp(&d.timer) != Some(std::cmp::Ordering::Less) {
        return;
    }
    d.timer = 0.0;
    for lane in side_lanes(lanes, me.lane) {
        if !is_reachable_from(me.x, me.y, lane) || me.speed.abs() < 1.0 {
            continue;
        }
        if mobil(vs, i, delta, free, index, lane) {
            d.target_lane = lane;
        }
    }
}

/// `mobil(lane)` with politeness 0: safe for the new follower and a gain of at least 0.2 m/s²
/// for oneself. (The followers' own gains are multiplied by the politeness 0 and cannot change
/// the outcome, so they are not evaluated.)
/// `free` is `free_road(delta, vs[i])`.
fn mobil(vs: &[Vehicle], i: usize, delta: f64, free: f64, index: &LaneIndex, lane: usize) -> bool {
    let me = &vs[i];
    let at = |k: Option<usize>| k.map(|k| &vs[k]);
    let (new_pre, new_fol) = index.neighbours(vs, i, lane);
    let new_fol_pred_a = acceleration(delta, at(new_fol), Some(me));
    if new_fol_pred_a < -LANE_CHANGE_MAX_BRAKING_IMPOSED {
        return false;
    }
    let (old_pre, _) = index.neighbours(vs, i, me.lane);
    let self_pred_a = behind(free, me, at(new_pre));
    let self_a = behind(free, me, at(old_pre));
    let jerk = self_pred_a - self_a;
    jerk >= LANE_CHANGE_MIN_ACC_GAIN
}

#[cfg(test)]
mod tests {
    use super::*;

    fn idm(x: f64, y: f64, speed: f64) -> Vehicle {
        let mut v = Vehicle::test_at(x, y);
        v.speed = speed;
        v.target_speed = speed;
        v
    }

    #[test]
    fn free_road_acceleration_and_gap() {
        let v = idm(0.0, 0.0, 15.0);
        let mut v0 = v.clone();
        v0.target_speed = 30.0;
        assert_eq!(
            acceleration(4.0, Some(&v0), None),
            3.0 * (1.0 - 0.5f64.powf(4.0))
        );
        assert_eq!(acceleration(4.0, None, Some(&v)), 0.0);
        // Same speeds: dv = 0, gap = 10 + 1.5 v.
        let f = idm(50.0, 0.0, 15.0);
        assert_eq!(desired_gap(&v, &f), 10.0 + 15.0 * 1.5);
        // Front much faster: the gap goes negative (no max(0, ·)) and is squared anyway.
        let fast = idm(50.0, 0.0, 200.0);
        assert!(desired_gap(&v, &fast) < 0.0);
    }

    /// The timer after one `act` of a lone vehicle whose timer was `t`.
    fn timer_after_act(t: f64) -> f64 {
        let mut vs = vec![idm(100.0, 4.0, 20.0)];
        vs[0].driver = Driver::Idm {
            timer: t,
            delta: 4.0,
            enable_lane_change: true,
        };
        let mut index = LaneIndex::default();
        index.rebuild(4, &vs);
        idm_act(&mut vs, 0, &index, 4);
        match vs[0].driver {
            Driver::Idm { timer, .. } => timer,
            _ => unreachable!(),
        }
    }

    #[test]
    fn timer_is_strict_and_reset_only_when_checked() {
        assert_eq!(timer_after_act(1.0), 1.0, "1.0 is not more than the delay");
        assert_eq!(timer_after_act(1.0000001), 0.0);
        assert_eq!(timer_after_act(0.3), 0.3);
    }

    #[test]
    fn right_lane_wins_when_both_sides_pass() {
        // Slow leader ahead on lane 1, both side lanes empty: both pass MOBIL, lane 2 wins.
        let mut vs = vec![idm(100.0, 4.0, 25.0), idm(115.0, 4.0, 5.0)];
        vs[0].driver = Driver::Idm {
            timer: 1.5,
            delta: 4.0,
            enable_lane_change: true,
        };
        let mut index = LaneIndex::default();
        index.rebuild(4, &vs);
        for lane in [0, 2] {
            assert!(
                mobil(&vs, 0, 4.0, free_road(4.0, &vs[0]), &index, lane),
                "lane {lane} passes on its own"
            );
        }
        idm_act(&mut vs, 0, &index, 4);
        assert_eq!(vs[0].target_lane, 2);
    }

    #[test]
    fn crashed_idm_keeps_its_action() {
        let mut vs = vec![idm(100.0, 4.0, 25.0)];
        vs[0].crashed = true;
        vs[0].acceleration = 1.25;
        let mut index = LaneIndex::default();
        index.rebuild(4, &vs);
        idm_act(&mut vs, 0, &index, 4);
        assert_eq!(vs[0].acceleration, 1.25);
    }

    #[test]
    fn lane_change_is_aborted_for_a_vehicle_ahead_aiming_at_the_same_lane() {
        // Vehicle 1 is still closest to lane 1 but already heading for lane 2, 10 m ahead.
        let mut vs = vec![idm(100.0, 4.0, 25.0), idm(110.0, 5.9, 20.0)];
        vs[0].target_lane = 2;
        vs[1].target_lane = 2;
        let mut index = LaneIndex::default();
        index.rebuild(4, &vs);
        idm_act(&mut vs, 0, &index, 4);
        assert_eq!(vs[0].target_lane, 1);
    }
}
