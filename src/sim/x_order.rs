//! Vehicles in (x, list index) order, kept from one substep to the next. A substep moves few
//! vehicles past another, so sorting the last order again by insertion takes about linear time,
//! where sorting from the list order takes n log n every substep.

use super::vehicle::Vehicle;
use std::cmp::Ordering;

#[derive(Clone, Debug, Default)]
pub struct XOrder {
    order: Vec<usize>,
}

impl XOrder {
    /// The list indices of `vehicles` by increasing (x, index). The key is unique, so this is
    /// the order any sort gives. Panics on a NaN x, as the simulator's sorts always have.
    pub fn sort(&mut self, vehicles: &[Vehicle]) -> &[usize] {
        if self.order.len() != vehicles.len() {
            self.order = (0..vehicles.len()).collect();
        }
        let before = |a: usize, b: usize| {
            let by_x = vehicles[a].x.partial_cmp(&vehicles[b].x).expect("finite x");
            by_x.then(a.cmp(&b)) == Ordering::Less
        };
        for j in 1..self.order.len() {
            let cur = self.order[j];
            let mut k = j;
            while k > 0 && before(cur, self.order[k - 1]) {
                self.order[k] = self.order[k - 1];
                k -= 1;
            }
            self.order[k] = cur;
        }
        &self.order
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sorts_by_x_then_index_from_any_previous_order() {
        let mut vs: Vec<Vehicle> = [3.0, 1.0, 3.0, -2.0, 1.0]
            .iter()
            .map(|&x| Vehicle::test_at(x, 0.0))
            .collect();
        let mut xo = XOrder::default();
        assert_eq!(xo.sort(&vs), [3, 1, 4, 0, 2]);
        // Reversed positions: the kept order is now backwards and is sorted again.
        for v in vs.iter_mut() {
            v.x = -v.x;
        }
        assert_eq!(xo.sort(&vs), [0, 2, 1, 4, 3]);
        vs.truncate(2);
        assert_eq!(xo.sort(&vs), [0, 1]);
        assert_eq!(xo.sort(&[]), [] as [usize; 0]);
    }
}
