//! Subtractive clustering (Chiu 1994), Eqs. 5-7 of the paper, as the contract states it.
//!
//! Densities come from [`crate::density`]; the loop then repeatedly takes the point of
//! highest current density (a tournament tree gives it in O(log N)), applies the ratio and
//! distance tests, and subtracts the accepted centre's Gaussian from the points near it only
//! (points whose term is below 1e-12 D_cl are left alone, as the contract allows; they are
//! found through a grid of cells as wide as that reach).

use crate::check::{check_finite, check_positive, check_radii};
use crate::density::cloud_density;
use crate::error::{invalid, Error, Result};
use crate::exact::Precision;
use crate::grid::CellHasher;
use crate::interrupt::{Interrupt, Poll};
use crate::point::Point;
use crate::spatial::{bounds, euclidean_sq, normalised_sq, SortedCloud};
use rayon::prelude::*;
use std::collections::HashMap;
use std::hash::BuildHasherDefault;

/// The parameters of the clustering (metres, per axis where an array).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Params {
    /// Density radii R_a (Eq. 5).
    pub ra: [f64; 3],
    /// Subtraction radii R_b (Eq. 6).
    pub rb: [f64; 3],
    /// Stop when D_candidate / D_previous_centre <= t_min (Eq. 7).
    pub t_min: f64,
    /// Discard candidates within this Euclidean distance of an accepted centre (Eq. 7).
    pub r: f64,
    /// Density truncation in ra-normalised distance; `None` is the exact all-pairs sum.
    pub cutoff: Option<f64>,
    /// Arithmetic of the exact density (`Single` is allowed for float32 input).
    pub precision: Precision,
}

impl Params {
    /// The paper's parameters with rb = 1.5 ra.
    pub fn paper(t_min: f64) -> Params {
        Params {
            ra: [0.02; 3],
            rb: [0.03; 3],
            t_min,
            r: 0.04,
            cutoff: Some(1.0),
            precision: Precision::Double,
        }
    }

    fn validate(&self) -> Result<()> {
        check_radii(self.ra, "ra")?;
        check_radii(self.rb, "rb")?;
        check_positive(self.r, "r")?;
        if !(self.t_min.is_finite() && self.t_min >= 0.0) {
            return Err(invalid(
                "t_min",
                format!("must be finite and >= 0, got {}", self.t_min),
            ));
        }
        if let Some(c) = self.cutoff {
            check_positive(c, "cutoff")?;
        }
        Ok(())
    }
}

/// The result, with indices into the caller's points.
#[derive(Debug, Clone, PartialEq)]
pub struct Clusters {
    /// Index of each accepted centre, in acceptance order.
    pub center_indices: Vec<usize>,
    /// The density each centre had when it was chosen.
    pub potentials: Vec<f64>,
    /// Per point: the nearest centre in the rb-normalised metric, or -1 beyond distance 1.
    pub labels: Vec<i64>,
}

/// sqrt(ln(1e12) / 4): beyond this rb-normalised distance a subtraction term is below
/// 1e-12 D_cl.
const SUBTRACT_REACH: f64 = 2.628_401_8;

const NONE: usize = usize::MAX;

/// A tournament tree over the densities: the root is the position of the largest value,
/// ties broken to the lowest original index.
struct MaxTree {
    size: usize,
    node: Vec<usize>,
    value: Vec<f64>,
    key: Vec<usize>,
}

impl MaxTree {
    fn new(value: Vec<f64>, key: Vec<usize>) -> MaxTree {
        let size = value.len().next_power_of_two();
        let mut node = vec![NONE; 2 * size];
        for p in 0..value.len() {
            node[size + p] = p;
        }
        let mut t = MaxTree {
            size,
            node,
            value,
            key,
        };
        for i in (1..size).rev() {
            t.node[i] = t.better(t.node[2 * i], t.node[2 * i + 1]);
        }
        t
    }

    fn better(&self, a: usize, b: usize) -> usize {
        if a == NONE {
            return b;
        }
        if b == NONE {
            return a;
        }
        let (va, vb) = (self.value[a], self.value[b]);
        if va > vb || (va == vb && self.key[a] < self.key[b]) {
            a
        } else {
            b
        }
    }

    fn top(&self) -> usize {
        self.node[1]
    }

    /// One leaf at a time (the reference `set_many` is tested against).
    #[cfg(test)]
    fn set(&mut self, p: usize, v: f64) {
        self.value[p] = v;
        let mut i = (p + self.size) / 2;
        while i >= 1 {
            self.node[i] = self.better(self.node[2 * i], self.node[2 * i + 1]);
            i /= 2;
        }
    }

    /// Writes new values for the leaves `changed` (any order; drained), then recomputes each
    /// of their ancestors once, level by level: a subtraction touches hundreds of nearby
    /// (Morton-sorted) leaves that share most of their ancestors.
    fn set_many(&mut self, changed: &mut Vec<(usize, f64)>) {
        let mut level: Vec<usize> = Vec::with_capacity(changed.len());
        for (p, v) in changed.drain(..) {
            self.value[p] = v;
            level.push((p + self.size) / 2);
        }
        level.sort_unstable();
        level.dedup();
        // (a one-leaf tree has no internal node: its leaf is the root, index 1, parent 0)
        while let Some(&first) = level.first().filter(|&&i| i >= 1) {
            for &i in &level {
                self.node[i] = self.better(self.node[2 * i], self.node[2 * i + 1]);
            }
            if first == 1 {
                break;
            }
            for i in level.iter_mut() {
                *i /= 2;
            }
            level.dedup();
        }
    }
}

/// The distinct points bucketed by cells of `h` metres per axis, for the few ball queries of
/// the loop (one per accepted centre) and of the labels: cheaper than a k-d tree, whose
/// construction cost more than all those queries together.
struct Buckets {
    lo: Point,
    h: [f64; 3],
    /// Sorted positions, grouped by cell.
    members: Vec<u32>,
    /// Per occupied cell: its range in `members`.
    cells: HashMap<[i64; 3], (usize, usize), BuildHasherDefault<CellHasher>>,
}

impl Buckets {
    fn new(raw: &[Point], h: [f64; 3]) -> Buckets {
        let (lo, hi) = bounds(raw);
        // At most 1e9 cells per axis, so that cell coordinates stay exact to 1e-6 of a cell.
        let h: [f64; 3] = std::array::from_fn(|a| h[a].max((hi[a] - lo[a]) * 1e-9));
        let cell = |p: &Point| -> [i64; 3] {
            std::array::from_fn(|a| ((p[a] - lo[a]) / h[a]).floor() as i64)
        };
        let mut keyed: Vec<([i64; 3], u32)> = raw
            .par_iter()
            .enumerate()
            .map(|(i, p)| (cell(p), i as u32))
            .collect();
        keyed.par_sort_unstable();
        let mut cells = HashMap::default();
        let mut start = 0;
        for run in keyed.chunk_by(|a, b| a.0 == b.0) {
            cells.insert(run[0].0, (start, start + run.len()));
            start += run.len();
        }
        Buckets {
            lo,
            h,
            members: keyed.into_iter().map(|(_, i)| i).collect(),
            cells,
        }
    }

    /// Calls `f` with every sorted position whose point may lie within `half[a]` metres of
    /// `centre` on every axis (all of those, and others of the same cells).
    fn visit(&self, centre: &Point, half: [f64; 3], mut f: impl FnMut(usize)) {
        // (a margin of 1e-6 cell against the rounding of the cell coordinates)
        let range = |a: usize| {
            let t = (centre[a] - self.lo[a]) / self.h[a];
            let w = half[a] / self.h[a] + 1e-6;
            ((t - w).floor() as i64, (t + w).floor() as i64)
        };
        let (x, y, z) = (range(0), range(1), range(2));
        // A box of more cells than are occupied (r far beyond rb): the occupied cells in it.
        let span = |(a, b): (i64, i64)| (b as f64 - a as f64 + 1.0).max(0.0);
        if span(x) * span(y) * span(z) > self.cells.len() as f64 {
            let inside = |k: &[i64; 3]| {
                (x.0..=x.1).contains(&k[0])
                    && (y.0..=y.1).contains(&k[1])
                    && (z.0..=z.1).contains(&k[2])
            };
            // (sorted, so that the visiting order does not depend on the hash map's)
            let mut hit: Vec<(usize, usize)> = self
                .cells
                .iter()
                .filter(|(k, _)| inside(k))
                .map(|(_, &r)| r)
                .collect();
            hit.sort_unstable();
            for (s, e) in hit {
                for &m in &self.members[s..e] {
                    f(m as usize);
                }
            }
            return;
        }
        for i in x.0..=x.1 {
            for j in y.0..=y.1 {
                for k in z.0..=z.1 {
                    if let Some(&(s, e)) = self.cells.get(&[i, j, k]) {
                        for &m in &self.members[s..e] {
                            f(m as usize);
                        }
                    }
                }
            }
        }
    }
}

/// Runs subtractive clustering on `points` (metres).
pub fn subtractive_clustering(
    points: &[Point],
    params: &Params,
    interrupt: Interrupt,
) -> Result<Clusters> {
    params.validate()?;
    check_finite(points, "xyz")?;
    let n = points.len();
    if n == 0 {
        return Ok(Clusters {
            center_indices: vec![],
            potentials: vec![],
            labels: vec![],
        });
    }
    let ra = params.ra;
    let rb = params.rb;
    let cloud = SortedCloud::new(points, ra.map(|r| 1.0 / r))?;
    let density = cloud_density(&cloud, ra, params.cutoff, params.precision, interrupt)?;
    // Duplicates share one sorted position (see SortedCloud): same density, same fate.
    let sorted_density: Vec<f64> = cloud.order().iter().map(|&i| density[i]).collect();
    let mut heap = MaxTree::new(sorted_density, cloud.order().to_vec());

    // Subtraction terms below 1e-12 D_cl (rb-normalised distance beyond SUBTRACT_REACH) are
    // skipped; the cells are half as wide as that reach, so that its box spans 5 x 5 x 5
    // cells (2.5 reaches across instead of the 3 of cells as wide as the reach: on the
    // benchmark's fruit surfaces ~30 % fewer points visited per centre, for ~100 more cell
    // look-ups). Every point is visited once per box, so the cell size changes no result.
    let reach = SUBTRACT_REACH * (1.0 + 1e-9);
    let reach_sq = reach * reach;
    let subtract_half = rb.map(|b| reach * b);
    let buckets = Buckets::new(cloud.points(), subtract_half.map(|h| 0.5 * h));
    // With the defaults the Euclidean ball of radius r lies inside the subtraction's box.
    let r_half = [params.r * (1.0 + 1e-9); 3];
    let r_inside = (0..3).all(|a| r_half[a] <= subtract_half[a]);

    // Every point within r of an accepted centre leaves the candidate set when the centre is
    // accepted (its value set to -inf) instead of waiting for its turn as a candidate to be
    // discarded: densities only fall (each subtraction term is positive), so such a point
    // would only ever be discarded, or end the loop by the ratio test or D <= 0, which the
    // next candidate not near a centre (of lower density: `dc / previous` does not increase
    // when dc falls) ends as well. The accepted centres, their potentials and the loop's end
    // are those of the contract's loop; its discarded-candidate rounds (115k of the 116k
    // rounds on the 1e6-point benchmark scene) are gone.
    let mut centres: Vec<usize> = Vec::new(); // sorted positions
    let mut potentials: Vec<f64> = Vec::new();
    let mut changed: Vec<(usize, f64)> = Vec::new();
    // Polled by work (the points each subtraction touches), not by centre: with a radius
    // that puts the cloud in a few cells one subtraction touches every point.
    let poll = Poll::new(interrupt);
    let mut ticks = 0usize;
    loop {
        if poll.tick(&mut ticks, 1) {
            return Err(Error::Interrupted);
        }
        let c = heap.top();
        if c == NONE {
            break;
        }
        let dc = heap.value[c];
        if dc <= 0.0 {
            break; // (-inf: every point left is near a centre)
        }
        if let Some(&previous) = potentials.last() {
            if dc / previous <= params.t_min {
                break;
            }
        }
        centres.push(c);
        potentials.push(dc);
        let pc = cloud.points()[c];
        let near = |q: usize| euclidean_sq(&pc, &cloud.points()[q]).sqrt() <= params.r;
        let value = &heap.value;
        buckets.visit(&pc, subtract_half, |q| {
            let e = normalised_sq(&pc, &cloud.points()[q], &rb);
            if r_inside && near(q) {
                changed.push((q, f64::NEG_INFINITY));
            } else if e <= reach_sq {
                changed.push((q, value[q] - dc * (-4.0 * e).exp()));
            }
        });
        if !r_inside {
            // (later entries win in set_many)
            buckets.visit(&pc, r_half, |q| {
                if near(q) {
                    changed.push((q, f64::NEG_INFINITY));
                }
            });
        }
        ticks += changed.len();
        heap.set_many(&mut changed);
    }

    // Labels: nearest centre in the rb-normalised metric, within distance 1.
    let label_half = rb.map(|b| b * (1.0 + 1e-9));
    let mut best = vec![f64::INFINITY; cloud.len()];
    let mut sorted_labels = vec![-1i64; cloud.len()];
    for (k, &c) in centres.iter().enumerate() {
        if poll.tick(&mut ticks, 1) {
            return Err(Error::Interrupted);
        }
        let pc = cloud.points()[c];
        buckets.visit(&pc, label_half, |q| {
            ticks += 1;
            let e = normalised_sq(&pc, &cloud.points()[q], &rb);
            if e.sqrt() <= 1.0 && e < best[q] {
                best[q] = e;
                sorted_labels[q] = k as i64;
            }
        });
    }
    let labels = cloud.to_original(&sorted_labels);
    Ok(Clusters {
        center_indices: centres.iter().map(|&c| cloud.order()[c]).collect(),
        potentials,
        labels,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::interrupt::never;

    #[test]
    fn interrupt_is_polled_inside_the_subtraction() {
        // A density of small radius (quick), a subtraction radius that reaches every point:
        // the loop's work is in its subtractions, each touching most of the cloud (enough
        // points that the subtractions alone, not the label pass after them, poll 4 times).
        let pts: Vec<Point> = (0..12000)
            .map(|i| {
                let t = i as f64;
                [
                    (t * 0.618).fract(),
                    (t * 0.414).fract(),
                    (t * 0.732).fract(),
                ]
            })
            .collect();
        let params = Params {
            ra: [1e-4; 3],
            rb: [0.5; 3],
            t_min: 0.0,
            r: 1e-6,
            cutoff: Some(1.0),
            precision: crate::exact::Precision::Double,
        };
        let calls = std::sync::atomic::AtomicUsize::new(0);
        // Stops at the first poll after the density (one check per chunk there).
        let later = || calls.fetch_add(1, std::sync::atomic::Ordering::Relaxed) >= 4;
        assert!(subtractive_clustering(&pts, &params, &never).is_ok());
        assert_eq!(
            subtractive_clustering(&pts, &params, &later),
            Err(Error::Interrupted)
        );
    }

    /// The contract's loop, literally: O(N^2) and no skipping.
    fn brute(points: &[Point], p: &Params) -> Clusters {
        let n = points.len();
        let mut d: Vec<f64> = points
            .iter()
            .map(|a| {
                points
                    .iter()
                    .map(|b| {
                        let e = normalised_sq(a, b, &p.ra);
                        match p.cutoff {
                            Some(c) if e.sqrt() > c => 0.0,
                            _ => (-4.0 * e).exp(),
                        }
                    })
                    .sum()
            })
            .collect();
        let mut centres: Vec<usize> = vec![];
        let mut pots: Vec<f64> = vec![];
        loop {
            let mut c = 0;
            for i in 1..n {
                if d[i] > d[c] {
                    c = i;
                }
            }
            let dc = d[c];
            if dc <= 0.0 {
                break;
            }
            if let Some(&prev) = pots.last() {
                if dc / prev <= p.t_min {
                    break;
                }
            }
            if centres
                .iter()
                .any(|&k| euclidean_sq(&points[k], &points[c]).sqrt() <= p.r)
            {
                d[c] = 0.0;
                continue;
            }
            centres.push(c);
            pots.push(dc);
            for i in 0..n {
                d[i] -= dc * (-4.0 * normalised_sq(&points[i], &points[c], &p.rb)).exp();
            }
        }
        let labels = points
            .iter()
            .map(|a| {
                let mut best = (f64::INFINITY, -1i64);
                for (k, &c) in centres.iter().enumerate() {
                    let e = normalised_sq(a, &points[c], &p.rb);
                    if e.sqrt() <= 1.0 && e < best.0 {
                        best = (e, k as i64);
                    }
                }
                best.1
            })
            .collect();
        Clusters {
            center_indices: centres,
            potentials: pots,
            labels,
        }
    }

    fn blobs(n: usize, seed: u64) -> Vec<Point> {
        let mut s = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        let mut rnd = move || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 11) as f64) / ((1u64 << 53) as f64) - 0.5
        };
        (0..n)
            .map(|i| {
                let c = (i % 6) as f64;
                [
                    c * 0.07 + rnd() * 0.06,
                    (c * 1.3).sin() * 0.1 + rnd() * 0.06,
                    rnd() * 0.05,
                ]
            })
            .collect()
    }

    #[test]
    fn matches_the_literal_loop() {
        for seed in 0..4 {
            let pts = blobs(600, seed);
            for params in [
                Params::paper(0.15),
                Params {
                    cutoff: None,
                    ..Params::paper(0.3)
                },
                Params {
                    ra: [0.02, 0.03, 0.015],
                    rb: [0.035, 0.04, 0.02],
                    t_min: 0.1,
                    r: 0.03,
                    cutoff: Some(2.5),
                    precision: Precision::Double,
                },
            ] {
                let got = subtractive_clustering(&pts, &params, &never).unwrap();
                let want = brute(&pts, &params);
                assert_eq!(
                    got.center_indices, want.center_indices,
                    "seed {seed} {params:?}"
                );
                assert_eq!(got.labels, want.labels);
                for (g, w) in got.potentials.iter().zip(&want.potentials) {
                    assert!((g - w).abs() <= 1e-9 * w);
                }
            }
        }
    }

    #[test]
    fn duplicates_behave_like_the_literal_loop() {
        let mut pts = blobs(300, 7);
        pts.extend_from_slice(&pts.clone()[..120]);
        for params in [
            Params::paper(0.15),
            Params {
                cutoff: None,
                ..Params::paper(0.1)
            },
        ] {
            let got = subtractive_clustering(&pts, &params, &never).unwrap();
            let want = brute(&pts, &params);
            assert_eq!(got.center_indices, want.center_indices);
            assert_eq!(got.labels, want.labels);
        }
    }

    #[test]
    fn radius_far_beyond_the_cells_matches_the_literal_loop() {
        // r / rb ~ 1e4: the r box spans ~1e12 cells, far more than are occupied.
        let pts = blobs(400, 3);
        let params = Params {
            ra: [2e-6; 3],
            rb: [3e-6; 3],
            t_min: 0.0,
            r: 0.05,
            cutoff: Some(1.0),
            precision: Precision::Double,
        };
        let got = subtractive_clustering(&pts, &params, &never).unwrap();
        let want = brute(&pts, &params);
        assert_eq!(got.center_indices, want.center_indices);
        assert_eq!(got.labels, want.labels);
    }

    #[test]
    fn tiny_and_degenerate_inputs() {
        let p = Params::paper(0.15);
        let empty = subtractive_clustering(&[], &p, &never).unwrap();
        assert!(empty.center_indices.is_empty() && empty.labels.is_empty());
        let one = subtractive_clustering(&[[1.0, 2.0, 3.0]], &p, &never).unwrap();
        assert_eq!(one.center_indices, vec![0]);
        assert_eq!(one.potentials, vec![1.0]);
        assert_eq!(one.labels, vec![0]);
        let same = subtractive_clustering(&vec![[0.1, 0.2, 0.3]; 1000], &p, &never).unwrap();
        assert_eq!(same.center_indices, vec![0]);
        assert!(same.labels.iter().all(|&l| l == 0));
    }

    #[test]
    fn rejects_bad_parameters() {
        let pts = blobs(10, 1);
        assert!(subtractive_clustering(
            &pts,
            &Params {
                r: 0.0,
                ..Params::paper(0.1)
            },
            &never
        )
        .is_err());
        assert!(subtractive_clustering(
            &pts,
            &Params {
                t_min: f64::NAN,
                ..Params::paper(0.1)
            },
            &never
        )
        .is_err());
        assert!(subtractive_clustering(
            &pts,
            &Params {
                rb: [0.0; 3],
                ..Params::paper(0.1)
            },
            &never
        )
        .is_err());
    }

    #[test]
    fn batched_tree_updates_equal_single_ones() {
        for n in [1usize, 2, 3, 7, 64, 1000] {
            let value: Vec<f64> = (0..n).map(|i| ((i * 37) % 101) as f64).collect();
            let key: Vec<usize> = (0..n).rev().collect();
            let mut one = MaxTree::new(value.clone(), key.clone());
            let mut many = MaxTree::new(value, key);
            for round in 0..20usize {
                let mut changed: Vec<(usize, f64)> = (0..n)
                    .filter(|i| (i * 7 + round) % 5 == 0)
                    .map(|i| (i, ((i + round) % 13) as f64 - 3.0))
                    .collect();
                for &(p, v) in &changed {
                    one.set(p, v);
                }
                changed.reverse();
                many.set_many(&mut changed);
                assert!(changed.is_empty());
                assert_eq!(one.node, many.node, "n = {n}, round {round}");
                assert_eq!(one.value, many.value);
            }
        }
    }
}
