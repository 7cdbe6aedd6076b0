//! PURE — which vehicles are near which: a uniform grid over the vehicles' positions, rebuilt
//! every step in O(n log n) without allocating (its storage is reused), so that a vehicle's
//! obstacle list holds only the vehicles within the controller's reach
//! ([`crate::control::Controller::reach_m`]) and a step's work grows with the neighbours, not
//! with the swarm.
//!
//! A query returns every entry within the radius, in the order the entries were given, so the
//! controller sums the same terms in the same order as it would with the whole list. An entry
//! whose position is not finite is returned by every query (the controller must see it, as it
//! would without the grid); so is everything when the radius is not finite.

use crate::geometry::{Vec3, Vec3Ext};

/// Cells are cubes of this many metres unless [`Grid::rebuild`] is told otherwise.
pub const DEFAULT_CELL_M: f64 = 5.0;

type Cell = (i32, i32, i32);

#[derive(Debug, Default)]
pub struct Grid {
    cell_m: f64,
    /// (cell, entry) sorted by cell then entry.
    sorted: Vec<(Cell, u32)>,
    /// Entries with a non-finite position.
    anywhere: Vec<u32>,
    positions: Vec<Vec3>,
}

fn cell_of(p: Vec3, cell_m: f64) -> Cell {
    // Saturating casts: a position 10⁷ km away shares a cell with its neighbours out there.
    let c = |x: f64| (x / cell_m).floor() as i32;
    (c(p.x), c(p.y), c(p.z))
}

impl Grid {
    /// Replaces the entries with `positions` (entry i = the i-th position).
    pub fn rebuild(&mut self, positions: impl IntoIterator<Item = Vec3>, cell_m: f64) {
        self.cell_m = if cell_m.is_finite() && cell_m > 0.0 {
            cell_m
        } else {
            DEFAULT_CELL_M
        };
        self.sorted.clear();
        self.anywhere.clear();
        self.positions.clear();
        self.positions.extend(positions);
        for (i, p) in self.positions.iter().enumerate() {
            if p.is_finite() {
                self.sorted.push((cell_of(*p, self.cell_m), i as u32));
            } else {
                self.anywhere.push(i as u32);
            }
        }
        self.sorted.sort_unstable();
    }

    pub fn len(&self) -> usize {
        self.positions.len()
    }

    pub fn is_empty(&self) -> bool {
        self.positions.is_empty()
    }

    /// Appends to `out` (cleared first) every entry within `radius` of `centre`, in entry order.
    pub fn within(&self, centre: Vec3, radius: f64, out: &mut Vec<u32>) {
        out.clear();
        let span = (radius / self.cell_m).ceil();
        // Past a few hundred cells a scan is cheaper than the walk; a non-finite query sees all.
        if !centre.is_finite() || !radius.is_finite() || span > 6.0 {
            out.extend(
                self.positions
                    .iter()
                    .enumerate()
                    .filter(|(_, p)| {
                        !centre.is_finite() || !p.is_finite() || (**p - centre).norm() <= radius
                    })
                    .map(|(i, _)| i as u32),
            );
            return;
        }
        let k = span as i32;
        let (cx, cy, cz) = cell_of(centre, self.cell_m);
        let (y_lo, y_hi) = (cy.saturating_sub(k), cy.saturating_add(k));
        let (z_lo, z_hi) = (cz.saturating_sub(k), cz.saturating_add(k));
        // The cells of one x within the y and z spans lie together in the sorted list (sorted
        // by x, then y, then z): one search per x, then a walk to the last y.
        for x in cx.saturating_sub(k)..=cx.saturating_add(k) {
            let lo = self.sorted.partition_point(|e| e.0 < (x, y_lo, z_lo));
            for &((ex, ey, ez), i) in &self.sorted[lo..] {
                if ex != x || ey > y_hi || (ey == y_hi && ez > z_hi) {
                    break;
                }
                if ez < z_lo || ez > z_hi {
                    continue;
                }
                if (self.positions[i as usize] - centre).norm() <= radius {
                    out.push(i);
                }
            }
        }
        out.extend_from_slice(&self.anywhere);
        out.sort_unstable();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn brute(ps: &[Vec3], c: Vec3, r: f64) -> Vec<u32> {
        (0..ps.len() as u32)
            .filter(|&i| {
                let p = ps[i as usize];
                !p.is_finite() || !c.is_finite() || (p - c).norm() <= r
            })
            .collect()
    }

    #[test]
    fn finds_exactly_what_a_scan_finds() {
        let mut rng = crate::sim::rng::Rng::new(5);
        let mut grid = Grid::default();
        let mut out = Vec::new();
        for round in 0..50 {
            let spread = [3.0, 30.0, 300.0][round % 3];
            let mut ps: Vec<Vec3> = (0..300)
                .map(|_| {
                    Vec3::new(
                        rng.range(-spread, spread),
                        rng.range(-spread, spread),
                        rng.range(-spread, spread),
                    )
                })
                .collect();
            if round % 5 == 0 {
                ps[7] = Vec3::new(f64::NAN, 0.0, 0.0);
                ps[8] = Vec3::new(1e300, -1e300, 0.0);
            }
            grid.rebuild(ps.iter().copied(), 5.0);
            for q in 0..40 {
                let c = ps[q];
                let r = [0.5, 5.2, 11.0, 40.0, f64::INFINITY][q % 5];
                grid.within(c, r, &mut out);
                assert_eq!(out, brute(&ps, c, r), "round {round} query {q} r {r}");
            }
        }
    }

    #[test]
    fn cells_on_both_sides_of_zero_and_on_the_boundary() {
        let ps = [
            Vec3::new(-0.1, 0.0, 0.0),
            Vec3::new(0.1, 0.0, 0.0),
            Vec3::new(5.0, 0.0, 0.0),
            Vec3::new(-5.0, -5.0, -5.0),
            Vec3::new(10.1, 0.0, 0.0),
        ];
        let mut grid = Grid::default();
        grid.rebuild(ps, 5.0);
        let mut out = Vec::new();
        grid.within(Vec3::zeros(), 5.0, &mut out);
        assert_eq!(out, vec![0, 1, 2]);
        grid.within(Vec3::zeros(), 8.7, &mut out);
        assert_eq!(out, vec![0, 1, 2, 3]);
        grid.within(Vec3::new(5.0, 0.0, 0.0), 5.1, &mut out);
        assert_eq!(out, vec![0, 1, 2, 4]);
    }
}
