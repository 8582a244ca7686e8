//! The argument checks the kernels share: each refusal is an
//! [`Error::InvalidArgument`](crate::Error::InvalidArgument) naming the argument.

use crate::error::{invalid, Result};
use crate::point::Point;
use rayon::prelude::*;

/// What one pass over (N, 3) coordinates finds: how many rows hold a NaN or an infinity,
/// and the bounding box of the finite rows (metres).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Extent {
    /// Rows with a non-finite coordinate.
    pub nonfinite: usize,
    /// Per-axis minimum over the finite rows (+inf when there is none).
    pub min: [f64; 3],
    /// Per-axis maximum over the finite rows (-inf when there is none).
    pub max: [f64; 3],
}

impl Extent {
    const EMPTY: Extent = Extent {
        nonfinite: 0,
        min: [f64::INFINITY; 3],
        max: [f64::NEG_INFINITY; 3],
    };

    fn merge(self, o: Extent) -> Extent {
        Extent {
            nonfinite: self.nonfinite + o.nonfinite,
            min: std::array::from_fn(|a| self.min[a].min(o.min[a])),
            max: std::array::from_fn(|a| self.max[a].max(o.max[a])),
        }
    }
}

/// Rows per task of [`extent`].
const EXTENT_CHUNK: usize = 1 << 14;

/// The finiteness count and bounding box of `points` in one parallel pass (the same result
/// for any thread count: a count, minima and maxima do not depend on the order).
pub fn extent(points: &[Point]) -> Extent {
    points
        .par_chunks(EXTENT_CHUNK)
        .map(|chunk| {
            let mut e = Extent::EMPTY;
            for p in chunk {
                // A finite row only moves the box; a row with NaN/inf is only counted.
                if p.iter().all(|v| v.is_finite()) {
                    for ((lo, hi), &v) in e.min.iter_mut().zip(e.max.iter_mut()).zip(p) {
                        *lo = lo.min(v);
                        *hi = hi.max(v);
                    }
                } else {
                    e.nonfinite += 1;
                }
            }
            e
        })
        .reduce(|| Extent::EMPTY, Extent::merge)
}

/// Checks that every coordinate is finite.
pub(crate) fn check_finite(points: &[Point], name: &'static str) -> Result<()> {
    // The usual case first: one pass the compiler vectorises (a fold, not a search that
    // stops early: ~5x faster at 1e6 points); the first bad row is looked for only if any.
    let all_finite = points.par_chunks(EXTENT_CHUNK).all(|chunk| {
        chunk.iter().fold(true, |ok, p| {
            ok & p.iter().fold(true, |ok, v| ok & v.is_finite())
        })
    });
    if all_finite {
        return Ok(());
    }
    match points
        .par_iter()
        .position_first(|p| !p.iter().all(|v| v.is_finite()))
    {
        None => Ok(()),
        Some(i) => Err(invalid(
            name,
            format!("coordinates must be finite; row {i} is {:?}", points[i]),
        )),
    }
}

/// Checks a per-axis radius triple: every entry finite and > 0.
pub(crate) fn check_radii(radii: [f64; 3], name: &'static str) -> Result<()> {
    if radii.iter().all(|r| r.is_finite() && *r > 0.0) {
        Ok(())
    } else {
        Err(invalid(
            name,
            format!("radii must be finite and > 0, got {radii:?}"),
        ))
    }
}

/// Checks a scalar that must be finite and > 0.
pub(crate) fn check_positive(value: f64, name: &'static str) -> Result<()> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        Err(invalid(
            name,
            format!("must be finite and > 0, got {value}"),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn extent_counts_nonfinite_rows_and_boxes_the_rest() {
        let mut pts: Vec<Point> = (0..40_000)
            .map(|i| [i as f64, -(i as f64), 0.5 * i as f64])
            .collect();
        pts[7] = [f64::NAN, 0.0, 0.0];
        pts[39_999] = [0.0, f64::INFINITY, 0.0];
        pts[100] = [1.0, 2.0, f64::NEG_INFINITY];
        let e = extent(&pts);
        assert_eq!(e.nonfinite, 3);
        assert_eq!(e.min, [0.0, -39_998.0, 0.0]);
        assert_eq!(e.max, [39_998.0, 0.0, 0.5 * 39_998.0]);
        let none = extent(&[]);
        assert_eq!(none.nonfinite, 0);
        assert!(none.min[0] > none.max[0]);
        assert_eq!(extent(&[[f64::NAN; 3]]).nonfinite, 1);
    }
}
