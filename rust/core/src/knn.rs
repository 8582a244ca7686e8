//! Eq. 2: the mean Euclidean distance from each point to its k nearest other points.

use crate::check::check_finite;
use crate::error::{invalid, Result};
use crate::interrupt::Interrupt;
use crate::knn_grid::grid_knn;
use crate::point::Point;
use crate::spatial::SortedCloud;

/// Mean distance (caller units) from each point to its `k` nearest other points, the point
/// itself excluded; `k` is clamped to `N - 1` (a single point gets 0). Output in input order.
///
/// Duplicates are merged into weighted points: the k nearest others of an original are its
/// own copies (distance 0), then the nearest distinct points, each counted up to its weight.
/// The distinct points are answered exactly on the cells of the cloud's Morton order, the
/// k-d tree only for dense knots finer than a cell (knn_grid/).
pub fn knn_mean_distance(points: &[Point], k: usize, interrupt: Interrupt) -> Result<Vec<f64>> {
    if k < 1 {
        return Err(invalid("k", format!("must be >= 1, got {k}")));
    }
    check_finite(points, "xyz")?;
    let n = points.len();
    let k = k.min(n.saturating_sub(1));
    if k == 0 {
        return Ok(vec![0.0; n]);
    }
    let cloud = SortedCloud::new(points, [1.0; 3])?;
    let sorted = grid_knn(&cloud, k, interrupt)?;
    Ok(cloud.to_original(&sorted))
}

/// Eq. 2 by its definition, for the tests (here and in knn_grid): on the original points
/// (copies included), the k smallest of all distances, summed in ascending order.
#[cfg(test)]
pub(crate) fn definition(points: &[Point], k: usize) -> Vec<f64> {
    use crate::spatial::euclidean_sq;
    use rayon::prelude::*;
    let k = k.min(points.len().saturating_sub(1));
    points
        .par_iter()
        .enumerate()
        .map(|(i, p)| {
            if k == 0 {
                return 0.0;
            }
            let mut d: Vec<f64> = points
                .iter()
                .enumerate()
                .filter(|(j, _)| *j != i)
                .map(|(_, q)| euclidean_sq(p, q).sqrt())
                .collect();
            d.select_nth_unstable_by(k - 1, |a, b| a.total_cmp(b));
            d[..k].sort_by(|a, b| a.total_cmp(b));
            d[..k].iter().sum::<f64>() / k as f64
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::definition as brute;
    use super::*;
    use crate::interrupt::never;

    fn cloud(n: usize) -> Vec<Point> {
        (0..n)
            .map(|i| {
                let f = i as f64;
                [
                    (f * 0.731).sin() * 0.2,
                    (f * 1.37).cos() * 0.1,
                    (f * 0.291).sin() * 0.05,
                ]
            })
            .collect()
    }

    #[test]
    fn matches_brute_force() {
        let pts = cloud(500);
        for k in [1, 4, 16] {
            let got = knn_mean_distance(&pts, k, &never).unwrap();
            let want = brute(&pts, k);
            for (g, w) in got.iter().zip(&want) {
                assert!((g - w).abs() <= 1e-12 * w.abs().max(1e-300), "{g} vs {w}");
            }
        }
    }

    #[test]
    fn clamps_k_and_handles_tiny_inputs() {
        assert!(knn_mean_distance(&[], 16, &never).unwrap().is_empty());
        assert_eq!(
            knn_mean_distance(&[[1.0, 2.0, 3.0]], 16, &never).unwrap(),
            vec![0.0]
        );
        let two = [[0.0, 0.0, 0.0], [3.0, 4.0, 0.0]];
        assert_eq!(knn_mean_distance(&two, 16, &never).unwrap(), vec![5.0, 5.0]);
    }

    #[test]
    fn partial_duplicates_count_each_copy() {
        let mut pts = cloud(200);
        pts.extend_from_slice(&pts.clone()[..50]);
        pts.push(pts[3]);
        for k in [1, 2, 5, 16] {
            let got = knn_mean_distance(&pts, k, &never).unwrap();
            let want = brute(&pts, k);
            for (g, w) in got.iter().zip(&want) {
                assert!(
                    (g - w).abs() <= 1e-12 * w.abs().max(1e-300),
                    "k={k}: {g} vs {w}"
                );
            }
        }
    }

    #[test]
    fn duplicates_give_zero() {
        let pts = vec![[0.5, 0.5, 0.5]; 100];
        assert!(knn_mean_distance(&pts, 16, &never)
            .unwrap()
            .iter()
            .all(|&d| d == 0.0));
    }

    #[test]
    fn rejects_bad_input() {
        assert!(knn_mean_distance(&cloud(5), 0, &never).is_err());
        assert!(knn_mean_distance(&[[f64::NAN, 0.0, 0.0]], 1, &never).is_err());
    }
}
