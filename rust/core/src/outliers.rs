//! Eqs. 3-4: statistical (sparse) outlier removal on the Eq. 2 distances.

use crate::error::{invalid, Result};
use crate::interrupt::Interrupt;
use crate::knn::knn_mean_distance;
use crate::point::Point;

/// Population mean and standard deviation (1/n) of `d`, summed sequentially so that the
/// result does not depend on the thread count. When every value is the same, the mean is
/// that value exactly and sigma is 0.
pub(crate) fn mean_std(d: &[f64]) -> (f64, f64) {
    if d.is_empty() {
        return (0.0, 0.0);
    }
    if d.iter().all(|&v| v == d[0]) {
        return (d[0], 0.0);
    }
    let n = d.len() as f64;
    let mu = d.iter().sum::<f64>() / n;
    let var = d.iter().map(|&v| (v - mu) * (v - mu)).sum::<f64>() / n;
    (mu, var.sqrt())
}

/// The inlier mask of Eq. 4: `d` in the open interval (mu - alpha sigma, mu + alpha sigma),
/// or `d < mu + alpha sigma` when `two_sided` is false (the PCL / Open3D rule).
pub fn inlier_mask(d: &[f64], alpha: f64, two_sided: bool) -> Result<Vec<bool>> {
    if !(alpha.is_finite() && alpha >= 0.0) {
        return Err(invalid(
            "alpha",
            format!("must be finite and >= 0, got {alpha}"),
        ));
    }
    let (mu, sigma) = mean_std(d);
    let lo = mu - alpha * sigma;
    let hi = mu + alpha * sigma;
    Ok(d.iter()
        .map(|&v| v < hi && (!two_sided || v > lo))
        .collect())
}

/// Eq. 2 distances with `k` neighbours, then the Eq. 4 mask.
pub fn remove_outliers(
    points: &[Point],
    k: usize,
    alpha: f64,
    two_sided: bool,
    interrupt: Interrupt,
) -> Result<Vec<bool>> {
    if !(alpha.is_finite() && alpha >= 0.0) {
        return Err(invalid(
            "alpha",
            format!("must be finite and >= 0, got {alpha}"),
        ));
    }
    let d = knn_mean_distance(points, k, interrupt)?;
    inlier_mask(&d, alpha, two_sided)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn population_statistics() {
        let (mu, sigma) = mean_std(&[1.0, 2.0, 3.0, 4.0]);
        assert_eq!(mu, 2.5);
        assert!((sigma - 1.25f64.sqrt()).abs() < 1e-15);
    }

    #[test]
    fn open_interval_two_and_one_sided() {
        let d = [1.0, 2.0, 3.0, 4.0, 10.0];
        // mu = 4, sigma = sqrt(10); alpha = 0.5 -> (2.419, 5.581)
        assert_eq!(
            inlier_mask(&d, 0.5, true).unwrap(),
            vec![false, false, true, true, false]
        );
        assert_eq!(
            inlier_mask(&d, 0.5, false).unwrap(),
            vec![true, true, true, true, false]
        );
    }

    #[test]
    fn constant_distances_keep_nothing() {
        // The open interval (mu, mu) is empty: the paper's rule taken literally.
        assert_eq!(inlier_mask(&[0.0; 4], 0.6, true).unwrap(), vec![false; 4]);
    }

    #[test]
    fn rejects_negative_alpha() {
        assert!(inlier_mask(&[1.0], -1.0, true).is_err());
    }
}
