//! Rust-side micro-benchmarks of the fruitcluster core kernels, plus a measured FMA peak.
//!
//! A plain `harness = false` bench: std::time only, no extra dev-dependencies.
//!
//!     cargo bench -p fruitcluster-core --bench kernels            # everything
//!     cargo bench -p fruitcluster-core --bench kernels -- fma     # only the FMA probe
//!     cargo bench -p fruitcluster-core --bench kernels -- kernels # only the kernels
//!     FC_BENCH_MAX_N=1e7 cargo bench ...                          # kernels up to 1e7 (default 1e6)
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
use fruitcluster_core::{density, knn_mean_distance, never, remove_outliers, subtractive_clustering, voxel_downsample, Params, Point};

/// xorshift64*: a small deterministic generator so the bench needs no dependency.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }
    /// Uniform in [0, 1).
    fn uniform(&mut self) -> f64 {
        (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }
    /// Standard normal (Box-Muller).
    fn normal(&mut self) -> f64 {
        let u = self.uniform().max(1e-300);
        (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * self.uniform()).cos()
    }
}

/// A plant-row-like cloud of n points (metres): per 1.2e5 points one plant, 0.45 m along x,
/// with 4 fruit hemispheres (r 3.5-5 cm) and 30 leaf discs (r 3-8 cm), 1 mm noise, 1 %
/// uniform outliers; in scanner order (0.5 m frames along x, 2 mm rows in y, x in a row).
/// The same surface density at every n, like benches/run.py's fallback scene.
fn plant_row(n: usize, seed: u64) -> Vec<Point> {
    let mut rng = Rng(seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1);
    let plants = ((n as f64 / 120_000.0).round() as usize).max(1);
    struct Part {
        c: Point,
        r: f64,
        fruit: bool,
        u: Point,
        v: Point,
    }
    let mut parts = Vec::new();
    for p in 0..plants {
        let x0 = 0.45 * p as f64;
        for i in 0..34 {
            let fruit = i < 4;
            let c = [x0 + (rng.uniform() - 0.5) * 0.3, 0.2 + rng.uniform() * 0.9, 0.9 + rng.uniform() * 0.3];
            let r = if fruit { 0.035 + rng.uniform() * 0.015 } else { 0.03 + rng.uniform() * 0.05 };
            // an orthonormal pair spanning the leaf plane
            let a = [rng.normal(), rng.normal(), rng.normal()];
            let na = (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt();
            let u = a.map(|v| v / na);
            let t = if u[0].abs() < 0.9 { [1.0, 0.0, 0.0] } else { [0.0, 1.0, 0.0] };
            let w = [u[1] * t[2] - u[2] * t[1], u[2] * t[0] - u[0] * t[2], u[0] * t[1] - u[1] * t[0]];
            let nw = (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]).sqrt();
            let v = w.map(|x| x / nw);
            parts.push(Part { c, r, fruit, u, v });
        }
    }
    let area: Vec<f64> = parts.iter().map(|p| if p.fruit { 2.0 } else { 1.0 } * std::f64::consts::PI * p.r * p.r).collect();
    let total: f64 = area.iter().sum();
    let n_out = n / 100;
    let mut pts: Vec<Point> = Vec::with_capacity(n);
    let mut cum = 0.0;
    for (part, a) in parts.iter().zip(&area) {
        cum += a / total;
        let upto = ((n - n_out) as f64 * cum).round() as usize;
        while pts.len() < upto.min(n - n_out) {
            let noise = 0.001 * rng.normal();
            if part.fruit {
                let d = [rng.normal(), rng.normal(), -rng.normal().abs()];
                let nd = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt().max(1e-12);
                let s = (part.r + noise) / nd;
                pts.push([part.c[0] + d[0] * s, part.c[1] + d[1] * s, part.c[2] + d[2] * s]);
            } else {
                let rad = part.r * rng.uniform().sqrt();
                let ang = std::f64::consts::TAU * rng.uniform();
                let (a, b) = (rad * ang.cos(), rad * ang.sin());
                let nrm = [part.u[1] * part.v[2] - part.u[2] * part.v[1], part.u[2] * part.v[0] - part.u[0] * part.v[2], part.u[0] * part.v[1] - part.u[1] * part.v[0]];
                pts.push(std::array::from_fn(|k| part.c[k] + a * part.u[k] + b * part.v[k] + noise * nrm[k]));
            }
        }
    }
    let xmax = 0.45 * plants as f64;
    while pts.len() < n {
        pts.push([-0.2 + rng.uniform() * (xmax + 0.2), rng.uniform() * 1.3, 0.8 + rng.uniform() * 0.5]);
    }
    let key = |p: &Point| ((p[0] / 0.5).floor() as i64, (p[1] / 0.002).floor() as i64);
    pts.sort_by(|a, b| key(a).cmp(&key(b)).then(a[0].total_cmp(&b[0])));
    pts
}

/// Median of `rounds` timed calls (after one untimed warm-up), stopping early past `budget` s.
fn time_it<T>(rounds: usize, budget: f64, mut f: impl FnMut() -> T) -> (f64, usize) {
    black_box(f());
    let start = Instant::now();
    let mut ts = Vec::with_capacity(rounds);
    for _ in 0..rounds {
        let t0 = Instant::now();
        black_box(f());
        ts.push(t0.elapsed().as_secs_f64());
        if start.elapsed().as_secs_f64() > budget {
            break;
        }
    }
    ts.sort_by(f64::total_cmp);
    (ts[ts.len() / 2], ts.len())
}

fn report(bench: &str, n: usize, secs: f64, rounds: usize, extra: &str) {
    println!("{bench:>24} N={n:>9}: {:>10.3} ms (median of {rounds}){}", secs * 1e3, if extra.is_empty() { String::new() } else { format!("  {extra}") });
    println!("BENCH {{\"bench\":\"{bench}\",\"n\":{n},\"median_s\":{secs:.6e},\"rounds\":{rounds}}}");
}

fn kernels() {
    let max_n: usize = std::env::var("FC_BENCH_MAX_N").ok().and_then(|v| v.parse::<f64>().ok()).map_or(1_000_000, |v| v as usize);
    let budget = 5.0;
    let ra = [0.02; 3];
    println!("threads: {}, exact kernel: {:?}", rayon::current_num_threads(), fruitcluster_core::exact::kernel());
    for n in [2_000usize, 5_000, 20_000] {
        let pts = plant_row(n, 1);
        let (t, r) = time_it(5, budget, || density(&pts, ra, None, &never).unwrap());
        let pairs = (n * n) as f64 / t;
        report("density_exact_f64", n, t, r, &format!("{pairs:.3e} pairs/s"));
    }
    let mut n = 10_000usize;
    while n <= max_n {
        let pts = plant_row(n, 1);
        let (t, r) = time_it(5, budget, || knn_mean_distance(&pts, 16, &never).unwrap());
        report("knn_mean_distance_k16", n, t, r, "");
        let (t, r) = time_it(5, budget, || remove_outliers(&pts, 16, 0.6, true, &never).unwrap());
        report("remove_outliers_k16", n, t, r, "");
        let (t, r) = time_it(5, budget, || density(&pts, ra, Some(1.0), &never).unwrap());
        report("density_truncated", n, t, r, "");
        let params = Params::paper(0.15);
        let (t, r) = time_it(5, budget, || subtractive_clustering(&pts, &params, &never).unwrap());
        report("subtractive_clustering", n, t, r, "");
        let (t, r) = time_it(5, budget, || voxel_downsample(&pts, 0.004).unwrap());
        report("voxel_downsample", n, t, r, "");
        n *= 10;
    }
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
