//! Rust-side micro-benchmarks of the fruitcluster core kernels, plus a measured FMA peak.
//!
//! A plain `harness = false` bench: std::time only, no extra dev-dependencies.
//!
//!     cargo bench -p fruitcluster-core --bench kernels            # everything
//!     cargo bench -p fruitcluster-core --bench kernels -- fma     # only the FMA probe
//!     cargo bench -p fruitcluster-core --bench kernels -- kernels # only the kernels
//!     cargo bench -p fruitcluster-core --bench kernels -- roofline # a minimal AVX-512 exact density
//!     cargo bench -p fruitcluster-core --bench kernels -- ellipsoid # the fruit-body fit
//!     FC_BENCH_MAX_N=1e7 cargo bench ...                          # kernels up to 1e7 (default 1e6)
//!
//! Every figure is printed as a human line and as one `BENCH {json}` line, which
//! benches/run.py parses (the FMA probe gives the stated hardware limit of the exact density).

use std::hint::black_box;
use std::time::Instant;

// ------------------------------------------------------------------------------ FMA probe
/// Independent FMA chains per thread: FMA latency (4 cycles) x 2 ports needs >= 8 in flight.
const CHAINS: usize = 16;
/// The same for 256-bit vectors: AVX2 has 16 registers, so 16 chains plus the two operands
/// would spill to memory and measure the spills; 12 still cover latency x ports.
const CHAINS_256: usize = 12;

#[cfg(target_arch = "x86_64")]
mod probe {
    use super::{CHAINS, CHAINS_256};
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
        let mut acc = [_mm256_set1_ps(1.0); CHAINS_256];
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

    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn fma256_f64(iters: u64) -> f64 {
        let a = _mm256_set1_pd(0.999_999);
        let b = _mm256_set1_pd(1e-7);
        let mut acc = [_mm256_set1_pd(1.0); CHAINS_256];
        for _ in 0..iters {
            for v in acc.iter_mut() {
                *v = _mm256_fmadd_pd(*v, a, b);
            }
        }
        let mut s = _mm256_setzero_pd();
        for v in acc {
            s = _mm256_add_pd(s, v);
        }
        let mut out = [0f64; 4];
        _mm256_storeu_pd(out.as_mut_ptr(), s);
        out.iter().sum()
    }
}

/// FMA instructions per second summed over `threads` threads, each running `iters` rounds.
fn fma_rate(kind: &str, threads: usize, iters: u64) -> Option<f64> {
    #[cfg(target_arch = "x86_64")]
    {
        let ok = match kind {
            "avx512_f32" | "avx512_f64" => is_x86_feature_detected!("avx512f"),
            "avx2_f32" | "avx2_f64" => {
                is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma")
            }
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
                    "avx2_f32" => probe::fma256_f32(black_box(iters)) as f64,
                    _ => probe::fma256_f64(black_box(iters)),
                }
            }
        };
        let chains = if kind.starts_with("avx2") {
            CHAINS_256
        } else {
            CHAINS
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
        Some((threads as u64 * iters * chains as u64) as f64 / dt)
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
    for kind in ["avx512_f32", "avx512_f64", "avx2_f32", "avx2_f64"] {
        for threads in [1, all] {
            match best_of(7, || fma_rate(kind, threads, iters)) {
                Some(r) => {
                    println!(
                        "fma probe {kind:>10} threads={threads}: {:.3e} FMA instr/s ({:.2} per ns)",
                        r,
                        r / 1e9
                    );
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
use fruitcluster_core::{
    density, fit_ellipsoid, knn_mean_distance, never, remove_outliers, subtractive_clustering,
    voxel_downsample, EllipsoidParams, Params, Point, Precision,
};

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
            let c = [
                x0 + (rng.uniform() - 0.5) * 0.3,
                0.2 + rng.uniform() * 0.9,
                0.9 + rng.uniform() * 0.3,
            ];
            let r = if fruit {
                0.035 + rng.uniform() * 0.015
            } else {
                0.03 + rng.uniform() * 0.05
            };
            // an orthonormal pair spanning the leaf plane
            let a = [rng.normal(), rng.normal(), rng.normal()];
            let na = (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt();
            let u = a.map(|v| v / na);
            let t = if u[0].abs() < 0.9 {
                [1.0, 0.0, 0.0]
            } else {
                [0.0, 1.0, 0.0]
            };
            let w = [
                u[1] * t[2] - u[2] * t[1],
                u[2] * t[0] - u[0] * t[2],
                u[0] * t[1] - u[1] * t[0],
            ];
            let nw = (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]).sqrt();
            let v = w.map(|x| x / nw);
            parts.push(Part { c, r, fruit, u, v });
        }
    }
    let area: Vec<f64> = parts
        .iter()
        .map(|p| if p.fruit { 2.0 } else { 1.0 } * std::f64::consts::PI * p.r * p.r)
        .collect();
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
                pts.push([
                    part.c[0] + d[0] * s,
                    part.c[1] + d[1] * s,
                    part.c[2] + d[2] * s,
                ]);
            } else {
                let rad = part.r * rng.uniform().sqrt();
                let ang = std::f64::consts::TAU * rng.uniform();
                let (a, b) = (rad * ang.cos(), rad * ang.sin());
                let nrm = [
                    part.u[1] * part.v[2] - part.u[2] * part.v[1],
                    part.u[2] * part.v[0] - part.u[0] * part.v[2],
                    part.u[0] * part.v[1] - part.u[1] * part.v[0],
                ];
                pts.push(std::array::from_fn(|k| {
                    part.c[k] + a * part.u[k] + b * part.v[k] + noise * nrm[k]
                }));
            }
        }
    }
    let xmax = 0.45 * plants as f64;
    while pts.len() < n {
        pts.push([
            -0.2 + rng.uniform() * (xmax + 0.2),
            rng.uniform() * 1.3,
            0.8 + rng.uniform() * 0.5,
        ]);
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
    println!(
        "{bench:>24} N={n:>9}: {:>10.3} ms (median of {rounds}){}",
        secs * 1e3,
        if extra.is_empty() {
            String::new()
        } else {
            format!("  {extra}")
        }
    );
    println!(
        "BENCH {{\"bench\":\"{bench}\",\"n\":{n},\"median_s\":{secs:.6e},\"rounds\":{rounds}}}"
    );
}

fn kernels() {
    let max_n: usize = std::env::var("FC_BENCH_MAX_N")
        .ok()
        .and_then(|v| v.parse::<f64>().ok())
        .map_or(1_000_000, |v| v as usize);
    let budget = 5.0;
    let ra = [0.02; 3];
    println!(
        "threads: {}, exact kernel: {:?}",
        rayon::current_num_threads(),
        fruitcluster_core::isa::detected()
    );
    for n in [2_000usize, 5_000, 20_000] {
        let pts = plant_row(n, 1);
        let (t, r) = time_it(5, budget, || {
            density(&pts, ra, None, Precision::Double, &never).unwrap()
        });
        let pairs = (n * n) as f64 / t;
        report(
            "density_exact_f64",
            n,
            t,
            r,
            &format!("{pairs:.3e} pairs/s"),
        );
        let (t, r) = time_it(5, budget, || {
            density(&pts, ra, None, Precision::Single, &never).unwrap()
        });
        let pairs = (n * n) as f64 / t;
        report(
            "density_exact_f32",
            n,
            t,
            r,
            &format!("{pairs:.3e} pairs/s"),
        );
    }
    let mut n = 10_000usize;
    while n <= max_n {
        let pts = plant_row(n, 1);
        let (t, r) = time_it(5, budget, || knn_mean_distance(&pts, 16, &never).unwrap());
        report("knn_mean_distance_k16", n, t, r, "");
        let (t, r) = time_it(5, budget, || {
            remove_outliers(&pts, 16, 0.6, true, &never).unwrap()
        });
        report("remove_outliers_k16", n, t, r, "");
        let (t, r) = time_it(5, budget, || {
            density(&pts, ra, Some(1.0), Precision::Double, &never).unwrap()
        });
        report("density_truncated", n, t, r, "");
        let params = Params::paper(0.15);
        let (t, r) = time_it(5, budget, || {
            subtractive_clustering(&pts, &params, &never).unwrap()
        });
        report("subtractive_clustering", n, t, r, "");
        let (t, r) = time_it(5, budget, || voxel_downsample(&pts, 0.004).unwrap());
        report("voxel_downsample", n, t, r, "");
        n *= 10;
    }
}

// ------------------------------------------------------------------------------ ellipsoid
/// `count` fruit bodies as a camera sees them: an ellipsoid (main semi-axis 3-8 cm,
/// equatorial 2.5-4.5 cm) in a random orientation, the points of its half facing +z on a
/// jittered grid of the parameter sphere, 1 mm noise, 2 % outliers within 5 cm; 60-400
/// points each.
fn fruit_caps(count: usize, seed: u64) -> Vec<Vec<Point>> {
    let mut rng = Rng(seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1);
    (0..count)
        .map(|_| {
            let a = [
                0.03 + 0.05 * rng.uniform(),
                0.025 + 0.02 * rng.uniform(),
                0.025 + 0.02 * rng.uniform(),
            ];
            // a random frame: Gram-Schmidt on two normal vectors
            let mut e0 = [rng.normal(), rng.normal(), rng.normal()];
            let n0 = (e0[0] * e0[0] + e0[1] * e0[1] + e0[2] * e0[2]).sqrt();
            e0 = e0.map(|x| x / n0);
            let mut e1 = [rng.normal(), rng.normal(), rng.normal()];
            let d = e0[0] * e1[0] + e0[1] * e1[1] + e0[2] * e1[2];
            e1 = std::array::from_fn(|i| e1[i] - d * e0[i]);
            let n1 = (e1[0] * e1[0] + e1[1] * e1[1] + e1[2] * e1[2]).sqrt();
            e1 = e1.map(|x| x / n1);
            let e2 = [
                e0[1] * e1[2] - e0[2] * e1[1],
                e0[2] * e1[0] - e0[0] * e1[2],
                e0[0] * e1[1] - e0[1] * e1[0],
            ];
            let c = [rng.uniform(), rng.uniform(), 0.8 + 0.4 * rng.uniform()];
            let want = 60 + (rng.uniform() * 340.0) as usize;
            let mut pts = Vec::with_capacity(want);
            while pts.len() < want {
                let (th, ph) = (
                    (2.0 * rng.uniform() - 1.0).acos(),
                    std::f64::consts::TAU * rng.uniform(),
                );
                let w = [
                    th.cos() * a[0],
                    th.sin() * ph.cos() * a[1],
                    th.sin() * ph.sin() * a[2],
                ];
                let p: Point =
                    std::array::from_fn(|i| c[i] + w[0] * e0[i] + w[1] * e1[i] + w[2] * e2[i]);
                // the outward normal's z: seen from a camera at -z
                let nz = w[0] / (a[0] * a[0]) * e0[2]
                    + w[1] / (a[1] * a[1]) * e1[2]
                    + w[2] / (a[2] * a[2]) * e2[2];
                if nz > 0.0 {
                    continue;
                }
                let p = if rng.uniform() < 0.02 {
                    p.map(|x| x + 0.05 * (rng.uniform() - 0.5))
                } else {
                    p.map(|x| x + 0.001 * rng.normal())
                };
                pts.push(p);
            }
            pts
        })
        .collect()
}

/// The refinement's ellipsoid fits (its parameters: at most 300 points, 15 iterations) of
/// 200 fruit caps, and a checksum of the fitted bodies (to see that a change keeps the
/// fits bit for bit).
fn ellipsoid() {
    let caps = fruit_caps(200, 7);
    let n: usize = caps.iter().map(Vec::len).sum();
    let params = EllipsoidParams {
        axis_prior: 0.04,
        prior_weight: 0.005,
        symmetry_weight: 0.5,
        min_axis: 0.015,
        max_axis: 0.16,
        max_aspect: 5.0,
        max_points: 300,
        iterations: 15,
        ..EllipsoidParams::default()
    };
    let fit_all = || {
        caps.iter()
            .map(|c| fit_ellipsoid(c, &params))
            .collect::<Vec<_>>()
    };
    let fits = fit_all();
    let mut sum = 0u64;
    for f in &fits {
        for x in f.center.iter().chain(&f.axes).chain(&[f.taper, f.rms]) {
            sum = sum.rotate_left(5) ^ x.to_bits();
        }
    }
    let ok = fits.iter().filter(|f| f.ok).count();
    // (the fastest round too: on a shared machine the median moves with the load)
    let mut fastest = f64::INFINITY;
    let (t, r) = time_it(25, 10.0, || {
        let t0 = Instant::now();
        let f = fit_all();
        fastest = fastest.min(t0.elapsed().as_secs_f64());
        f
    });
    report(
        "fit_ellipsoid_x200",
        n,
        t,
        r,
        &format!(
            "{:.1} us per fit (fastest round {:.1}), {ok} ok, checksum {sum:016x}",
            t / 200.0 * 1e6,
            fastest / 200.0 * 1e6
        ),
    );
}

// ------------------------------------------------------------------------------ roofline
/// A minimal hand-vectorised exact density (AVX-512): how many pairs/s a kernel of the
/// instruction budget the stated limit assumes (~17 vector instructions per 16 float32
/// pairs, ~22 per 8 float64 pairs) really reaches here. Not the project's kernel: a yardstick
/// for it. Points are pre-scaled by 2/ra, so each term is exp(-|s_i - s_j|^2) =
/// 2^(-|d|^2 log2 e), computed as 2^n * p(f) with n = round(y), f = y - n and a Taylor
/// polynomial p (degree 5 in float32, 10 in float64; relative error < 3e-6 / 3e-13).
#[cfg(target_arch = "x86_64")]
mod roofline {
    use std::arch::x86_64::*;

    const LOG2E: f64 = std::f64::consts::LOG2_E;
    const LN2: f64 = std::f64::consts::LN_2;

    fn taylor(deg: usize) -> Vec<f64> {
        // coefficients of 2^f = sum (f ln2)^k / k!
        let mut c = vec![1.0f64];
        for k in 1..=deg {
            let prev = c[k - 1];
            c.push(prev * LN2 / k as f64);
        }
        c
    }

    /// Row sums for rows lo..hi of the float32 SoA cloud (n padded to a multiple of 16
    /// with far-away points whose terms underflow to 0 after the clamp).
    #[target_feature(enable = "avx512f")]
    pub unsafe fn rows_f32(x: &[f32], y: &[f32], z: &[f32], lo: usize, hi: usize, out: &mut [f64]) {
        let c: Vec<f32> = taylor(5).iter().map(|&v| v as f32).collect();
        let (c0, c1, c2, c3, c4, c5) = (
            _mm512_set1_ps(c[0]),
            _mm512_set1_ps(c[1]),
            _mm512_set1_ps(c[2]),
            _mm512_set1_ps(c[3]),
            _mm512_set1_ps(c[4]),
            _mm512_set1_ps(c[5]),
        );
        let nl2e = _mm512_set1_ps(-LOG2E as f32);
        let floor = _mm512_set1_ps(-125.0); // 2^-125.5 and up: never a denormal
        let n = x.len();
        for i in lo..hi {
            let (xi, yi, zi) = (
                _mm512_set1_ps(x[i]),
                _mm512_set1_ps(y[i]),
                _mm512_set1_ps(z[i]),
            );
            let mut total = 0.0f64;
            let mut j = 0;
            while j < n {
                // float32 partial sums over blocks of 256 columns, then into float64
                let end = (j + 256).min(n);
                let mut acc = _mm512_setzero_ps();
                while j < end {
                    let dx = _mm512_sub_ps(_mm512_loadu_ps(x.as_ptr().add(j)), xi);
                    let dy = _mm512_sub_ps(_mm512_loadu_ps(y.as_ptr().add(j)), yi);
                    let dz = _mm512_sub_ps(_mm512_loadu_ps(z.as_ptr().add(j)), zi);
                    let mut s = _mm512_mul_ps(dx, dx);
                    s = _mm512_fmadd_ps(dy, dy, s);
                    s = _mm512_fmadd_ps(dz, dz, s);
                    let t = _mm512_max_ps(_mm512_mul_ps(s, nl2e), floor);
                    let k = _mm512_roundscale_ps::<0>(t);
                    let f = _mm512_sub_ps(t, k);
                    let mut p = _mm512_fmadd_ps(c5, f, c4);
                    p = _mm512_fmadd_ps(p, f, c3);
                    p = _mm512_fmadd_ps(p, f, c2);
                    p = _mm512_fmadd_ps(p, f, c1);
                    p = _mm512_fmadd_ps(p, f, c0);
                    acc = _mm512_add_ps(acc, _mm512_scalef_ps(p, k));
                    j += 16;
                }
                total += _mm512_reduce_add_ps(acc) as f64;
            }
            out[i - lo] = total;
        }
    }

    #[target_feature(enable = "avx512f")]
    pub unsafe fn rows_f64(x: &[f64], y: &[f64], z: &[f64], lo: usize, hi: usize, out: &mut [f64]) {
        let c = taylor(10);
        let cv: Vec<__m512d> = c.iter().map(|&v| _mm512_set1_pd(v)).collect();
        let nl2e = _mm512_set1_pd(-LOG2E);
        let floor = _mm512_set1_pd(-1021.0);
        let n = x.len();
        for i in lo..hi {
            let (xi, yi, zi) = (
                _mm512_set1_pd(x[i]),
                _mm512_set1_pd(y[i]),
                _mm512_set1_pd(z[i]),
            );
            let mut acc = _mm512_setzero_pd();
            let mut j = 0;
            while j < n {
                let dx = _mm512_sub_pd(_mm512_loadu_pd(x.as_ptr().add(j)), xi);
                let dy = _mm512_sub_pd(_mm512_loadu_pd(y.as_ptr().add(j)), yi);
                let dz = _mm512_sub_pd(_mm512_loadu_pd(z.as_ptr().add(j)), zi);
                let mut s = _mm512_mul_pd(dx, dx);
                s = _mm512_fmadd_pd(dy, dy, s);
                s = _mm512_fmadd_pd(dz, dz, s);
                let t = _mm512_max_pd(_mm512_mul_pd(s, nl2e), floor);
                let k = _mm512_roundscale_pd::<0>(t);
                let f = _mm512_sub_pd(t, k);
                let mut p = _mm512_fmadd_pd(cv[10], f, cv[9]);
                for ck in cv[..9].iter().rev() {
                    p = _mm512_fmadd_pd(p, f, *ck);
                }
                acc = _mm512_add_pd(acc, _mm512_scalef_pd(p, k));
                j += 8;
            }
            out[i - lo] = _mm512_reduce_add_pd(acc);
        }
    }
}

/// Scaled SoA coordinates padded to `lanes` with points 1e6 away (terms underflow to 0).
fn soa(points: &[Point], lanes: usize) -> [Vec<f64>; 3] {
    let scale = 2.0 / 0.02;
    let m = points.len().div_ceil(lanes) * lanes;
    std::array::from_fn(|ax| {
        (0..m)
            .map(|i| {
                if i < points.len() {
                    points[i][ax] * scale
                } else {
                    1e6 + i as f64
                }
            })
            .collect()
    })
}

fn roofline() {
    #[cfg(target_arch = "x86_64")]
    {
        if !is_x86_feature_detected!("avx512f") {
            println!("roofline kernel: needs AVX-512F");
            return;
        }
        let all = std::thread::available_parallelism().map_or(1, |n| n.get());
        let n = 20_000usize;
        let pts = plant_row(n, 1);
        // exact float64 reference on a few rows
        let check_rows: Vec<usize> = (0..n).step_by(997).collect();
        let s = soa(&pts, 16);
        let reference: Vec<f64> = check_rows
            .iter()
            .map(|&i| {
                (0..n)
                    .map(|j| (-((0..3).map(|a| (s[a][i] - s[a][j]).powi(2)).sum::<f64>())).exp())
                    .sum()
            })
            .collect();
        for prec in ["float32", "float64"] {
            for threads in [1, all] {
                let run = || -> Vec<f64> {
                    let mut out = vec![0.0f64; n];
                    let chunk = n.div_ceil(threads);
                    std::thread::scope(|sc| {
                        for (t, o) in out.chunks_mut(chunk).enumerate() {
                            let lo = t * chunk;
                            let hi = lo + o.len();
                            let s = &s;
                            sc.spawn(move || {
                                // SAFETY: AVX-512F was detected above.
                                unsafe {
                                    if prec == "float32" {
                                        let f: [Vec<f32>; 3] = std::array::from_fn(|a| {
                                            s[a].iter().map(|&v| v as f32).collect()
                                        });
                                        roofline::rows_f32(&f[0], &f[1], &f[2], lo, hi, o)
                                    } else {
                                        let p = soa_pad8(s);
                                        roofline::rows_f64(&p[0], &p[1], &p[2], lo, hi, o)
                                    }
                                }
                            });
                        }
                    });
                    out
                };
                let got = run();
                let err = check_rows
                    .iter()
                    .zip(&reference)
                    .map(|(&i, r)| ((got[i] - r) / r).abs())
                    .fold(0.0, f64::max);
                // best of 5, not the median: a capability, which load from others only lowers
                let mut t = f64::INFINITY;
                for _ in 0..5 {
                    let t0 = Instant::now();
                    black_box(run());
                    t = t.min(t0.elapsed().as_secs_f64());
                }
                let pairs = (n * n) as f64 / t;
                println!("roofline {prec} threads={threads} N={n}: {:.3} s, {pairs:.3e} pairs/s (best of 5), max rel err {err:.1e}", t);
                println!("BENCH {{\"bench\":\"roofline_exact\",\"precision\":\"{prec}\",\"threads\":{threads},\"n\":{n},\"best_s\":{t:.6e},\"pairs_per_s\":{pairs:.6e},\"max_rel_err\":{err:.3e}}}");
            }
        }
    }
}

/// The float32-padded SoA (multiple of 16) trimmed to a multiple of 8 is still padded: reuse.
fn soa_pad8(s: &[Vec<f64>; 3]) -> [Vec<f64>; 3] {
    s.clone()
}

fn main() {
    // `cargo bench` passes `--bench`; any other argument selects a group.
    let args: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| !a.starts_with("--"))
        .collect();
    let want = |g: &str| args.is_empty() || args.iter().any(|a| a == g);
    if want("fma") {
        fma_probe();
    }
    if want("roofline") {
        roofline();
    }
    if want("kernels") {
        kernels();
    }
    if want("ellipsoid") {
        ellipsoid();
    }
}
