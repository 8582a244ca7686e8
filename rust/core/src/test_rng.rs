//! The small deterministic generator of the unit tests (xorshift64, 53-bit uniforms).

/// Uniforms in [0, 1) from the xorshift64 state `seed` (must not be 0).
pub(crate) fn uniform(seed: u64) -> impl FnMut() -> f64 {
    let mut s = seed;
    move || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        (s >> 11) as f64 / (1u64 << 53) as f64
    }
}
