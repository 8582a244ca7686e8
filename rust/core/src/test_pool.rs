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
