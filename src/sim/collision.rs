//! Collisions (highway-env's `Vehicle.handle_collisions` and `_is_colliding`): highway-env's N(N-1)/2 pair loop, reproduced with a sweep along
//! x that visits only the pairs that can pass the distance prefilter, in the same order.

use super::num::{dot2, norm2};
use super::vehicle::{LENGTH, Vehicle, WIDTH};
use super::x_order::XOrder;

/// Result of the separating-axis test.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Sat {
    pub intersecting: bool,
    pub will_intersect: bool,
    pub translation: Option<[f64; 2]>,
}

fn project(poly: &[[f64; 2]; 5], axis: [f64; 2]) -> (f64, f64) {
    let (mut lo, mut hi) = (f64::NAN, f64::NAN);
    for (k, p) in poly.iter().enumerate() {
        let d = dot2(*p, axis);
        if k == 0 || d < lo {
            lo = d;
        }
        if k == 0 || d > hi {
            hi = d;
        }
    }
    (lo, hi)
}

fn interval_distance(a0: f64, a1: f64, b0: f64, b1: f64) -> f64 {
    if a0 < b0 { b0 - a1 } else { a0 - b1 }
}

fn centre(poly: &[[f64; 2]; 5]) -> [f64; 2] {
    let sx = ((poly[0][0] + poly[1][0]) + poly[2][0]) + poly[3][0];
    let sy = ((poly[0][1] + poly[1][1]) + poly[2][1]) + poly[3][1];
    [sx / 4.0, sy / 4.0]
}

/// `are_polygons_intersecting(a, b, disp_a, disp_b)`, including its early `break` that leaves
/// only the current polygon's edge loop.
pub fn polygons_intersecting(
    a: &[[f64; 2]; 5],
    b: &[[f64; 2]; 5],
    disp_a: [f64; 2],
    disp_b: [f64; 2],
) -> Sat {
    let (mut intersecting, mut will) = (true, true);
    let mut min_distance = f64::INFINITY;
    let mut axis: Option<[f64; 2]> = None;
    let rel = [disp_a[0] - disp_b[0], disp_a[1] - disp_b[1]];
    for poly in [a, b] {
        for e in 0..4 {
            let (p1, p2) = (poly[e], poly[e + 1]);
            let n = [-p2[1] + p1[1], p2[0] - p1[0]];
            let len = norm2(n);
            let normal = [n[0] / len, n[1] / len];
            let (mut min_a, mut max_a) = project(a, normal);
            let (min_b, max_b) = project(b, normal);
            if interval_distance(min_a, max_a, min_b, max_b) > 0.0 {
                intersecting = false;
            }
            let vp = dot2(normal, rel);
            if vp < 0.0 {
                min_a += vp;
            } else {
                max_a += vp;
            }
            let dist = interval_distance(min_a, max_a, min_b, max_b);
            if dist > 0.0 {
                will = false;
            }
            if !intersecting && !will {
                break;
            }
            if dist.abs() < min_distance {
                min_distance = dist.abs();
                let (ca, cb) = (centre(a), centre(b));
                let d = [ca[0] - cb[0], ca[1] - cb[1]];
                axis = Some(if dot2(d, normal) > 0.0 {
                    normal
                } else {
                    [-normal[0], -normal[1]]
                });
            }
        }
    }
    let translation = if will {
        axis.map(|ax| [min_distance * ax[0], min_distance * ax[1]])
    } else {
        None
    };
    Sat {
        intersecting,
        will_intersect: will,
        translation,
    }
}

/// `vehicles[i].handle_collisions(vehicles[j], dt)` for `i < j`: prefilter on `i`'s speed,
/// then SAT; a pending impact is overwritten by any later pair.
fn handle_pair(vs: &mut [Vehicle], i: usize, j: usize, dt: f64) {
    let (a, b) = (&vs[i], &vs[j]);
    if !(a.check_collisions || b.check_collisions) {
        return;
    }
    let diagonal = (LENGTH * LENGTH + WIDTH * WIDTH).sqrt();
    let dist = norm2([b.x - a.x, b.y - a.y]);
    if dist > (diagonal + diagonal) / 2.0 + a.speed * dt {
        return;
    }
    let (va, vb) = (a.velocity(), b.velocity());
    let sat = polygons_intersecting(
        &a.polygon(),
        &b.polygon(),
        [va[0] * dt, va[1] * dt],
        [vb[0] * dt, vb[1] * dt],
    );
    if sat.will_intersect {
        let t = sat.translation.expect("will_intersect has a translation");
        vs[i].impact = Some([t[0] / 2.0, t[1] / 2.0]);
        vs[j].impact = Some([-t[0] / 2.0, -t[1] / 2.0]);
    }
    if sat.intersecting {
        vs[i].crashed = true;
        vs[j].crashed = true;
    }
}

/// Scratch space for the sweep, kept between substeps.
#[derive(Clone, Debug, Default)]
pub struct Sweep {
    order: XOrder,
    pairs: Vec<(usize, usize)>,
}

impl Sweep {
    /// Every pair highway-env's loop would test, in its order (i ascending, then j). A pair
    /// whose x gap exceeds the largest possible prefilter radius is provably filtered out
    /// (|dx| <= norm), so it is skipped; the margin absorbs rounding.
    pub fn handle_collisions(&mut self, vs: &mut [Vehicle], dt: f64) {
        let diagonal = (LENGTH * LENGTH + WIDTH * WIDTH).sqrt();
        let max_speed = vs.iter().map(|v| v.speed * dt).fold(0.0f64, f64::max);
        let reach = diagonal + max_speed + 1.0;
        let order = self.order.sort(vs);
        self.pairs.clear();
        for (k, &a) in order.iter().enumerate() {
            for &b in &order[k + 1..] {
                if vs[b].x - vs[a].x > reach {
                    break;
                }
                self.pairs.push((a.min(b), a.max(b)));
            }
        }
        self.pairs.sort_unstable();
        for &(i, j) in &self.pairs {
            handle_pair(vs, i, j, dt);
        }
    }
}

/// highway-env's loop as written (all pairs), the reference the sweep is tested against.
pub fn handle_collisions_all_pairs(vs: &mut [Vehicle], dt: f64) {
    for i in 0..vs.len() {
        for j in i + 1..vs.len() {
            handle_pair(vs, i, j, dt);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn overlapping_boxes_intersect_and_separate_along_the_short_axis() {
        let a = Vehicle::test_at(100.0, 0.0);
        let b = Vehicle::test_at(104.0, 0.5);
        let s = polygons_intersecting(&a.polygon(), &b.polygon(), [0.0; 2], [0.0; 2]);
        assert!(s.intersecting && s.will_intersect);
        let t = s.translation.unwrap();
        assert!(
            (t[0].abs() - 1.0).abs() < 1e-12 && t[1].abs() < 1e-12,
            "{t:?}"
        );
        assert!(t[0] < 0.0, "a is pushed away from b");
    }

    #[test]
    fn closing_boxes_will_intersect_but_do_not_yet() {
        let a = Vehicle::test_at(100.0, 0.0);
        let b = Vehicle::test_at(105.5, 0.0);
        let s = polygons_intersecting(&a.polygon(), &b.polygon(), [1.0, 0.0], [0.0; 2]);
        assert!(!s.intersecting && s.will_intersect);
        let far = polygons_intersecting(&a.polygon(), &b.polygon(), [0.2, 0.0], [0.0; 2]);
        assert!(!far.intersecting && !far.will_intersect && far.translation.is_none());
    }

    #[test]
    fn a_predicted_collision_is_an_impact_now_and_a_crash_one_substep_later() {
        let dt = 1.0 / 15.0;
        let mut vs = vec![Vehicle::test_at(100.0, 0.0), Vehicle::test_at(105.5, 0.0)];
        vs[0].speed = 30.0;
        vs[1].speed = 10.0;
        Sweep::default().handle_collisions(&mut vs, dt);
        assert!(vs.iter().all(|v| v.impact.is_some() && !v.crashed));
        let (ia, ib) = (vs[0].impact.unwrap(), vs[1].impact.unwrap());
        assert_eq!(ia, [-ib[0], -ib[1]], "split half and half");
        let x0 = vs[0].x;
        for v in &mut vs {
            v.step(dt, 4);
        }
        assert!(vs.iter().all(|v| v.crashed && v.impact.is_none()));
        assert_eq!(vs[0].x, x0 + 30.0 * dt + ia[0]);
    }

    #[test]
    fn sweep_matches_all_pairs_on_dense_traffic() {
        let mut h = 99u64;
        let mut vs: Vec<Vehicle> = (0..80)
            .map(|_| {
                h = h
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                let x = ((h >> 20) % 4000) as f64 * 0.1;
                let y = ((h >> 40) % 130) as f64 * 0.1;
                let mut v = Vehicle::test_at(x, y);
                v.heading = ((h >> 50) % 100) as f64 * 0.004 - 0.2;
                v.speed = ((h >> 8) % 400) as f64 * 0.1;
                v.check_collisions = !(h >> 60).is_multiple_of(3);
                v
            })
            .collect();
        let mut reference = vs.clone();
        Sweep::default().handle_collisions(&mut vs, 1.0 / 15.0);
        handle_collisions_all_pairs(&mut reference, 1.0 / 15.0);
        assert!(
            vs.iter().filter(|v| v.crashed).count() > 2,
            "the case has crashes"
        );
        assert!(
            vs.iter().filter(|v| v.impact.is_some()).count() > 2,
            "and impacts"
        );
        assert_eq!(vs, reference);
    }
}
