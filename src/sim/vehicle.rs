//! A vehicle's state and the kinematic bicycle model (highway-env's `Vehicle.step`).

use super::num::{atan, sin_cos, tan};
use super::road::closest_lane;

/// Vehicle length, m.
pub const LENGTH: f64 = 5.0;
/// Vehicle width, m.
pub const WIDTH: f64 = 2.0;
pub const MAX_SPEED: f64 = 40.0;
pub const MIN_SPEED: f64 = -40.0;

/// What drives the vehicle.
#[derive(Clone, Debug, PartialEq)]
pub enum Driver {
    /// The ego: an `MDPVehicle` following meta-actions.
    Mdp { speed_index: usize },
    /// Traffic: an `IDMVehicle` (IDM + MOBIL) with its own lane-change timer and exponent.
    Idm {
        timer: f64,
        delta: f64,
        enable_lane_change: bool,
    },
}

/// One vehicle (every one of them is a `ControlledVehicle` in highway-env).
#[derive(Clone, Debug, PartialEq)]
pub struct Vehicle {
    pub x: f64,
    pub y: f64,
    /// Radians, never wrapped.
    pub heading: f64,
    /// m/s, not clipped at zero.
    pub speed: f64,
    /// The closest lane, recomputed after every step.
    pub lane: usize,
    pub target_lane: usize,
    pub target_speed: f64,
    /// The stored action `{steering, acceleration}`; persists between calls to `act`.
    pub steering: f64,
    pub acceleration: f64,
    pub crashed: bool,
    /// A collision displacement to apply at the next step.
    pub impact: Option<[f64; 2]>,
    pub check_collisions: bool,
    pub driver: Driver,
}

impl Vehicle {
    /// A freshly constructed vehicle at rest on its closest lane, heading `heading`.
    pub fn new(lanes: usize, x: f64, y: f64, heading: f64, speed: f64, driver: Driver) -> Self {
        let lane = closest_lane(lanes, x, y, heading);
        Self {
            x,
            y,
            heading,
            speed,
            lane,
            target_lane: lane,
            target_speed: speed,
            steering: 0.0,
            acceleration: 0.0,
            crashed: false,
            impact: None,
            check_collisions: true,
            driver,
        }
    }

    pub fn is_ego(&self) -> bool {
        matches!(self.driver, Driver::Mdp { .. })
    }

    /// `direction`: (cos h, sin h).
    pub fn direction(&self) -> [f64; 2] {
        let (s, c) = sin_cos(self.heading);
        [c, s]
    }

    /// `velocity` = speed · direction (without the slip angle).
    pub fn velocity(&self) -> [f64; 2] {
        let [c, s] = self.direction();
        [self.speed * c, self.speed * s]
    }

    /// `Vehicle.step(dt)` (with the IDM timer first), then the closest-lane update.
    pub fn step(&mut self, dt: f64, lanes: usize) {
        if let Driver::Idm { timer, .. } = &mut self.driver {
            *timer += dt;
        }
        self.clip_actions();
        let beta = atan(0.5 * tan(self.steering));
        let (sin_hb, cos_hb) = sin_cos(self.heading + beta);
        let vx = self.speed * cos_hb;
        let vy = self.speed * sin_hb;
        self.x += vx * dt;
        self.y += vy * dt;
        if let Some([ix, iy]) = self.impact.take() {
            self.x += ix;
            self.y += iy;
            self.crashed = true;
        }
        self.heading += ((self.speed * sin_cos(beta).0) / (LENGTH / 2.0)) * dt;
        self.speed += self.acceleration * dt;
        self.lane = closest_lane(lanes, self.x, self.y, self.heading);
    }

    /// `clip_actions`: a crashed vehicle brakes to a halt; speed stays within ±40 m/s.
    fn clip_actions(&mut self) {
        if self.crashed {
            self.steering = 0.0;
            self.acceleration = -self.speed; // -1.0 · speed, exactly
        }
        if self.speed > MAX_SPEED {
            self.acceleration =
                super::num::py_min(self.acceleration, 1.0 * (MAX_SPEED - self.speed));
        } else if self.speed < MIN_SPEED {
            self.acceleration =
                super::num::py_max(self.acceleration, 1.0 * (MIN_SPEED - self.speed));
        }
    }

    /// The rectangle's corners (rear-right, rear-left, front-left, front-right as in
    /// highway-env) with the first repeated: `rotation @ corners + position`, each component
    /// a BLAS-style fused product.
    pub fn polygon(&self) -> [[f64; 2]; 5] {
        let (s, c) = sin_cos(self.heading);
        let (l, w) = (LENGTH / 2.0, WIDTH / 2.0);
        let corners = [[-l, -w], [-l, w], [l, w], [l, -w]];
        let mut out = [[0.0; 2]; 5];
        for (o, p) in out.iter_mut().zip(corners) {
            let rx = (-s).mul_add(p[1], c * p[0]);
            let ry = c.mul_add(p[1], s * p[0]);
            *o = [rx + self.x, ry + self.y];
        }
        out[4] = out[0];
        out
    }

    #[cfg(test)]
    pub fn test_at(x: f64, y: f64) -> Self {
        Self::new(
            4,
            x,
            y,
            0.0,
            20.0,
            Driver::Idm {
                timer: 0.0,
                delta: 4.0,
                enable_lane_change: true,
            },
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn impact_is_applied_and_marks_the_crash_at_the_next_step() {
        let mut v = Vehicle::test_at(100.0, 4.0);
        v.impact = Some([0.5, -0.25]);
        v.step(0.1, 4);
        assert!(v.crashed && v.impact.is_none());
        assert_eq!(v.x, 100.0 + 20.0 * 0.1 + 0.5);
        assert_eq!(v.y, 4.0 - 0.25);
    }

    #[test]
    fn crashed_vehicle_brakes_geometrically_and_keeps_its_action() {
        let mut v = Vehicle::test_at(100.0, 4.0);
        v.crashed = true;
        v.steering = 0.3;
        v.acceleration = 2.0;
        v.step(0.1, 4);
        assert_eq!((v.steering, v.acceleration), (0.0, -20.0));
        assert_eq!(v.speed, 20.0 + -20.0 * 0.1);
        assert_eq!(v.heading, 0.0);
    }

    #[test]
    fn explicit_euler_uses_the_old_speed() {
        let mut v = Vehicle::test_at(0.0, 0.0);
        v.steering = 0.2;
        v.acceleration = 1.0;
        v.step(0.5, 4);
        let beta = (0.5 * 0.2f64.tan()).atan();
        assert_eq!(v.x, 20.0 * beta.cos() * 0.5);
        assert_eq!(v.heading, ((20.0 * beta.sin()) / 2.5) * 0.5);
        assert_eq!(v.speed, 20.5);
    }

    #[test]
    fn speed_over_the_limit_is_pulled_back() {
        let mut v = Vehicle::test_at(0.0, 0.0);
        v.speed = 41.0;
        v.acceleration = 3.0;
        v.step(0.1, 4);
        assert_eq!(v.acceleration, -1.0);
    }
}
