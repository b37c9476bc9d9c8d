//! The highway: `lanes_count` straight lanes from (0, 4k) to (10000, 4k) (highway-env's `StraightLane`s of `HighwayEnv._create_road`), and
//! the neighbour search of section 8 made fast by per-lane sorted indices.
//!
//! For these lanes `local_coordinates(p)` is exactly `(s, r) = (x, y - 4k)`.

use super::num::{py_max, wrap_to_pi};
use super::vehicle::Vehicle;
use super::x_order::XOrder;

/// Lane width, m.
pub const LANE_WIDTH: f64 = 4.0;
/// Lane length, m.
pub const LANE_LENGTH: f64 = 10000.0;
/// Lane speed limit, m/s.
pub const SPEED_LIMIT: f64 = 30.0;
/// `VEHICLE_LENGTH` used by the lane geometry tests.
const VEHICLE_LENGTH: f64 = 5.0;

/// Lateral offset of `y` from lane `k`'s centre line.
pub fn lateral(y: f64, k: usize) -> f64 {
    y - LANE_WIDTH * k as f64
}

/// `lane.on_lane(p, margin)`.
pub fn on_lane(x: f64, y: f64, k: usize, margin: f64) -> bool {
    lateral(y, k).abs() <= LANE_WIDTH / 2.0 + margin
        && (-VEHICLE_LENGTH..LANE_LENGTH + VEHICLE_LENGTH).contains(&x)
}

/// `lane.is_reachable_from(p)`.
pub fn is_reachable_from(x: f64, y: f64, k: usize) -> bool {
    lateral(y, k).abs() <= 2.0 * LANE_WIDTH && (0.0..LANE_LENGTH + VEHICLE_LENGTH).contains(&x)
}

/// `get_closest_lane_index(position, heading)`: the first lane of least
/// `|r| + max(s - L, 0) + max(-s, 0) + |wrap_to_pi(heading)|`, summed left to right.
pub fn closest_lane(lanes: usize, x: f64, y: f64, heading: f64) -> usize {
    let angle = wrap_to_pi(heading).abs();
    let mut best = 0;
    let mut best_cost = f64::INFINITY;
    for k in 0..lanes {
        let cost =
            lateral(y, k).abs() + py_max(x - LANE_LENGTH, 0.0) + py_max(0.0 - x, 0.0) + angle;
        if cost < best_cost {
            best_cost = cost;
            best = k;
        }
    }
    best
}

/// `side_lanes(k)`: `k-1` then `k+1`, where they exist.
pub fn side_lanes(lanes: usize, k: usize) -> impl Iterator<Item = usize> {
    let left = k.checked_sub(1);
    let right = (k + 1 < lanes).then_some(k + 1);
    left.into_iter().chain(right)
}

/// For each lane, the vehicles that `neighbour_vehicles` would consider on it (`on_lane` with
/// margin 1), sorted by (x, list index). Positions do not change during `road.act()`, so one
/// index per substep answers every query of that pass.
#[derive(Clone, Debug, Default)]
pub struct LaneIndex {
    lanes: Vec<Vec<(f64, usize)>>,
    order: XOrder,
}

impl LaneIndex {
    pub fn rebuild(&mut self, lanes: usize, vehicles: &[Vehicle]) {
        self.lanes.resize_with(lanes, Vec::new);
        self.lanes.iter_mut().for_each(Vec::clear);
        // In (x, index) order, so every lane's list comes out sorted.
        for &i in self.order.sort(vehicles) {
            let v = &vehicles[i];
            for (k, list) in self.lanes.iter_mut().enumerate() {
                if on_lane(v.x, v.y, k, 1.0) {
                    list.push((v.x, i));
                }
            }
        }
    }

    /// `road.neighbour_vehicles(vehicles[me], lane)`: (front, rear). Front is the least
    /// `x >= s` (ties: the later vehicle in the list), rear the greatest `x < s` (ties: the
    /// earlier one), exactly as highway-env's linear scan decides.
    pub fn neighbours(
        &self,
        vehicles: &[Vehicle],
        me: usize,
        lane: usize,
    ) -> (Option<usize>, Option<usize>) {
        let s = vehicles[me].x;
        let list = &self.lanes[lane];
        let p = list.partition_point(|&(x, _)| x < s);
        let mut front: Option<(f64, usize)> = None;
        for &(x, i) in &list[p..] {
            if i == me {
                continue;
            }
            match front {
                Some((fx, _)) if x != fx => break,
                _ => front = Some((x, i)),
            }
        }
        let mut rear: Option<(f64, usize)> = None;
        for &(x, i) in list[..p].iter().rev() {
            match rear {
                Some((rx, _)) if x != rx => break,
                _ => rear = Some((x, i)),
            }
        }
        (front.map(|f| f.1), rear.map(|r| r.1))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// highway-env's linear scan, written out, as the reference for the index.
    fn scan(vehicles: &[Vehicle], me: usize, lane: usize) -> (Option<usize>, Option<usize>) {
        let s = vehicles[me].x;
        let mut f: Option<(f64, usize)> = None;
        let mut r: Option<(f64, usize)> = None;
        for (i, v) in vehicles.iter().enumerate() {
            if i == me || !on_lane(v.x, v.y, lane, 1.0) {
                continue;
            }
            if s <= v.x && f.is_none_or(|(fx, _)| v.x <= fx) {
                f = Some((v.x, i));
            }
            if v.x < s && r.is_none_or(|(rx, _)| v.x > rx) {
                r = Some((v.x, i));
            }
        }
        (f.map(|f| f.1), r.map(|r| r.1))
    }

    #[test]
    fn index_agrees_with_the_linear_scan_including_ties() {
        // Coarse positions so that many share an x, some straddle two lanes.
        let mut vs = Vec::new();
        let mut h = 12345u64;
        for _ in 0..60 {
            h = h
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let x = ((h >> 33) % 12) as f64 * 5.0 - 5.0;
            let y = ((h >> 45) % 17) as f64 * 0.75 - 1.0;
            vs.push(Vehicle::test_at(x, y));
        }
        let mut idx = LaneIndex::default();
        idx.rebuild(4, &vs);
        let agree = |idx: &LaneIndex, vs: &[Vehicle]| {
            for me in 0..vs.len() {
                for lane in 0..4 {
                    assert_eq!(
                        idx.neighbours(vs, me, lane),
                        scan(vs, me, lane),
                        "me {me} lane {lane}"
                    );
                }
            }
        };
        agree(&idx, &vs);
        // Rebuilt from the last order after the vehicles moved: far, so most of it is wrong.
        for (k, v) in vs.iter_mut().enumerate() {
            v.x = 60.0 - v.x + (k % 3) as f64 * 5.0;
        }
        idx.rebuild(4, &vs);
        agree(&idx, &vs);
        // And after a vehicle is dropped (a shorter list: the order starts again).
        vs.pop();
        idx.rebuild(4, &vs);
        agree(&idx, &vs);
    }

    #[test]
    fn lane_geometry() {
        assert_eq!(closest_lane(4, 10.0, 5.9, 0.0), 1);
        assert_eq!(
            closest_lane(4, 10.0, 6.0, 0.0),
            1,
            "a tie goes to the lower id"
        );
        assert_eq!(closest_lane(4, 10.0, 6.1, 0.0), 2);
        assert_eq!(closest_lane(4, 10.0, -30.0, 0.0), 0);
        assert!(on_lane(0.0, 3.0, 1, 1.0) && !on_lane(0.0, 0.9, 1, 1.0));
        assert!(!on_lane(-5.1, 0.0, 0, 0.0));
        assert!(is_reachable_from(1.0, 8.0, 0) && !is_reachable_from(-1.0, 0.0, 0));
        assert_eq!(side_lanes(4, 0).collect::<Vec<_>>(), [1]);
        assert_eq!(side_lanes(4, 2).collect::<Vec<_>>(), [1, 3]);
        assert_eq!(side_lanes(1, 0).count(), 0);
    }
}
