//! The `Kinematics` observation (highway-env's `KinematicObservation.observe`): the ego row in absolute values, then the
//! nearest vehicles ahead (and up to 10 m behind) relative to it, normalised, as float32.

use super::config::ObservationConfig;
use super::num::{clip, lmap, norm2};
use super::road::LANE_WIDTH;
use super::vehicle::{MAX_SPEED, Vehicle};

/// `PERCEPTION_DISTANCE` = 5 · MAX_SPEED, m.
const PERCEPTION_DISTANCE: f64 = 5.0 * MAX_SPEED;

/// The observation's normalisation ranges, resolved once per reset.
#[derive(Clone, Debug)]
pub struct Observer {
    cfg: ObservationConfig,
    /// Per feature column: its range, if it has one.
    ranges: Vec<Option<[f64; 2]>>,
}

impl Observer {
    pub fn new(cfg: &ObservationConfig, lanes: usize) -> Self {
        let default_range = |f: &str| -> Option<[f64; 2]> {
            let y = LANE_WIDTH * lanes as f64;
            match f {
                "x" => Some([-5.0 * MAX_SPEED, 5.0 * MAX_SPEED]),
                "y" => Some([-y, y]),
                "vx" | "vy" => Some([-2.0 * MAX_SPEED, 2.0 * MAX_SPEED]),
                _ => None,
            }
        };
        let ranges = cfg
            .features
            .iter()
            .map(|f| match &cfg.features_range {
                Some(r) => r.get(f).copied(),
                None => default_range(f),
            })
            .collect();
        Self {
            cfg: cfg.clone(),
            ranges,
        }
    }

    /// The feature columns, in order.
    pub fn features(&self) -> &[String] {
        &self.cfg.features
    }

    /// The constant-velocity guess of the observation `dt` seconds on: every present row's x
    /// and y move by its vx and vy (relative rows by the relative velocity), in the
    /// observation's own units and clipping. `None` when the observation has no x / vx pair.
    pub fn constant_velocity(&self, obs: &[f32], dt: f64) -> Option<Vec<f32>> {
        let col = |f: &str| self.cfg.features.iter().position(|g| g == f);
        let pairs: Vec<(usize, usize)> = [("x", "vx"), ("y", "vy")]
            .iter()
            .filter_map(|(p, v)| Some((col(p)?, col(v)?)))
            .collect();
        if pairs.is_empty() || !pairs.iter().any(|&(p, _)| Some(p) == col("x")) {
            return None;
        }
        // Normalised values: a velocity's unit over a position's unit.
        let scale = |p: usize, v: usize| match (self.cfg.normalize, self.ranges[p], self.ranges[v])
        {
            (true, Some(rp), Some(rv)) => Some((rv[1] - rv[0]) / (rp[1] - rp[0])),
            (true, _, _) => None,
            (false, _, _) => Some(1.0),
        };
        let scales: Vec<(usize, usize, f64)> = pairs
            .iter()
            .map(|&(p, v)| Some((p, v, scale(p, v)?)))
            .collect::<Option<_>>()?;
        let n_f = self.cfg.features.len();
        let presence = col("presence");
        let mut out = obs.to_vec();
        for row in out.chunks_mut(n_f) {
            if presence.is_some_and(|c| row[c] == 0.0) {
                continue;
            }
            for &(p, v, s) in &scales {
                let mut moved = row[p] as f64 + row[v] as f64 * s * dt;
                if self.cfg.normalize && self.cfg.clip {
                    moved = clip(moved, -1.0, 1.0);
                }
                row[p] = moved as f32;
            }
        }
        Some(out)
    }

    /// Rows x features, row-major.
    pub fn shape(&self) -> [usize; 2] {
        [self.cfg.vehicles_count, self.cfg.features.len()]
    }

    /// `observe()` for the ego `vehicles[ego]`, written into `out` (rows x features).
    pub fn observe(&self, vehicles: &[Vehicle], ego: usize, out: &mut Vec<f32>) {
        let e = &vehicles[ego];
        out.clear();
        self.push_row(e, None, out);
        for (_, i) in self.others(vehicles, ego) {
            self.push_row(&vehicles[i], (!self.cfg.absolute).then_some(e), out);
        }
        out.resize(self.cfg.vehicles_count * self.cfg.features.len(), 0.0);
    }

    /// The list indices of the vehicles the observation's rows show, the ego's first (fewer
    /// than the rows where fewer are seen).
    pub fn observed(&self, vehicles: &[Vehicle], ego: usize) -> Vec<usize> {
        std::iter::once(ego)
            .chain(self.others(vehicles, ego).into_iter().map(|(_, i)| i))
            .collect()
    }

    /// The other rows' vehicles (|dx|, list index): the nearest by |dx| within the perception
    /// distance.
    fn others(&self, vehicles: &[Vehicle], ego: usize) -> Vec<(f64, usize)> {
        let e = &vehicles[ego];
        let mut others: Vec<(f64, usize)> = vehicles
            .iter()
            .enumerate()
            .filter(|&(i, v)| {
                i != ego
                    && norm2([v.x - e.x, v.y - e.y]) < PERCEPTION_DISTANCE
                    && (self.cfg.see_behind || -2.0 * super::vehicle::LENGTH < v.x - e.x)
            })
            .map(|(i, v)| ((v.x - e.x).abs(), i))
            .collect();
        // A stable sort by |Δx| (list order on ties).
        others.sort_by(|a, b| a.0.partial_cmp(&b.0).expect("finite x"));
        others.truncate(self.cfg.vehicles_count - 1);
        others
    }

    /// Feature `name` of an observation row back in world units (m, m/s, rad): the inverse of
    /// the normalisation. A clipped value stays at its range's end (the ego's absolute x is
    /// clipped beyond 5 MAX_SPEED = 200 m). None where the observation lacks the feature.
    pub fn unmap(&self, row: &[f32], name: &str) -> Option<f64> {
        let k = self.cfg.features.iter().position(|f| f == name)?;
        let value = f64::from(*row.get(k)?);
        Some(match (self.cfg.normalize, self.ranges[k]) {
            (true, Some(r)) => lmap(value, [-1.0, 1.0], r),
            _ => value,
        })
    }

    fn push_row(&self, v: &Vehicle, origin: Option<&Vehicle>, out: &mut Vec<f32>) {
        let [vx, vy] = v.velocity();
        let origin_vals = origin.map(|o| {
            let [ovx, ovy] = o.velocity();
            [o.x, o.y, ovx, ovy]
        });
        for (f, range) in self.cfg.features.iter().zip(&self.ranges) {
            let rel = |k: usize, val: f64| origin_vals.map_or(val, |o| val - o[k]);
            let mut value = match f.as_str() {
                "presence" => 1.0,
                "x" => rel(0, v.x),
                "y" => rel(1, v.y),
                "vx" => rel(2, vx),
                "vy" => rel(3, vy),
                "heading" => v.heading,
                "cos_h" => v.heading.cos(),
                "sin_h" => v.heading.sin(),
                other => unreachable!("feature {other} passed validation"),
            };
            if let (true, Some(r)) = (self.cfg.normalize, range) {
                value = lmap(value, *r, [-1.0, 1.0]);
                if self.cfg.clip {
                    value = clip(value, -1.0, 1.0);
                }
            }
            out.push(value as f32);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ego_row_is_absolute_others_relative_sorted_and_padded() {
        let cfg = ObservationConfig::default();
        let obs = Observer::new(&cfg, 4);
        let mut vs = vec![Vehicle::test_at(100.0, 4.0)];
        vs.push(Vehicle::test_at(150.0, 8.0)); // 50 ahead
        vs.push(Vehicle::test_at(95.0, 0.0)); // 5 behind: seen (> -10)
        vs.push(Vehicle::test_at(85.0, 0.0)); // 15 behind: not seen
        vs.push(Vehicle::test_at(400.0, 0.0)); // beyond 200 m
        let mut out = Vec::new();
        obs.observe(&vs, 0, &mut out);
        assert_eq!(out.len(), 25);
        assert_eq!(out[..5], [1.0, 0.5, 0.25, 0.25, 0.0]);
        // Nearest first: the one 5 m behind, then the one 50 m ahead.
        assert_eq!(out[5..10], [1.0, -0.025, -0.25, 0.0, 0.0]);
        assert_eq!(out[10..15], [1.0, 0.25, 0.25, 0.0, 0.0]);
        assert!(out[15..].iter().all(|&v| v == 0.0), "padding rows are zero");
        assert_eq!(
            obs.observed(&vs, 0),
            [0, 2, 1],
            "the rows' vehicles, ego first"
        );
        // Back to world units: the ego at (100, 4) doing 20 m/s; the first other 5 m behind.
        assert_eq!(obs.unmap(&out[..5], "x"), Some(100.0));
        assert_eq!(obs.unmap(&out[..5], "y"), Some(4.0));
        assert_eq!(obs.unmap(&out[..5], "vx"), Some(20.0));
        let behind = obs.unmap(&out[5..10], "x").unwrap();
        assert!((behind + 5.0).abs() < 1e-5, "{behind}");
        assert_eq!(obs.unmap(&out[..5], "heading"), None);
    }

    #[test]
    fn constant_velocity_matches_moving_every_vehicle_by_its_speed() {
        let cfg = ObservationConfig::default();
        let obs = Observer::new(&cfg, 4);
        let mut vs = vec![Vehicle::test_at(100.0, 4.0)];
        vs.push(Vehicle::test_at(150.0, 8.0));
        vs.push(Vehicle::test_at(120.0, 0.0));
        vs[1].speed = 25.0;
        vs[2].speed = 15.0;
        let mut now = Vec::new();
        obs.observe(&vs, 0, &mut now);
        for v in &mut vs {
            v.x += v.speed * 1.5; // heading 0: vx = speed
        }
        let mut later = Vec::new();
        obs.observe(&vs, 0, &mut later);
        let guess = obs.constant_velocity(&now, 1.5).unwrap();
        for (i, (g, l)) in guess.iter().zip(&later).enumerate() {
            assert!((g - l).abs() < 1e-6, "index {i}: {g} vs {l}");
        }
        assert_ne!(now, later, "the test moves something");
        // Without positions there is nothing to extrapolate.
        let no_x = ObservationConfig {
            features: vec!["presence".into(), "vx".into()],
            ..ObservationConfig::default()
        };
        assert!(
            Observer::new(&no_x, 4)
                .constant_velocity(&[1.0, 0.2], 1.0)
                .is_none()
        );
    }
}
