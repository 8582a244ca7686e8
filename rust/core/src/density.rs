//! Eq. 5: the subtractive-clustering density
//! D_i = sum_j exp(-sum_axis (dx / (ra_axis / 2))^2).
//!
//! `cutoff = Some(c)` sums over the points whose normalised distance
//! sqrt(sum_axis (dx / ra_axis)^2) is at most `c` (the point itself included), found with a
//! k-d tree radius query; `None` sums over all points (see [`crate::exact`]).

use crate::check::{check_finite, check_positive, check_radii};
use crate::error::Result;
use crate::exact::{density_exact, Precision};
use crate::grid::grid_density;
use crate::interrupt::Interrupt;
use crate::point::Point;
use crate::spatial::{normalised_sq, SortedCloud};

/// Beyond this normalised distance every term underflows to exactly 0 in f64
/// (exp(-4 c^2) with 4 c^2 > 746), so a truncated sum equals the exact one.
pub(crate) const EXACT_CUTOFF: f64 = 13.66;

/// Validates `ra` and `cutoff` and computes Eq. 5, truncated or exact. `precision` picks the
/// exact kernel's arithmetic (the truncated sum is always f64).
pub fn density(
    points: &[Point],
    ra: [f64; 3],
    cutoff: Option<f64>,
    precision: Precision,
    interrupt: Interrupt,
) -> Result<Vec<f64>> {
    check_radii(ra, "ra")?;
    check_finite(points, "xyz")?;
    if let Some(c) = cutoff {
        check_positive(c, "cutoff")?;
    }
    let cloud = SortedCloud::new(points, ra.map(|r| 1.0 / r))?;
    cloud_density(&cloud, ra, cutoff, precision, interrupt)
}

/// Eq. 5 on a prepared cloud (tree in ra-normalised units), truncated or exact; the
/// result is in the caller's order.
pub(crate) fn cloud_density(
    cloud: &SortedCloud,
    ra: [f64; 3],
    cutoff: Option<f64>,
    precision: Precision,
    interrupt: Interrupt,
) -> Result<Vec<f64>> {
    match cutoff {
        Some(c) if c < EXACT_CUTOFF => match grid_density(cloud, ra, c, interrupt) {
            Some(sorted) => Ok(cloud.to_original(&sorted?)),
            None => truncated_density(cloud, ra, c, interrupt),
        },
        _ => density_exact(cloud, ra, precision, interrupt),
    }
}

/// Eq. 5 truncated at `cutoff` over a cloud whose tree is in ra-normalised units
/// (built with scale 1 / ra). The tree gathers candidates with a radius inflated by 1e-9
/// relative; each candidate is then tested with the exact formula on the caller's
/// coordinates, so the inclusion rule is the contract's, not the tree's rounding.
pub(crate) fn truncated_density(
    cloud: &SortedCloud,
    ra: [f64; 3],
    cutoff: f64,
    interrupt: Interrupt,
) -> Result<Vec<f64>> {
    let gather = cutoff * (1.0 + 1e-9);
    cloud.map_in_original_order(interrupt, |p| {
        let centre = &cloud.points()[p];
        let mut sum = 0.0;
        let mut met = 1;
        for q in cloud.within(&cloud.scaled()[p], gather) {
            let d2 = normalised_sq(centre, &cloud.points()[q], &ra);
            if d2.sqrt() <= cutoff {
                sum += cloud.weights()[q] * (-4.0 * d2).exp();
            }
            met += 1;
        }
        (sum, met)
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::interrupt::never;

    pub(crate) fn brute(points: &[Point], ra: [f64; 3], cutoff: Option<f64>) -> Vec<f64> {
        points
            .iter()
            .map(|p| {
                points
                    .iter()
                    .map(|q| {
                        let d2 = normalised_sq(p, q, &ra);
                        match cutoff {
                            Some(c) if d2.sqrt() > c => 0.0,
                            _ => (-4.0 * d2).exp(),
                        }
                    })
                    .sum()
            })
            .collect()
    }

    pub(crate) fn blobs(n: usize) -> Vec<Point> {
        (0..n)
            .map(|i| {
                let f = i as f64;
                let c = (i % 5) as f64 * 0.08;
                [
                    c + (f * 0.731).sin() * 0.03,
                    (f * 1.37).cos() * 0.03,
                    (f * 0.291).sin() * 0.02,
                ]
            })
            .collect()
    }

    fn close(a: &[f64], b: &[f64], rel: f64) {
        assert_eq!(a.len(), b.len());
        for (x, y) in a.iter().zip(b) {
            assert!((x - y).abs() <= rel * y.abs(), "{x} vs {y}");
        }
    }

    #[test]
    fn truncated_matches_brute_force() {
        let pts = blobs(700);
        for (ra, c) in [
            ([0.02; 3], 1.0),
            ([0.02, 0.03, 0.015], 2.5),
            ([0.05; 3], 0.5),
        ] {
            close(
                &density(&pts, ra, Some(c), Precision::Double, &never).unwrap(),
                &brute(&pts, ra, Some(c)),
                1e-12,
            );
        }
    }

    #[test]
    fn exact_matches_brute_force() {
        let pts = blobs(333);
        for ra in [[0.02; 3], [0.02, 0.03, 0.015], [0.5; 3]] {
            close(
                &density(&pts, ra, None, Precision::Double, &never).unwrap(),
                &brute(&pts, ra, None),
                1e-12,
            );
        }
    }

    #[test]
    fn grid_and_tree_agree() {
        let pts = blobs(900);
        let ra = [0.02, 0.025, 0.015];
        let cloud = SortedCloud::new(&pts, ra.map(|r| 1.0 / r)).unwrap();
        let tree = truncated_density(&cloud, ra, 1.0, &never).unwrap();
        let grid = cloud.to_original(&grid_density(&cloud, ra, 1.0, &never).unwrap().unwrap());
        close(&grid, &tree, 1e-13);
    }

    #[test]
    fn boundary_is_inclusive() {
        // Points exactly one ra apart along x: included with cutoff = 1.
        let pts = [[0.0, 0.0, 0.0], [0.5, 0.0, 0.0]];
        let d = density(&pts, [0.5; 3], Some(1.0), Precision::Double, &never).unwrap();
        assert_eq!(d, vec![1.0 + (-4.0f64).exp(); 2]);
    }

    #[test]
    fn self_counts_once() {
        assert_eq!(
            density(
                &[[1.0, 1.0, 1.0]],
                [0.02; 3],
                Some(1.0),
                Precision::Double,
                &never
            )
            .unwrap(),
            vec![1.0]
        );
        assert_eq!(
            density(
                &[[1.0, 1.0, 1.0]],
                [0.02; 3],
                None,
                Precision::Double,
                &never
            )
            .unwrap(),
            vec![1.0]
        );
    }

    #[test]
    fn rejects_bad_radii_and_cutoff() {
        let pts = blobs(10);
        assert!(density(&pts, [0.0, 1.0, 1.0], None, Precision::Double, &never).is_err());
        assert!(density(&pts, [0.02; 3], Some(-1.0), Precision::Double, &never).is_err());
        assert!(density(&pts, [0.02; 3], Some(f64::NAN), Precision::Double, &never).is_err());
    }
}
