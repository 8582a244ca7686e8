//! The lane arithmetic of the vectorised kernels: a multiply-add that is fused in the FMA
//! builds and two roundings in the baseline one (see [`crate::isa`]), and branch-free
//! polynomial exponentials the compiler vectorises, in f64 and f32.

use std::ops::{Add, Mul, Sub};

/// a * b + c: fused (one rounding) when `FMA`, else two roundings.
#[inline(always)]
pub(crate) fn madd<const FMA: bool>(a: f64, b: f64, c: f64) -> f64 {
    if FMA {
        a.mul_add(b, c)
    } else {
        a * b + c
    }
}

/// [`madd`] in f32.
#[inline(always)]
pub(crate) fn madd32<const FMA: bool>(a: f32, b: f32, c: f32) -> f32 {
    if FMA {
        a.mul_add(b, c)
    } else {
        a * b + c
    }
}

const LOG2E: f64 = std::f64::consts::LOG2_E;
/// ln 2 in two parts (Cody-Waite): n * LN2_HI is exact for |n| < 2^11.
const LN2_HI: f64 = 6.931_471_803_691_238e-1;
const LN2_LO: f64 = 1.908_214_929_270_587_7e-10;

/// exp(r) for |r| <= ln2 / 2: the Taylor series to degree 12 (truncation below 2e-16
/// relative).
#[inline(always)]
fn exp_taylor<const FMA: bool>(r: f64) -> f64 {
    let mut p = 1.0 / 479_001_600.0;
    p = madd::<FMA>(p, r, 1.0 / 39_916_800.0);
    p = madd::<FMA>(p, r, 1.0 / 3_628_800.0);
    p = madd::<FMA>(p, r, 1.0 / 362_880.0);
    p = madd::<FMA>(p, r, 1.0 / 40_320.0);
    p = madd::<FMA>(p, r, 1.0 / 5_040.0);
    p = madd::<FMA>(p, r, 1.0 / 720.0);
    p = madd::<FMA>(p, r, 1.0 / 120.0);
    p = madd::<FMA>(p, r, 1.0 / 24.0);
    p = madd::<FMA>(p, r, 1.0 / 6.0);
    p = madd::<FMA>(p, r, 0.5);
    p = madd::<FMA>(p, r, 1.0);
    madd::<FMA>(p, r, 1.0)
}

/// exp(x) for x <= 0, to a few ulp; arguments below -708 give about 3e-308 (invisible
/// next to a density >= 1). Branch-free so that it vectorises.
#[inline(always)]
pub(crate) fn exp_neg<const FMA: bool>(x: f64) -> f64 {
    const SHIFT: f64 = 6755399441055744.0; // 1.5 * 2^52: adding it rounds to an integer
    let x = if x < -708.0 { -708.0 } else { x };
    let t = madd::<FMA>(x, LOG2E, SHIFT);
    let n = t - SHIFT;
    let r = madd::<FMA>(-n, LN2_LO, madd::<FMA>(-n, LN2_HI, x));
    let p = exp_taylor::<FMA>(r);
    // 2^n from the integer sitting in t's low mantissa bits (n is in -1022 ..= 0).
    let n_int = (t.to_bits() as i64).wrapping_sub(SHIFT.to_bits() as i64);
    let scale = f64::from_bits((n_int.wrapping_add(1023) as u64) << 52);
    p * scale
}

/// exp(-e) for e >= 0, as the exact kernel needs it: [`exp_neg`] rearranged to save two of
/// its ~26 vector operations. The argument is not negated (the reduction forms -r, whose
/// sign the compiler folds into the polynomial's FMAs), and the rounding shift carries the
/// exponent bias, so t's low bits shifted into the exponent field are 2^n as they stand.
/// The same accuracy as exp_neg (at an exact tie n may round the other way; r is then
/// still within ln2 / 2).
#[inline(always)]
pub(crate) fn exp_minus<const FMA: bool>(e: f64) -> f64 {
    // 1.5 * 2^52 + 1023: adding it rounds to an integer, which the low mantissa bits hold
    // as n + 1023.
    const SHIFT: f64 = 6755399441055744.0 + 1023.0;
    let e = if e > 708.0 { 708.0 } else { e };
    let t = madd::<FMA>(e, -LOG2E, SHIFT);
    let n = t - SHIFT; // round(-e log2 e), in -1022 ..= 0
    let r = -madd::<FMA>(n, LN2_LO, madd::<FMA>(n, LN2_HI, e)); // -e - n ln2
                                                                // n + 1023 is in 1 ..= 1023: shifted left by 52 it is the exponent field of 2^n, and
                                                                // every higher bit of t falls off the end.
    let scale = f64::from_bits(t.to_bits() << 52);
    exp_taylor::<FMA>(r) * scale
}

/// exp(-e) for e >= 0 in f32, to about 2 ulp; arguments above 87 give about 1.6e-38. The
/// form of [`exp_minus`]: the argument is not negated and the shift carries the exponent
/// bias.
#[inline(always)]
pub(crate) fn exp_minus32<const FMA: bool>(e: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const SHIFT: f32 = 12_582_912.0 + 127.0; // 1.5 * 2^23 + the exponent bias
    const LN2_HI: f32 = 355.0 / 512.0; // 0.693359375, exact
    const LN2_LO: f32 = -2.121_944_4e-4;
    let e = if e > 87.0 { 87.0 } else { e };
    let t = madd32::<FMA>(e, -LOG2E, SHIFT);
    let n = t - SHIFT; // round(-e log2 e), in -126 ..= 0
    let r = -madd32::<FMA>(n, LN2_LO, madd32::<FMA>(n, LN2_HI, e)); // -e - n ln2
                                                                    // Taylor series to degree 7 on |r| <= ln2 / 2: truncation below 6e-9 relative.
    let mut p = 1.0 / 5040.0;
    p = madd32::<FMA>(p, r, 1.0 / 720.0);
    p = madd32::<FMA>(p, r, 1.0 / 120.0);
    p = madd32::<FMA>(p, r, 1.0 / 24.0);
    p = madd32::<FMA>(p, r, 1.0 / 6.0);
    p = madd32::<FMA>(p, r, 0.5);
    p = madd32::<FMA>(p, r, 1.0);
    p = madd32::<FMA>(p, r, 1.0);
    // n + 127 is in 1 ..= 127, in t's low bits: shifted by 23 it is the exponent of 2^n.
    let scale = f32::from_bits(t.to_bits() << 23);
    p * scale
}

/// Sum of the lanes, pairwise in a fixed order (halving the width each step).
#[inline(always)]
pub(crate) fn lane_sum<T: Copy + Add<Output = T>, const K: usize>(mut v: [T; K]) -> T {
    let mut k = K;
    while k > 1 {
        k /= 2;
        for l in 0..k {
            v[l] = v[l] + v[l + k];
        }
    }
    v[0]
}

/// A floating-point lane type of the exact kernel: its multiply-add, its exp(-e), and how
/// its sums join the f64 totals.
pub(crate) trait Lane:
    Copy + Default + Add<Output = Self> + Sub<Output = Self> + Mul<Output = Self> + Send + Sync
{
    /// a * b + c, fused when `FMA`.
    fn madd<const FMA: bool>(a: Self, b: Self, c: Self) -> Self;
    /// exp(-e) for e >= 0.
    fn exp_minus<const FMA: bool>(e: Self) -> Self;
    fn to_f64(self) -> f64;
}

impl Lane for f64 {
    #[inline(always)]
    fn madd<const FMA: bool>(a: f64, b: f64, c: f64) -> f64 {
        madd::<FMA>(a, b, c)
    }
    #[inline(always)]
    fn exp_minus<const FMA: bool>(e: f64) -> f64 {
        exp_minus::<FMA>(e)
    }
    #[inline(always)]
    fn to_f64(self) -> f64 {
        self
    }
}

impl Lane for f32 {
    #[inline(always)]
    fn madd<const FMA: bool>(a: f32, b: f32, c: f32) -> f32 {
        madd32::<FMA>(a, b, c)
    }
    #[inline(always)]
    fn exp_minus<const FMA: bool>(e: f32) -> f32 {
        exp_minus32::<FMA>(e)
    }
    #[inline(always)]
    fn to_f64(self) -> f64 {
        self as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_is_accurate() {
        let mut x: f64 = 0.0;
        while x > -707.0 {
            let want = x.exp();
            for got in [
                exp_neg::<false>(x),
                exp_neg::<true>(x),
                exp_minus::<false>(-x),
                exp_minus::<true>(-x),
            ] {
                assert!(
                    (got - want).abs() <= 4e-16 * want,
                    "exp({x}) = {got}, want {want}"
                );
            }
            x -= 0.0137;
        }
        assert!(exp_neg::<false>(-1e300) < 1e-307);
        assert!(exp_minus::<true>(1e300) < 1e-307 && exp_minus::<true>(1e300) > 0.0);
        let mut y: f32 = 0.0;
        while y > -86.0 {
            let want = (y as f64).exp();
            for got in [exp_minus32::<false>(-y), exp_minus32::<true>(-y)] {
                assert!(
                    (got as f64 - want).abs() <= 4e-7 * want,
                    "exp32({y}) = {got}, want {want}"
                );
            }
            y -= 0.0137;
        }
        assert!(exp_minus32::<true>(1e36) < 1e-37 && exp_minus32::<true>(1e36) > 0.0);
        assert_eq!(exp_neg::<false>(0.0), 1.0);
        assert_eq!(exp_minus::<true>(0.0), 1.0);
        assert_eq!(exp_minus32::<true>(0.0), 1.0);
    }

    #[test]
    fn lane_sum_is_pairwise() {
        // (v0 + v2) + (v1 + v3): 1e16 + 1 rounds to 1e16 and -1e16 + 1 to -1e16, so 0
        // (left to right it would be 2).
        assert_eq!(lane_sum([1e16, -1e16, 1.0, 1.0]), 0.0);
        assert_eq!(lane_sum([1.0f64, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0]), 36.0);
    }
}
