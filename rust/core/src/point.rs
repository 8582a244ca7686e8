//! The core's point type.

/// A point: x, y, z in metres (the caller's frame).
pub type Point = [f64; 3];
