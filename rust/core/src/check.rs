//! The argument checks the kernels share: each refusal is an
//! [`Error::InvalidArgument`](crate::Error::InvalidArgument) naming the argument.

use crate::error::{invalid, Result};
use crate::point::Point;
use rayon::prelude::*;

/// Checks that every coordinate is finite.
pub(crate) fn check_finite(points: &[Point], name: &'static str) -> Result<()> {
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
