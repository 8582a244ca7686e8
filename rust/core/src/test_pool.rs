//! The unit tests' way to run a kernel on a rayon pool of a given size (for the checks that
//! its bits do not depend on the thread count).

/// `f` run inside a fresh rayon pool of `threads` threads.
pub(crate) fn with_threads<T: Send>(threads: usize, f: impl FnOnce() -> T + Send) -> T {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .expect("a rayon pool for the test")
        .install(f)
}

/// Asserts that `run` gives the same bits on a pool of one thread as on each of `threads`.
pub(crate) fn assert_same_bits(threads: &[usize], run: impl Fn() -> Vec<f64> + Sync) {
    let one = with_threads(1, &run);
    for &n in threads {
        let other = with_threads(n, &run);
        assert!(
            one.len() == other.len()
                && one
                    .iter()
                    .zip(&other)
                    .all(|(a, b)| a.to_bits() == b.to_bits()),
            "{n} threads"
        );
    }
}
