//! The exact Eq. 5 density, summed over all pairs without an N x N buffer.
//!
//! Points are Morton-sorted into tiles of [`TILE`] points stored axis by axis (SoA), in
//! half-ra units (u = (x - mid) / (ra / 2)), so a term is exp(-|u_i - u_j|^2). A tile pair
//! whose bounding boxes are farther apart than sqrt(746) contributes exactly 0 in f64
//! (exp underflows below -745.1) and is skipped; the rest goes through a lane-parallel
//! kernel with a polynomial exp that the compiler vectorises. On x86-64 the kernel is
//! compiled three times (baseline, AVX2+FMA, AVX-512) and picked at run time, so one wheel
//! runs everywhere and uses the wide units where they exist.

use crate::error::{Error, Interrupt, Point, Result};
use crate::spatial::{midpoint, SortedCloud};
use rayon::prelude::*;

/// Points per tile.
pub const TILE: usize = 64;
/// Rows the f64 kernel keeps in registers at once (two AVX-512 vectors).
const ROWS: usize = 16;
/// Rows the f32 kernel keeps in registers at once (two AVX-512 vectors).
const ROWS32: usize = 32;
/// Tile pairs farther apart than this squared distance (half-ra units) add exactly 0.
const SKIP_SQ: f64 = 746.0;
/// Coordinate of padding points: far from everything, with a finite square.
const PAD: f64 = 1e150;

/// The points of one cloud, tiled.
struct Tiles {
    x: Vec<f64>,
    y: Vec<f64>,
    z: Vec<f64>,
    /// Multiplicity of each (distinct) point; 0 for padding.
    w: Vec<f64>,
    lo: Vec<[f64; 3]>,
    hi: Vec<[f64; 3]>,
}

impl Tiles {
    /// Tiles of `points` (already spatially sorted) with multiplicities `weight`.
    fn new(points: &[Point], weight: &[f64], ra: [f64; 3]) -> Tiles {
        let mid = midpoint(points);
        let ntiles = points.len().div_ceil(TILE);
        let padded = ntiles * TILE;
        let axis = |a: usize| -> Vec<f64> {
            let mut v: Vec<f64> = points.iter().map(|p| (p[a] - mid[a]) / (0.5 * ra[a])).collect();
            v.resize(padded, PAD);
            v
        };
        let (x, y, z) = (axis(0), axis(1), axis(2));
        let mut w = weight.to_vec();
        w.resize(padded, 0.0);
        let n = points.len();
        let mut tlo = Vec::with_capacity(ntiles);
        let mut thi = Vec::with_capacity(ntiles);
        for t in 0..ntiles {
            let range = t * TILE..((t + 1) * TILE).min(n);
            let mut l = [f64::INFINITY; 3];
            let mut h = [f64::NEG_INFINITY; 3];
            for i in range {
                for (a, v) in [x[i], y[i], z[i]].into_iter().enumerate() {
                    l[a] = l[a].min(v);
                    h[a] = h[a].max(v);
                }
            }
            tlo.push(l);
            thi.push(h);
        }
        Tiles { x, y, z, w, lo: tlo, hi: thi }
    }

    fn ntiles(&self) -> usize {
        self.lo.len()
    }

    /// Squared gap between the bounding boxes of tiles `a` and `b`.
    fn gap_sq(&self, a: usize, b: usize) -> f64 {
        (0..3)
            .map(|k| {
                let g = (self.lo[b][k] - self.hi[a][k]).max(self.lo[a][k] - self.hi[b][k]).max(0.0);
                g * g
            })
            .sum()
    }

    fn tile(&self, t: usize) -> (&[f64; TILE], &[f64; TILE], &[f64; TILE]) {
        let r = t * TILE..(t + 1) * TILE;
        (as_tile(&self.x[r.clone()]), as_tile(&self.y[r.clone()]), as_tile(&self.z[r]))
    }

    fn weights(&self, t: usize) -> &[f64; TILE] {
        as_tile(&self.w[t * TILE..(t + 1) * TILE])
    }
}

fn as_tile(v: &[f64]) -> &[f64; TILE] {
    // The vectors are padded to whole tiles, so every tile slice has TILE entries.
    v.try_into().unwrap_or_else(|_| unreachable!("tiles are padded to TILE"))
}

#[inline(always)]
pub(crate) fn madd<const FMA: bool>(a: f64, b: f64, c: f64) -> f64 {
    if FMA {
        a.mul_add(b, c)
    } else {
        a * b + c
    }
}

/// exp(x) for x <= 0, to a few ulp; arguments below -708 give about 3e-308 (invisible
/// next to a density >= 1). Branch-free so that it vectorises.
#[inline(always)]
pub(crate) fn exp_neg<const FMA: bool>(x: f64) -> f64 {
    const LOG2E: f64 = std::f64::consts::LOG2_E;
    const SHIFT: f64 = 6755399441055744.0; // 1.5 * 2^52: adding it rounds to an integer
    const LN2_HI: f64 = 6.931_471_803_691_238_164_90e-1;
    const LN2_LO: f64 = 1.908_214_929_270_587_700_02e-10;
    let x = if x < -708.0 { -708.0 } else { x };
    let t = madd::<FMA>(x, LOG2E, SHIFT);
    let n = t - SHIFT;
    let r = madd::<FMA>(-n, LN2_LO, madd::<FMA>(-n, LN2_HI, x));
    // Taylor series to degree 12 on |r| <= ln2 / 2: truncation below 2e-16 relative.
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
    p = madd::<FMA>(p, r, 1.0);
    // 2^n from the integer sitting in t's low mantissa bits (n is in -1022 ..= 0).
    let n_int = (t.to_bits() as i64).wrapping_sub(SHIFT.to_bits() as i64);
    let scale = f64::from_bits((n_int.wrapping_add(1023) as u64) << 52);
    p * scale
}

/// The density sums of tile `t`'s points over all tiles.
#[inline(always)]
fn tile_sums<const FMA: bool>(tiles: &Tiles, t: usize) -> [f64; TILE] {
    let mut acc = [0.0f64; TILE];
    let (xi, yi, zi) = tiles.tile(t);
    for jt in 0..tiles.ntiles() {
        if tiles.gap_sq(t, jt) > SKIP_SQ {
            continue;
        }
        let (xj, yj, zj) = tiles.tile(jt);
        let wj = tiles.weights(jt);
        // For each point j of the far tile, one element-wise pass over the 64 rows: the
        // compiler vectorises it over i, and each row's sum runs over j in a fixed order.
        // Rows in blocks of ROWS (two AVX-512 vectors) so that the block's coordinates and
        // sums stay in registers while the far tile's points stream past.
        for ic in (0..TILE).step_by(ROWS) {
            let mut a = [0.0f64; ROWS];
            let px: [f64; ROWS] = std::array::from_fn(|l| xi[ic + l]);
            let py: [f64; ROWS] = std::array::from_fn(|l| yi[ic + l]);
            let pz: [f64; ROWS] = std::array::from_fn(|l| zi[ic + l]);
            for j in 0..TILE {
                let (qx, qy, qz, w) = (xj[j], yj[j], zj[j], wj[j]);
                for l in 0..ROWS {
                    let dx = px[l] - qx;
                    let dy = py[l] - qy;
                    let dz = pz[l] - qz;
                    let e = madd::<FMA>(dz, dz, madd::<FMA>(dy, dy, dx * dx));
                    a[l] = madd::<FMA>(w, exp_neg::<FMA>(-e), a[l]);
                }
            }
            for l in 0..ROWS {
                acc[ic + l] += a[l];
            }
        }
    }
    acc
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512dq,avx2,fma")]
fn tile_sums_avx512(tiles: &Tiles, t: usize) -> [f64; TILE] {
    tile_sums::<true>(tiles, t)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn tile_sums_avx2(tiles: &Tiles, t: usize) -> [f64; TILE] {
    tile_sums::<true>(tiles, t)
}

/// The arithmetic of the exact kernel.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Precision {
    /// f64 throughout: within 1e-13 relative of the formula.
    Double,
    /// f32 pair terms, summed in f32 over one tile (64 terms) and then in f64: within about
    /// 1e-5 relative; allowed by the contract for float32 input.
    Single,
}

#[inline(always)]
fn madd32<const FMA: bool>(a: f32, b: f32, c: f32) -> f32 {
    if FMA {
        a.mul_add(b, c)
    } else {
        a * b + c
    }
}

/// exp(x) for x <= 0 in f32, to about 2 ulp; arguments below -87 give about 1.6e-38.
#[inline(always)]
pub(crate) fn exp_neg32<const FMA: bool>(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const SHIFT: f32 = 12_582_912.0; // 1.5 * 2^23
    const LN2_HI: f32 = 0.693_359_375;
    const LN2_LO: f32 = -2.121_944_4e-4;
    let x = if x < -87.0 { -87.0 } else { x };
    let t = madd32::<FMA>(x, LOG2E, SHIFT);
    let n = t - SHIFT;
    let r = madd32::<FMA>(-n, LN2_LO, madd32::<FMA>(-n, LN2_HI, x));
    // Taylor series to degree 7 on |r| <= ln2 / 2: truncation below 6e-9 relative.
    let mut p = 1.0 / 5040.0;
    p = madd32::<FMA>(p, r, 1.0 / 720.0);
    p = madd32::<FMA>(p, r, 1.0 / 120.0);
    p = madd32::<FMA>(p, r, 1.0 / 24.0);
    p = madd32::<FMA>(p, r, 1.0 / 6.0);
    p = madd32::<FMA>(p, r, 0.5);
    p = madd32::<FMA>(p, r, 1.0);
    p = madd32::<FMA>(p, r, 1.0);
    let n_int = (t.to_bits() as i32).wrapping_sub(SHIFT.to_bits() as i32); // in -126 ..= 0
    let scale = f32::from_bits((n_int.wrapping_add(127) as u32) << 23);
    p * scale
}

/// Coordinate of f32 padding points (finite square).
const PAD32: f32 = 1e18;

/// The tiles again in f32, each relative to its own centre so that f32 keeps the digits
/// that matter (differences of nearby points), whatever the cloud's extent or offset.
struct Tiles32 {
    x: Vec<f32>,
    y: Vec<f32>,
    z: Vec<f32>,
    w: Vec<f32>,
    centre: Vec<[f64; 3]>,
}

impl Tiles32 {
    fn new(t: &Tiles) -> Tiles32 {
        let n = t.x.len();
        let centre: Vec<[f64; 3]> =
            (0..t.ntiles()).map(|k| std::array::from_fn(|a| 0.5 * (t.lo[k][a] + t.hi[k][a]))).collect();
        let local = |v: &[f64], a: usize| -> Vec<f32> {
            (0..n)
                .map(|i| if t.w[i] > 0.0 { (v[i] - centre[i / TILE][a]) as f32 } else { PAD32 })
                .collect()
        };
        Tiles32 {
            x: local(&t.x, 0),
            y: local(&t.y, 1),
            z: local(&t.z, 2),
            w: t.w.iter().map(|&w| w as f32).collect(),
            centre,
        }
    }

    fn tile(v: &[f32], t: usize) -> &[f32; TILE] {
        v[t * TILE..(t + 1) * TILE].try_into().unwrap_or_else(|_| unreachable!("tiles are padded to TILE"))
    }
}

#[inline(always)]
fn tile_sums32<const FMA: bool>(tiles: &Tiles, t32: &Tiles32, t: usize) -> [f64; TILE] {
    let mut acc = [0.0f64; TILE];
    let (xi, yi, zi) = (Tiles32::tile(&t32.x, t), Tiles32::tile(&t32.y, t), Tiles32::tile(&t32.z, t));
    let mut xs = [0.0f32; TILE];
    let mut ys = [0.0f32; TILE];
    let mut zs = [0.0f32; TILE];
    for jt in 0..tiles.ntiles() {
        if tiles.gap_sq(t, jt) > SKIP_SQ {
            continue;
        }
        // Tile jt's points relative to tile t's centre (one rounding each).
        let o: [f64; 3] = std::array::from_fn(|a| t32.centre[jt][a] - t32.centre[t][a]);
        let (xj, yj, zj) = (Tiles32::tile(&t32.x, jt), Tiles32::tile(&t32.y, jt), Tiles32::tile(&t32.z, jt));
        for j in 0..TILE {
            xs[j] = (xj[j] as f64 + o[0]) as f32;
            ys[j] = (yj[j] as f64 + o[1]) as f32;
            zs[j] = (zj[j] as f64 + o[2]) as f32;
        }
        let wj = Tiles32::tile(&t32.w, jt);
        for ic in (0..TILE).step_by(ROWS32) {
            let mut part = [0.0f32; ROWS32];
            let px: [f32; ROWS32] = std::array::from_fn(|l| xi[ic + l]);
            let py: [f32; ROWS32] = std::array::from_fn(|l| yi[ic + l]);
            let pz: [f32; ROWS32] = std::array::from_fn(|l| zi[ic + l]);
            for j in 0..TILE {
                let (qx, qy, qz, w) = (xs[j], ys[j], zs[j], wj[j]);
                for l in 0..ROWS32 {
                    let dx = px[l] - qx;
                    let dy = py[l] - qy;
                    let dz = pz[l] - qz;
                    let e = madd32::<FMA>(dz, dz, madd32::<FMA>(dy, dy, dx * dx));
                    part[l] = madd32::<FMA>(w, exp_neg32::<FMA>(-e), part[l]);
                }
            }
            for l in 0..ROWS32 {
                acc[ic + l] += part[l] as f64;
            }
        }
    }
    acc
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512dq,avx2,fma")]
fn tile_sums32_avx512(tiles: &Tiles, t32: &Tiles32, t: usize) -> [f64; TILE] {
    tile_sums32::<true>(tiles, t32, t)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn tile_sums32_avx2(tiles: &Tiles, t32: &Tiles32, t: usize) -> [f64; TILE] {
    tile_sums32::<true>(tiles, t32, t)
}

/// Which compiled kernel this CPU runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kernel {
    /// The portable build (SSE2 on x86-64).
    Baseline,
    /// AVX2 with FMA.
    Avx2,
    /// AVX-512 (F and DQ) with FMA.
    Avx512,
}

/// The widest kernel the running CPU supports.
pub fn kernel() -> Kernel {
    #[cfg(target_arch = "x86_64")]
    {
        if is_x86_feature_detected!("avx512f") && is_x86_feature_detected!("avx512dq") && is_x86_feature_detected!("fma") {
            return Kernel::Avx512;
        }
        if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
            return Kernel::Avx2;
        }
    }
    Kernel::Baseline
}

fn run_tile(level: Kernel, tiles: &Tiles, t32: Option<&Tiles32>, t: usize) -> [f64; TILE] {
    if let Some(t32) = t32 {
        return match level {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `kernel()` returned Avx512 only after checking these features at run time.
            Kernel::Avx512 => unsafe { tile_sums32_avx512(tiles, t32, t) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `kernel()` returned Avx2 only after checking these features at run time.
            Kernel::Avx2 => unsafe { tile_sums32_avx2(tiles, t32, t) },
            _ => tile_sums32::<false>(tiles, t32, t),
        };
    }
    match level {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: `kernel()` returned Avx512 only after checking these features at run time.
        Kernel::Avx512 => unsafe { tile_sums_avx512(tiles, t) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: `kernel()` returned Avx2 only after checking these features at run time.
        Kernel::Avx2 => unsafe { tile_sums_avx2(tiles, t) },
        _ => tile_sums::<false>(tiles, t),
    }
}

/// Eq. 5 over all pairs of a prepared cloud, with the kernel chosen for this CPU; the
/// result is in the caller's order.
pub fn density_exact(cloud: &SortedCloud, ra: [f64; 3], precision: Precision, interrupt: Interrupt) -> Result<Vec<f64>> {
    density_exact_with(cloud, ra, kernel(), precision, interrupt)
}

/// Eq. 5 over all pairs with a given kernel (`Kernel::Baseline` always works; a wider one
/// must be supported by the CPU, else it falls back to the baseline).
pub fn density_exact_with(
    cloud: &SortedCloud,
    ra: [f64; 3],
    level: Kernel,
    precision: Precision,
    interrupt: Interrupt,
) -> Result<Vec<f64>> {
    if cloud.is_empty() {
        return Ok(Vec::new());
    }
    let level = if level == Kernel::Baseline || kernel_supported(level) { level } else { Kernel::Baseline };
    let tiles = Tiles::new(&cloud.raw, &cloud.weight, ra);
    let t32 = (precision == Precision::Single).then(|| Tiles32::new(&tiles));
    let ntiles = tiles.ntiles();
    let group = (4 * rayon::current_num_threads()).max(8);
    let mut sorted = vec![[0.0f64; TILE]; ntiles];
    for (g, chunk) in sorted.chunks_mut(group).enumerate() {
        if interrupt() {
            return Err(Error::Interrupted);
        }
        chunk.par_iter_mut().enumerate().for_each(|(k, out)| *out = run_tile(level, &tiles, t32.as_ref(), g * group + k));
    }
    let flat: Vec<f64> = sorted.into_iter().flatten().collect();
    Ok(cloud.to_original(&flat))
}

fn kernel_supported(level: Kernel) -> bool {
    match (level, kernel()) {
        (Kernel::Baseline, _) => true,
        (Kernel::Avx2, Kernel::Avx2 | Kernel::Avx512) => true,
        (Kernel::Avx512, Kernel::Avx512) => true,
        _ => false,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::error::never;

    #[test]
    fn exp_is_accurate() {
        let mut x: f64 = 0.0;
        while x > -707.0 {
            let want = x.exp();
            for got in [exp_neg::<false>(x), exp_neg::<true>(x)] {
                assert!((got - want).abs() <= 4e-16 * want, "exp({x}) = {got}, want {want}");
            }
            x -= 0.0137;
        }
        assert!(exp_neg::<false>(-1e300) < 1e-307);
        let mut y: f32 = 0.0;
        while y > -86.0 {
            let want = (y as f64).exp();
            for got in [exp_neg32::<false>(y), exp_neg32::<true>(y)] {
                assert!((got as f64 - want).abs() <= 4e-7 * want, "exp32({y}) = {got}, want {want}");
            }
            y -= 0.0137;
        }
        assert_eq!(exp_neg::<false>(0.0), 1.0);
    }

    #[test]
    fn every_kernel_agrees() {
        let pts: Vec<Point> = (0..517)
            .map(|i| {
                let f = i as f64;
                [(f * 0.731).sin() * 0.1, (f * 1.37).cos() * 0.1, (f * 0.291).sin() * 0.03]
            })
            .collect();
        let ra = [0.02, 0.03, 0.025];
        let cloud = SortedCloud::new(&pts, ra.map(|r| 1.0 / r)).unwrap();
        let base = density_exact_with(&cloud, ra, Kernel::Baseline, Precision::Double, &never).unwrap();
        for level in [Kernel::Baseline, Kernel::Avx2, Kernel::Avx512] {
            let got = density_exact_with(&cloud, ra, level, Precision::Double, &never).unwrap();
            for (g, b) in got.iter().zip(&base) {
                assert!((g - b).abs() <= 1e-13 * b);
            }
            let single = density_exact_with(&cloud, ra, level, Precision::Single, &never).unwrap();
            for (g, b) in single.iter().zip(&base) {
                assert!((g - b).abs() <= 2e-5 * b, "{level:?}: {g} vs {b}");
            }
        }
    }

    #[test]
    fn interrupt_stops() {
        let pts: Vec<Point> = (0..10_000).map(|i| [i as f64 * 1e-4, 0.0, 0.0]).collect();
        let cloud = SortedCloud::new(&pts, [50.0; 3]).unwrap();
        assert_eq!(density_exact(&cloud, [0.02; 3], Precision::Double, &|| true), Err(Error::Interrupted));
    }
}
