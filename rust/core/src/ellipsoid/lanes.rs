//! The arithmetic the model is written in, once for a single point (`f64`) and once for
//! [`LANES`] points side by side ([`F4`], which the compiler turns into vector
//! instructions). Every operation is the same IEEE operation lane by lane (no fused
//! multiply-adds, no reciprocal approximations), so a lane's result is the scalar one bit for
//! bit at every instruction-set level.

use std::ops::{Add, Div, Mul, Neg, Sub};

/// Points per lane vector.
pub(super) const LANES: usize = 4;

/// A real number, or [`LANES`] of them.
pub(super) trait Real:
    Copy
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
    + Div<Output = Self>
    + Neg<Output = Self>
{
    /// A truth value per lane.
    type Mask: Copy;
    fn splat(x: f64) -> Self;
    fn sqrt(self) -> Self;
    fn abs(self) -> Self;
    /// `self <= o` (false for NaN).
    fn le(self, o: Self) -> Self::Mask;
    fn is_nan(self) -> Self::Mask;
    fn is_finite(self) -> Self::Mask;
    fn or(a: Self::Mask, b: Self::Mask) -> Self::Mask;
    fn and(a: Self::Mask, b: Self::Mask) -> Self::Mask;
    fn not(a: Self::Mask) -> Self::Mask;
    /// `a` where `m`, else `b`.
    fn select(m: Self::Mask, a: Self, b: Self) -> Self;
}

impl Real for f64 {
    type Mask = bool;
    #[inline(always)]
    fn splat(x: f64) -> f64 {
        x
    }
    #[inline(always)]
    fn sqrt(self) -> f64 {
        f64::sqrt(self)
    }
    #[inline(always)]
    fn abs(self) -> f64 {
        f64::abs(self)
    }
    #[inline(always)]
    fn le(self, o: f64) -> bool {
        self <= o
    }
    #[inline(always)]
    fn is_nan(self) -> bool {
        f64::is_nan(self)
    }
    #[inline(always)]
    fn is_finite(self) -> bool {
        f64::is_finite(self)
    }
    #[inline(always)]
    fn or(a: bool, b: bool) -> bool {
        a | b
    }
    #[inline(always)]
    fn and(a: bool, b: bool) -> bool {
        a & b
    }
    #[inline(always)]
    fn not(a: bool) -> bool {
        !a
    }
    #[inline(always)]
    fn select(m: bool, a: f64, b: f64) -> f64 {
        if m {
            a
        } else {
            b
        }
    }
}

/// [`LANES`] f64 lanes.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(super) struct F4(pub [f64; LANES]);

macro_rules! lanewise {
    ($tr:ident, $f:ident, $op:tt) => {
        impl $tr for F4 {
            type Output = F4;
            #[inline(always)]
            fn $f(self, o: F4) -> F4 {
                let (a, b) = (self.0, o.0);
                F4([a[0] $op b[0], a[1] $op b[1], a[2] $op b[2], a[3] $op b[3]])
            }
        }
    };
}
lanewise!(Add, add, +);
lanewise!(Sub, sub, -);
lanewise!(Mul, mul, *);
lanewise!(Div, div, /);

impl Neg for F4 {
    type Output = F4;
    #[inline(always)]
    fn neg(self) -> F4 {
        F4(self.0.map(|x| -x))
    }
}

impl Real for F4 {
    type Mask = [bool; LANES];
    #[inline(always)]
    fn splat(x: f64) -> F4 {
        F4([x; LANES])
    }
    #[inline(always)]
    fn sqrt(self) -> F4 {
        F4(self.0.map(f64::sqrt))
    }
    #[inline(always)]
    fn abs(self) -> F4 {
        F4(self.0.map(f64::abs))
    }
    #[inline(always)]
    fn le(self, o: F4) -> [bool; LANES] {
        let (a, b) = (self.0, o.0);
        [a[0] <= b[0], a[1] <= b[1], a[2] <= b[2], a[3] <= b[3]]
    }
    #[inline(always)]
    fn is_nan(self) -> [bool; LANES] {
        self.0.map(f64::is_nan)
    }
    #[inline(always)]
    fn is_finite(self) -> [bool; LANES] {
        self.0.map(f64::is_finite)
    }
    #[inline(always)]
    fn or(a: [bool; LANES], b: [bool; LANES]) -> [bool; LANES] {
        [a[0] | b[0], a[1] | b[1], a[2] | b[2], a[3] | b[3]]
    }
    #[inline(always)]
    fn and(a: [bool; LANES], b: [bool; LANES]) -> [bool; LANES] {
        [a[0] & b[0], a[1] & b[1], a[2] & b[2], a[3] & b[3]]
    }
    #[inline(always)]
    fn not(a: [bool; LANES]) -> [bool; LANES] {
        a.map(|x| !x)
    }
    #[inline(always)]
    fn select(m: [bool; LANES], a: F4, b: F4) -> F4 {
        let (x, y) = (a.0, b.0);
        F4([
            if m[0] { x[0] } else { y[0] },
            if m[1] { x[1] } else { y[1] },
            if m[2] { x[2] } else { y[2] },
            if m[3] { x[3] } else { y[3] },
        ])
    }
}
