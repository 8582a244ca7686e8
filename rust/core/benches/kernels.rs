//! Rust-side micro-benchmarks of the fruitcluster core kernels, plus a measured FMA peak.
//!
//! A plain `harness = false` bench: std::time only, no extra dev-dependencies.
//!
//!     cargo bench -p fruitcluster-core --bench kernels            # everything
//!     cargo bench -p fruitcluster-core --bench kernels -- fma     # only the FMA probe
//!     cargo bench -p fruitcluster-core --bench kernels -- kernels # only the kernels
//!
//! Every figure is printed as a human line and as one `BENCH {json}` line, which
//! benches/run.py parses (the FMA probe gives the stated hardware limit of the exact density).

use std::hint::black_box;
use std::time::Instant;

// ------------------------------------------------------------------------------ FMA probe
/// Independent FMA chains per thread: FMA latency (4 cycles) x 2 ports needs >= 8 in flight.
const CHAINS: usize = 16;

#[cfg(target_arch = "x86_64")]
mod probe {
    use super::CHAINS;
    use std::arch::x86_64::*;

    /// `iters` rounds of CHAINS independent 512-bit float32 FMAs. Returns a value that
    /// depends on every chain so nothing is optimised away.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn fma512_f32(iters: u64) -> f32 {
        let a = _mm512_set1_ps(0.999_999);
        let b = _mm512_set1_ps(1e-7);
        let mut acc = [_mm512_set1_ps(1.0); CHAINS];
        for _ in 0..iters {
            for v in acc.iter_mut() {
                *v = _mm512_fmadd_ps(*v, a, b);
            }
        }
        let mut s = _mm512_setzero_ps();
        for v in acc {
            s = _mm512_add_ps(s, v);
        }
        _mm512_reduce_add_ps(s)
    }

    #[target_feature(enable = "avx512f")]
    pub unsafe fn fma512_f64(iters: u64) -> f64 {
        let a = _mm512_set1_pd(0.999_999);
        let b = _mm512_set1_pd(1e-7);
        let mut acc = [_mm512_set1_pd(1.0); CHAINS];
        for _ in 0..iters {
            for v in acc.iter_mut() {
                *v = _mm512_fmadd_pd(*v, a, b);
            }
        }
        let mut s = _mm512_setzero_pd();
        for v in acc {
            s = _mm512_add_pd(s, v);
        }
        _mm512_reduce_add_pd(s)
    }

    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn fma256_f32(iters: u64) -> f32 {
        let a = _mm256_set1_ps(0.999_999);
        let b = _mm256_set1_ps(1e-7);
        let mut acc = [_mm256_set1_ps(1.0); CHAINS];
        for _ in 0..iters {
            for v in acc.iter_mut() {
                *v = _mm256_fmadd_ps(*v, a, b);
            }
        }
        let mut s = _mm256_setzero_ps();
        for v in acc {
            s = _mm256_add_ps(s, v);
        }
        let mut out = [0f32; 8];
        _mm256_storeu_ps(out.as_mut_ptr(), s);
        out.iter().sum()
    }
}

/// FMA instructions per second summed over `threads` threads, each running `iters` rounds.
fn fma_rate(kind: &str, threads: usize, iters: u64) -> Option<f64> {
    #[cfg(target_arch = "x86_64")]
    {
        let ok = match kind {
            "avx512_f32" | "avx512_f64" => is_x86_feature_detected!("avx512f"),
            "avx2_f32" => is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma"),
            _ => false,
        };
        if !ok {
            return None;
        }
        let run = move || -> f64 {
            // SAFETY: the CPU feature each function needs was detected above.
            unsafe {
                match kind {
                    "avx512_f32" => probe::fma512_f32(black_box(iters)) as f64,
                    "avx512_f64" => probe::fma512_f64(black_box(iters)),
                    _ => probe::fma256_f32(black_box(iters)) as f64,
                }
            }
        };
        run(); // warm up: wake the vector units, settle the clock
        let t0 = Instant::now();
        std::thread::scope(|s| {
            let hs: Vec<_> = (0..threads).map(|_| s.spawn(run)).collect();
            for h in hs {
                black_box(h.join().unwrap());
            }
        });
        let dt = t0.elapsed().as_secs_f64();
        Some((threads as u64 * iters * CHAINS as u64) as f64 / dt)
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (kind, threads, iters);
        None
    }
}

fn best_of(n: usize, mut f: impl FnMut() -> Option<f64>) -> Option<f64> {
    let mut best: Option<f64> = None;
    for _ in 0..n {
        let v = f()?;
        best = Some(best.map_or(v, |b: f64| b.max(v)));
    }
    best
}

fn fma_probe() {
    let all = std::thread::available_parallelism().map_or(1, |n| n.get());
    let iters = 20_000_000u64; // ~0.1 s per run at ~3 GHz, 2 FMA/cycle
    for kind in ["avx512_f32", "avx512_f64", "avx2_f32"] {
        for threads in [1, all] {
            match best_of(7, || fma_rate(kind, threads, iters)) {
                Some(r) => {
                    println!("fma probe {kind:>10} threads={threads}: {:.3e} FMA instr/s ({:.2} per ns)", r, r / 1e9);
                    println!(
                        "BENCH {{\"bench\":\"fma_probe\",\"kind\":\"{kind}\",\"threads\":{threads},\"fma_instr_per_s\":{r:.6e}}}"
                    );
                }
                None => println!("fma probe {kind:>10}: not supported on this CPU"),
            }
        }
    }
}

// ------------------------------------------------------------------------------ kernels
fn kernels() {
    println!("kernel benches: waiting for the core's public API");
}

fn main() {
    // `cargo bench` passes `--bench`; any other argument selects a group.
    let args: Vec<String> = std::env::args().skip(1).filter(|a| !a.starts_with("--")).collect();
    let want = |g: &str| args.is_empty() || args.iter().any(|a| a == g);
    if want("fma") {
        fma_probe();
    }
    if want("kernels") {
        kernels();
    }
}
