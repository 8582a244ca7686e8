//! Run-time instruction-set dispatch: the one place where the core calls
//! `#[target_feature]` code.
//!
//! Every SIMD kernel is written once, as plain Rust the compiler vectorises, behind the
//! [`Kernel`] trait; [`run`] compiles it three times on x86-64 (baseline SSE2, AVX2 + FMA,
//! AVX-512 F/DQ + FMA; both wide ones with POPCNT) and calls the widest build the running
//! CPU supports, so one wheel runs everywhere and uses the wide units where they exist. The
//! level is detected once per process ([`detected`]); the kernels' entry points also take
//! it explicitly, so that tests can run each kernel at every level the CPU has.

use std::sync::OnceLock;

/// An instruction-set level the kernels are compiled for (ordered: each includes the one
/// before).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Isa {
    /// The portable build (SSE2 on x86-64); multiply and add stay separate roundings.
    Baseline,
    /// AVX2 with FMA.
    Avx2,
    /// AVX-512 (F and DQ) with FMA.
    Avx512,
}

impl Isa {
    /// Every level, narrowest first.
    pub const ALL: [Isa; 3] = [Isa::Baseline, Isa::Avx2, Isa::Avx512];

    /// The level's name as the Python side reports it: "baseline", "avx2" or "avx512".
    pub fn name(self) -> &'static str {
        match self {
            Isa::Baseline => "baseline",
            Isa::Avx2 => "avx2",
            Isa::Avx512 => "avx512",
        }
    }

    /// Whether the running CPU supports this level.
    pub fn supported(self) -> bool {
        self <= detected()
    }
}

/// The widest level the running CPU supports, detected on the first call.
pub fn detected() -> Isa {
    static LEVEL: OnceLock<Isa> = OnceLock::new();
    *LEVEL.get_or_init(detect)
}

fn detect() -> Isa {
    #[cfg(target_arch = "x86_64")]
    {
        // (POPCNT: every CPU with AVX2 has it, but `avx2` does not imply it for the compiler,
        // which would otherwise count bits in a dozen instructions.)
        let popcnt = is_x86_feature_detected!("popcnt");
        if is_x86_feature_detected!("avx512f")
            && is_x86_feature_detected!("avx512dq")
            && is_x86_feature_detected!("avx2")
            && is_x86_feature_detected!("fma")
            && popcnt
        {
            return Isa::Avx512;
        }
        if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") && popcnt {
            return Isa::Avx2;
        }
    }
    Isa::Baseline
}

/// A kernel written once for every level: `run::<FMA>` is its body, with fused
/// multiply-adds where `FMA` (the AVX2 and AVX-512 builds) and separate roundings where
/// not. Implementations mark `run` `#[inline(always)]` (and everything it calls on the hot
/// path), so that the whole body is compiled inside each `#[target_feature]` wrapper below.
pub(crate) trait Kernel {
    type Output;
    fn run<const FMA: bool>(self) -> Self::Output;
}

/// Runs `kernel` compiled for `level`, or for the widest level the CPU supports if that is
/// narrower (so any level may be asked for).
#[inline]
pub(crate) fn run<K: Kernel>(level: Isa, kernel: K) -> K::Output {
    match level.min(detected()) {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: `detected()` returned Avx512 (or wider) only after `is_x86_feature_detected!`
        // found avx512f, avx512dq, avx2, fma and popcnt on this CPU: exactly the features
        // `avx512` enables.
        Isa::Avx512 => unsafe { avx512(kernel) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: `detected()` returned Avx2 or wider only after `is_x86_feature_detected!`
        // found avx2, fma and popcnt on this CPU: the features `avx2` enables.
        Isa::Avx2 => unsafe { avx2(kernel) },
        _ => kernel.run::<false>(),
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512dq,avx2,fma,popcnt")]
fn avx512<K: Kernel>(kernel: K) -> K::Output {
    kernel.run::<true>()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma,popcnt")]
fn avx2<K: Kernel>(kernel: K) -> K::Output {
    kernel.run::<true>()
}

/// The levels this CPU supports, narrowest first (for tests that run a kernel at each).
#[cfg(test)]
pub(crate) fn supported_levels() -> Vec<Isa> {
    Isa::ALL.into_iter().filter(|l| l.supported()).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    struct Probe(f64, f64, f64);
    impl Kernel for Probe {
        type Output = (f64, bool);
        #[inline(always)]
        fn run<const FMA: bool>(self) -> (f64, bool) {
            let v = if FMA {
                self.0.mul_add(self.1, self.2)
            } else {
                self.0 * self.1 + self.2
            };
            (v, FMA)
        }
    }

    #[test]
    fn levels_are_ordered_and_detected_once() {
        assert!(Isa::Baseline < Isa::Avx2 && Isa::Avx2 < Isa::Avx512);
        assert_eq!(detected(), detected());
        assert!(Isa::Baseline.supported());
        assert_eq!(supported_levels()[0], Isa::Baseline);
        assert_eq!(*supported_levels().last().unwrap(), detected());
    }

    #[test]
    fn run_picks_the_build_of_the_level_asked_for_or_narrower() {
        // (1 + 2^-30)^2 less its rounding: fused, the 2^-60 term survives; unfused, 0.
        let a = 1.0 + 2f64.powi(-30);
        let c = -(a * a);
        for level in Isa::ALL {
            let (v, fma) = run(level, Probe(a, a, c));
            let wide = level.min(detected()) > Isa::Baseline;
            assert_eq!(fma, wide, "{level:?}");
            assert_eq!(v != 0.0, wide, "{level:?}: {v}");
        }
    }
}
