//! Errors of the core kernels. The Python binding maps `InvalidArgument` to `ValueError`
//! (the message starts with the argument's name) and `Interrupted` to the pending Python
//! exception (normally `KeyboardInterrupt`).

use rayon::prelude::*;
use std::fmt;

/// Everything a kernel can refuse.
#[derive(Debug, Clone, PartialEq)]
pub enum Error {
    /// An argument is outside what the kernel accepts; `name` is the argument's name.
    InvalidArgument { name: &'static str, message: String },
    /// The caller's interrupt check asked the kernel to stop.
    Interrupted,
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Error::InvalidArgument { name, message } => write!(f, "{name}: {message}"),
            Error::Interrupted => write!(f, "interrupted"),
        }
    }
}

impl std::error::Error for Error {}

/// Shorthand for the kernels' results.
pub type Result<T> = std::result::Result<T, Error>;

pub(crate) fn invalid(name: &'static str, message: impl Into<String>) -> Error {
    Error::InvalidArgument {
        name,
        message: message.into(),
    }
}

/// A point in metres.
pub type Point = [f64; 3];

/// Checks that every coordinate is finite.
pub fn check_finite(points: &[Point], name: &'static str) -> Result<()> {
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
pub fn check_radii(radii: [f64; 3], name: &'static str) -> Result<()> {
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
pub fn check_positive(value: f64, name: &'static str) -> Result<()> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        Err(invalid(
            name,
            format!("must be finite and > 0, got {value}"),
        ))
    }
}

/// An interrupt check: called now and then on the calling thread; `true` means stop.
pub type Interrupt<'a> = &'a dyn Fn() -> bool;

/// An interrupt check that never stops.
pub fn never() -> bool {
    false
}
