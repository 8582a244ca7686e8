//! The exact Eq. 5 density, summed over all pairs without an N x N buffer.
//!
//! Points are Morton-sorted into tiles of [`TILE`] points stored axis by axis (SoA), in
//! half-ra units (u = (x - mid) / (ra / 2)), so a term is exp(-|u_i - u_j|^2). A tile pair
//! whose bounding boxes are farther apart than sqrt(746) contributes exactly 0 in f64
//! (exp underflows below -745.1) and is skipped; the rest goes through a lane-parallel
//! kernel with a polynomial exp that the compiler vectorises. The term is symmetric, so
//! each unordered pair of tiles is computed once and every term is added to both its row's
//! and its column's sum (half the work of summing each row over all tiles). On x86-64 the
//! kernel is compiled three times (baseline, AVX2+FMA, AVX-512) and picked at run time, so
//! one wheel runs everywhere and uses the wide units where they exist.
//!
//! Determinism: the row tiles are cut into [`CHUNKS`] bands by pair count, a fixed number
//! whatever the thread count. Each band adds its terms in a fixed order into its own f64
//! buffer, and a point's density adds the bands' buffers in band order, so the result is
//! bit-identical for any number of threads and any split of the work into rounds.

use crate::error::{Error, Interrupt, Point, Result};
use crate::spatial::{midpoint, SortedCloud};
use rayon::prelude::*;
use std::ops::Range;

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
            let mut v: Vec<f64> = points
                .iter()
                .map(|p| (p[a] - mid[a]) / (0.5 * ra[a]))
                .collect();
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
        Tiles {
            x,
            y,
            z,
            w,
            lo: tlo,
            hi: thi,
        }
    }

    fn ntiles(&self) -> usize {
        self.lo.len()
    }

    /// Squared gap between the bounding boxes of tiles `a` and `b`.
    fn gap_sq(&self, a: usize, b: usize) -> f64 {
        (0..3)
            .map(|k| {
                let g = (self.lo[b][k] - self.hi[a][k])
                    .max(self.lo[a][k] - self.hi[b][k])
                    .max(0.0);
                g * g
            })
            .sum()
    }

    /// Whether tiles `a` and `b` can have a nonzero term.
    fn near(&self, a: usize, b: usize) -> bool {
        self.gap_sq(a, b) <= SKIP_SQ
    }

    fn tile(&self, t: usize) -> (&[f64; TILE], &[f64; TILE], &[f64; TILE]) {
        let r = t * TILE..(t + 1) * TILE;
        (
            as_tile(&self.x[r.clone()]),
            as_tile(&self.y[r.clone()]),
            as_tile(&self.z[r]),
        )
    }

    fn weights(&self, t: usize) -> &[f64; TILE] {
        as_tile(&self.w[t * TILE..(t + 1) * TILE])
    }
}

fn as_tile(v: &[f64]) -> &[f64; TILE] {
    // The vectors are padded to whole tiles, so every tile slice has TILE entries.
    v.try_into()
        .unwrap_or_else(|_| unreachable!("tiles are padded to TILE"))
}

#[inline(always)]
pub(crate) fn madd<const FMA: bool>(a: f64, b: f64, c: f64) -> f64 {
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
fn exp_minus<const FMA: bool>(e: f64) -> f64 {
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

/// Sum of the lanes, pairwise in a fixed order (halving the width each step).
#[inline(always)]
fn lane_sum<T: Copy + std::ops::Add<Output = T>, const K: usize>(mut v: [T; K]) -> T {
    let mut k = K;
    while k > 1 {
        k /= 2;
        for l in 0..k {
            v[l] = v[l] + v[l + k];
        }
    }
    v[0]
}

/// The terms between tile `it` (rows) and tile `jt` (columns): adds w_j e_ij to `row[i]`
/// and, with `COLS`, w_i e_ij to lane i % ROWS of `lanes[j]` (a column's terms arrive
/// spread over the lanes of a row block; [`column_sums`] folds them). `COLS = false` is for
/// the diagonal tile, where the rows already see every pair (itself included) once.
#[inline(always)]
fn pair_sums<const FMA: bool, const COLS: bool>(
    tiles: &Tiles,
    it: usize,
    jt: usize,
    row: &mut [f64; TILE],
    lanes: &mut [[f64; ROWS]; TILE],
) {
    let (xi, yi, zi) = tiles.tile(it);
    let wi = tiles.weights(it);
    let (xj, yj, zj) = tiles.tile(jt);
    let wj = tiles.weights(jt);
    // For each point j of tile jt, one element-wise pass over a block of ROWS rows: the
    // compiler vectorises it over the rows, and every sum runs in a fixed order. The
    // block's coordinates and row sums stay in registers while tile jt's points stream past.
    for ic in (0..TILE).step_by(ROWS) {
        let mut a = [0.0f64; ROWS];
        let px: [f64; ROWS] = block(xi, ic);
        let py: [f64; ROWS] = block(yi, ic);
        let pz: [f64; ROWS] = block(zi, ic);
        let pw: [f64; ROWS] = block(wi, ic);
        for j in 0..TILE {
            let (qx, qy, qz, w) = (xj[j], yj[j], zj[j], wj[j]);
            let c = &mut lanes[j];
            for l in 0..ROWS {
                let dx = px[l] - qx;
                let dy = py[l] - qy;
                let dz = pz[l] - qz;
                let e = exp_minus::<FMA>(madd::<FMA>(dz, dz, madd::<FMA>(dy, dy, dx * dx)));
                a[l] = madd::<FMA>(w, e, a[l]);
                if COLS {
                    c[l] = madd::<FMA>(pw[l], e, c[l]);
                }
            }
        }
        for l in 0..ROWS {
            row[ic + l] += a[l];
        }
    }
}

/// The `K` entries of a tile from `at` on, by value (for the register-blocked rows).
#[inline(always)]
fn block<T: Copy + Default, const K: usize>(v: &[T; TILE], at: usize) -> [T; K] {
    let mut b = [T::default(); K];
    b.copy_from_slice(&v[at..at + K]);
    b
}

/// Column tile `jt` against the row tiles of one group, `rows` (those up to jt and near
/// it): each unordered pair of near tiles once, its terms added to both tiles' sums (the
/// diagonal tile only to its rows, which see each of its pairs once already). Column jt's
/// per-lane sums are folded once per group rather than once per tile pair. `buf` holds the
/// band's sums from tile `base` on. Returns the tile pairs done.
#[inline(always)]
fn column_sums<const FMA: bool>(
    tiles: &Tiles,
    rows: Range<usize>,
    jt: usize,
    base: usize,
    buf: &mut [f64],
) -> u64 {
    let rows = rows.start..rows.end.min(jt + 1);
    if !rows.clone().any(|it| tiles.near(it, jt)) {
        return 0;
    }
    let mut lanes = [[0.0f64; ROWS]; TILE];
    let mut pairs = 0;
    for it in rows {
        if !tiles.near(it, jt) {
            continue;
        }
        pairs += 1;
        let mut row = [0.0f64; TILE];
        if it == jt {
            pair_sums::<FMA, false>(tiles, it, jt, &mut row, &mut lanes);
        } else {
            pair_sums::<FMA, true>(tiles, it, jt, &mut row, &mut lanes);
        }
        add_tile(buf, it - base, &row);
    }
    let col: [f64; TILE] = std::array::from_fn(|j| lane_sum(lanes[j]));
    add_tile(buf, jt - base, &col);
    pairs
}

/// Adds one tile's sums to tile slot `t` of `buf`.
#[inline(always)]
fn add_tile(buf: &mut [f64], t: usize, sums: &[f64; TILE]) {
    for (b, s) in buf[t * TILE..(t + 1) * TILE].iter_mut().zip(sums) {
        *b += s;
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512dq,avx2,fma")]
fn column_sums_avx512(
    tiles: &Tiles,
    rows: Range<usize>,
    jt: usize,
    base: usize,
    buf: &mut [f64],
) -> u64 {
    column_sums::<true>(tiles, rows, jt, base, buf)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn column_sums_avx2(
    tiles: &Tiles,
    rows: Range<usize>,
    jt: usize,
    base: usize,
    buf: &mut [f64],
) -> u64 {
    column_sums::<true>(tiles, rows, jt, base, buf)
}

/// The arithmetic of the exact kernel.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Precision {
    /// f64 throughout: within 1e-13 relative of the formula.
    Double,
    /// f32 pair terms, summed in f32 over one tile pair (64 terms a row; a column's 32 lanes
    /// of up to 2 * GROUP terms, then pairwise) and then in f64: within about 1e-5
    /// relative; allowed by the contract for float32 input.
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

/// exp(-e) for e >= 0 in f32, to about 2 ulp; arguments above 87 give about 1.6e-38. The
/// form of [`exp_minus`]: the argument is not negated and the shift carries the exponent
/// bias.
#[inline(always)]
fn exp_minus32<const FMA: bool>(e: f32) -> f32 {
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
        let centre: Vec<[f64; 3]> = (0..t.ntiles())
            .map(|k| std::array::from_fn(|a| 0.5 * (t.lo[k][a] + t.hi[k][a])))
            .collect();
        let local = |v: &[f64], a: usize| -> Vec<f32> {
            (0..n)
                .map(|i| {
                    if t.w[i] > 0.0 {
                        (v[i] - centre[i / TILE][a]) as f32
                    } else {
                        PAD32
                    }
                })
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
        v[t * TILE..(t + 1) * TILE]
            .try_into()
            .unwrap_or_else(|_| unreachable!("tiles are padded to TILE"))
    }
}

/// [`pair_sums`] in f32: the terms between tiles `it` and `jt`, each row's summed in f32
/// over the tile pair (64 terms) and then added in f64.
#[inline(always)]
fn pair_sums32<const FMA: bool, const COLS: bool>(
    t32: &Tiles32,
    it: usize,
    jt: usize,
    row: &mut [f64; TILE],
    lanes: &mut [[f32; ROWS32]; TILE],
) {
    let (xi, yi, zi) = (
        Tiles32::tile(&t32.x, it),
        Tiles32::tile(&t32.y, it),
        Tiles32::tile(&t32.z, it),
    );
    let wi = Tiles32::tile(&t32.w, it);
    // Tile jt's points relative to tile it's centre (one rounding each).
    let o: [f64; 3] = std::array::from_fn(|a| t32.centre[jt][a] - t32.centre[it][a]);
    let (xj, yj, zj) = (
        Tiles32::tile(&t32.x, jt),
        Tiles32::tile(&t32.y, jt),
        Tiles32::tile(&t32.z, jt),
    );
    let mut xs = [0.0f32; TILE];
    let mut ys = [0.0f32; TILE];
    let mut zs = [0.0f32; TILE];
    for j in 0..TILE {
        xs[j] = (xj[j] as f64 + o[0]) as f32;
        ys[j] = (yj[j] as f64 + o[1]) as f32;
        zs[j] = (zj[j] as f64 + o[2]) as f32;
    }
    let wj = Tiles32::tile(&t32.w, jt);
    for ic in (0..TILE).step_by(ROWS32) {
        let mut a = [0.0f32; ROWS32];
        let px: [f32; ROWS32] = block(xi, ic);
        let py: [f32; ROWS32] = block(yi, ic);
        let pz: [f32; ROWS32] = block(zi, ic);
        let pw: [f32; ROWS32] = block(wi, ic);
        for j in 0..TILE {
            let (qx, qy, qz, w) = (xs[j], ys[j], zs[j], wj[j]);
            let c = &mut lanes[j];
            for l in 0..ROWS32 {
                let dx = px[l] - qx;
                let dy = py[l] - qy;
                let dz = pz[l] - qz;
                let e = exp_minus32::<FMA>(madd32::<FMA>(dz, dz, madd32::<FMA>(dy, dy, dx * dx)));
                a[l] = madd32::<FMA>(w, e, a[l]);
                if COLS {
                    c[l] = madd32::<FMA>(pw[l], e, c[l]);
                }
            }
        }
        for l in 0..ROWS32 {
            row[ic + l] += a[l] as f64;
        }
    }
}

/// [`column_sums`] with the f32 terms; a column's lanes are summed in f32 over the group
/// and then added in f64.
#[inline(always)]
fn column_sums32<const FMA: bool>(
    tiles: &Tiles,
    t32: &Tiles32,
    rows: Range<usize>,
    jt: usize,
    base: usize,
    buf: &mut [f64],
) -> u64 {
    let rows = rows.start..rows.end.min(jt + 1);
    if !rows.clone().any(|it| tiles.near(it, jt)) {
        return 0;
    }
    let mut lanes = [[0.0f32; ROWS32]; TILE];
    let mut pairs = 0;
    for it in rows {
        if !tiles.near(it, jt) {
            continue;
        }
        pairs += 1;
        let mut row = [0.0f64; TILE];
        if it == jt {
            pair_sums32::<FMA, false>(t32, it, jt, &mut row, &mut lanes);
        } else {
            pair_sums32::<FMA, true>(t32, it, jt, &mut row, &mut lanes);
        }
        add_tile(buf, it - base, &row);
    }
    let col: [f64; TILE] = std::array::from_fn(|j| lane_sum(lanes[j]) as f64);
    add_tile(buf, jt - base, &col);
    pairs
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512dq,avx2,fma")]
fn column_sums32_avx512(
    tiles: &Tiles,
    t32: &Tiles32,
    rows: Range<usize>,
    jt: usize,
    base: usize,
    buf: &mut [f64],
) -> u64 {
    column_sums32::<true>(tiles, t32, rows, jt, base, buf)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn column_sums32_avx2(
    tiles: &Tiles,
    t32: &Tiles32,
    rows: Range<usize>,
    jt: usize,
    base: usize,
    buf: &mut [f64],
) -> u64 {
    column_sums32::<true>(tiles, t32, rows, jt, base, buf)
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
        if is_x86_feature_detected!("avx512f")
            && is_x86_feature_detected!("avx512dq")
            && is_x86_feature_detected!("fma")
        {
            return Kernel::Avx512;
        }
        if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
            return Kernel::Avx2;
        }
    }
    Kernel::Baseline
}

/// Runs [`column_sums`] (or [`column_sums32`]) with the chosen kernel.
fn run_column(
    level: Kernel,
    tiles: &Tiles,
    t32: Option<&Tiles32>,
    rows: Range<usize>,
    jt: usize,
    base: usize,
    buf: &mut [f64],
) -> u64 {
    if let Some(t32) = t32 {
        return match level {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `kernel()` returned Avx512 only after checking these features at run time.
            Kernel::Avx512 => unsafe { column_sums32_avx512(tiles, t32, rows, jt, base, buf) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `kernel()` returned Avx2 only after checking these features at run time.
            Kernel::Avx2 => unsafe { column_sums32_avx2(tiles, t32, rows, jt, base, buf) },
            _ => column_sums32::<false>(tiles, t32, rows, jt, base, buf),
        };
    }
    match level {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: `kernel()` returned Avx512 only after checking these features at run time.
        Kernel::Avx512 => unsafe { column_sums_avx512(tiles, rows, jt, base, buf) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: `kernel()` returned Avx2 only after checking these features at run time.
        Kernel::Avx2 => unsafe { column_sums_avx2(tiles, rows, jt, base, buf) },
        _ => column_sums::<false>(tiles, rows, jt, base, buf),
    }
}

/// Bands of row tiles: a fixed number, whatever the thread count, so that every sum is
/// formed in the same order on any machine. 32 keeps two threads (and up to some 16)
/// evenly loaded by work stealing; the bands' buffers hold at most 32 f64 per point
/// (about 20 when every tile is near every other, since a band's buffer starts at its
/// first row tile).
const CHUNKS: usize = 32;
/// Row tiles of a band done together: each column tile's per-lane sums are folded once per
/// group (see [`column_sums`]), and the group's tiles stay in L1.
const GROUP: usize = 8;
/// Tile pairs (64 x 64 terms each) per round; the interrupt is checked between rounds, some
/// 50 ms apart with f64 on two AVX-512 cores.
const ROUND_PAIRS: u64 = 1 << 15;

/// One band of row tiles, its buffer, and how far it has got. Its work is a fixed sequence
/// of steps, column tile jt against group g of its row tiles, for each group in turn and
/// jt from the group's first tile to its last near one.
struct Band {
    /// Row tiles of the band.
    rows: Range<usize>,
    /// First row tile of the current group (`rows.end` when done).
    group: usize,
    /// Next column tile of the current group.
    jt: usize,
    /// Last near column tile of the current group.
    last: usize,
    /// Tile pairs done so far.
    done: u64,
    /// Tile pairs of the whole band.
    total: u64,
    /// Sums of tiles rows.start .. rows.start + buf.len() / TILE.
    buf: Vec<f64>,
}

impl Band {
    fn group_rows(&self) -> Range<usize> {
        self.group..(self.group + GROUP).min(self.rows.end)
    }

    /// Moves to the group starting at `group`.
    fn enter(&mut self, group: usize, costs: &[(u64, usize)]) {
        self.group = group;
        self.jt = group;
        self.last = costs[self.group_rows()]
            .iter()
            .map(|&(_, l)| l)
            .max()
            .unwrap_or(group);
    }

    /// Does the steps of this band until it has done `target` tile pairs (or all).
    fn run_to(
        &mut self,
        target: u64,
        level: Kernel,
        tiles: &Tiles,
        t32: Option<&Tiles32>,
        costs: &[(u64, usize)],
    ) {
        while self.group < self.rows.end && self.done < target {
            let rows = self.group_rows();
            self.done += run_column(
                level,
                tiles,
                t32,
                rows.clone(),
                self.jt,
                self.rows.start,
                &mut self.buf,
            );
            if self.jt < self.last {
                self.jt += 1;
            } else {
                self.enter(rows.end, costs);
            }
        }
    }
}

/// The near tiles jt >= it of each row tile it: (count, largest jt).
fn row_costs(tiles: &Tiles) -> Vec<(u64, usize)> {
    let nt = tiles.ntiles();
    (0..nt)
        .into_par_iter()
        .map(|it| {
            let mut count = 0u64;
            let mut last = it;
            for jt in it..nt {
                if tiles.near(it, jt) {
                    count += 1;
                    last = jt;
                }
            }
            (count, last)
        })
        .collect()
}

/// Splits the row tiles into [`CHUNKS`] contiguous bands of about equal tile-pair counts
/// (some empty when there are few tiles).
fn bands(costs: &[(u64, usize)]) -> Vec<Band> {
    let mut prefix = Vec::with_capacity(costs.len() + 1);
    let mut sum = 0u64;
    prefix.push(0u64);
    for &(c, _) in costs {
        sum += c;
        prefix.push(sum);
    }
    // Band k starts at the first row tile with at least k / CHUNKS of the pairs before it.
    let start = |k: usize| -> usize {
        let target = (sum as u128 * k as u128).div_ceil(CHUNKS as u128) as u64;
        prefix.partition_point(|&p| p < target).min(costs.len())
    };
    (0..CHUNKS)
        .map(|k| {
            let rows = start(k)..if k + 1 == CHUNKS {
                costs.len()
            } else {
                start(k + 1)
            };
            let total = prefix[rows.end] - prefix[rows.start];
            let end = costs[rows.clone()]
                .iter()
                .map(|&(_, l)| l + 1)
                .max()
                .unwrap_or(rows.start);
            let buf = vec![0.0f64; (end - rows.start) * TILE];
            let mut band = Band {
                group: rows.start,
                jt: rows.start,
                last: rows.start,
                rows,
                done: 0,
                total,
                buf,
            };
            if !band.rows.is_empty() {
                band.enter(band.rows.start, costs);
            }
            band
        })
        .collect()
}

/// Eq. 5 over all pairs of a prepared cloud, with the kernel chosen for this CPU; the
/// result is in the caller's order.
pub fn density_exact(
    cloud: &SortedCloud,
    ra: [f64; 3],
    precision: Precision,
    interrupt: Interrupt,
) -> Result<Vec<f64>> {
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
    let level = if level == Kernel::Baseline || kernel_supported(level) {
        level
    } else {
        Kernel::Baseline
    };
    let sorted = sorted_sums(cloud, ra, level, precision, ROUND_PAIRS, interrupt)?;
    Ok(cloud.to_original(&sorted))
}

/// The densities in sorted order. The bands run in parallel in rounds of about
/// `round_pairs` tile pairs, with an interrupt check before each; the rounds only decide
/// where each band pauses, never the order of its sums.
fn sorted_sums(
    cloud: &SortedCloud,
    ra: [f64; 3],
    level: Kernel,
    precision: Precision,
    round_pairs: u64,
    interrupt: Interrupt,
) -> Result<Vec<f64>> {
    let tiles = Tiles::new(&cloud.raw, &cloud.weight, ra);
    let t32 = (precision == Precision::Single).then(|| Tiles32::new(&tiles));
    let costs = row_costs(&tiles);
    let mut bands = bands(&costs);
    let total: u64 = bands.iter().map(|b| b.total).sum();
    let rounds = total.div_ceil(round_pairs.max(1)).max(1);
    for r in 1..=rounds {
        if interrupt() {
            return Err(Error::Interrupted);
        }
        // Each band goes to r / rounds of its pairs: bands of equal pair counts, so the
        // threads stay busy until the end of the round.
        bands.par_iter_mut().for_each(|b| {
            let target = (b.total as u128 * r as u128 / rounds as u128) as u64;
            b.run_to(target, level, &tiles, t32.as_ref(), &costs);
        });
    }
    let mut sorted = vec![0.0f64; cloud.len()];
    sorted
        .par_chunks_mut(TILE)
        .enumerate()
        .for_each(|(t, out)| {
            for b in &bands {
                if let Some(from) = t
                    .checked_sub(b.rows.start)
                    .and_then(|k| b.buf.get(k * TILE..(k + 1) * TILE))
                {
                    for (o, v) in out.iter_mut().zip(from) {
                        *o += v;
                    }
                }
            }
        });
    Ok(sorted)
}

fn kernel_supported(level: Kernel) -> bool {
    matches!(
        (level, kernel()),
        (Kernel::Baseline, _)
            | (Kernel::Avx2, Kernel::Avx2 | Kernel::Avx512)
            | (Kernel::Avx512, Kernel::Avx512)
    )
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
    fn every_kernel_agrees() {
        let pts: Vec<Point> = (0..517)
            .map(|i| {
                let f = i as f64;
                [
                    (f * 0.731).sin() * 0.1,
                    (f * 1.37).cos() * 0.1,
                    (f * 0.291).sin() * 0.03,
                ]
            })
            .collect();
        let ra = [0.02, 0.03, 0.025];
        let cloud = SortedCloud::new(&pts, ra.map(|r| 1.0 / r)).unwrap();
        let base =
            density_exact_with(&cloud, ra, Kernel::Baseline, Precision::Double, &never).unwrap();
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

    /// Eq. 5 by brute force (std's exp), in the caller's order.
    fn brute(pts: &[Point], ra: [f64; 3]) -> Vec<f64> {
        pts.iter()
            .map(|p| {
                pts.iter()
                    .map(|q| {
                        (-(0..3)
                            .map(|a| ((p[a] - q[a]) / (0.5 * ra[a])).powi(2))
                            .sum::<f64>())
                        .exp()
                    })
                    .sum()
            })
            .collect()
    }

    /// `n` points from a small generator: a few dense blobs spread along x over `length`
    /// (so that some tile pairs are skipped when it is long), every seventh point repeated
    /// (weights above 1).
    fn cloud(n: usize, length: f64) -> Vec<Point> {
        let mut s = 0x9e37_79b9_7f4a_7c15u64;
        let mut u = move || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 11) as f64 / (1u64 << 53) as f64
        };
        let mut pts: Vec<Point> = Vec::with_capacity(n);
        while pts.len() < n {
            if pts.len() % 7 == 6 {
                let p = pts[pts.len() / 2];
                pts.push(p);
                continue;
            }
            let blob = (u() * 5.0).floor();
            pts.push([blob / 5.0 * length + 0.03 * u(), 0.05 * u(), 0.02 * u()]);
        }
        pts
    }

    #[test]
    fn symmetric_sums_match_brute_force() {
        let ra = [0.02, 0.03, 0.025];
        // one point, less than / exactly / just over one tile, many near tiles, skipped tiles
        for (n, length) in [
            (1, 0.0),
            (50, 0.0),
            (64, 0.0),
            (65, 0.0),
            (700, 0.1),
            (1500, 2.0),
        ] {
            let pts = cloud(n, length);
            let want = brute(&pts, ra);
            let cloud = SortedCloud::new(&pts, ra.map(|r| 1.0 / r)).unwrap();
            for level in [Kernel::Baseline, Kernel::Avx2, Kernel::Avx512] {
                let got = density_exact_with(&cloud, ra, level, Precision::Double, &never).unwrap();
                for (g, w) in got.iter().zip(&want) {
                    assert!((g - w).abs() <= 1e-13 * w, "n={n} {level:?}: {g} vs {w}");
                }
                let single =
                    density_exact_with(&cloud, ra, level, Precision::Single, &never).unwrap();
                for (g, w) in single.iter().zip(&want) {
                    assert!((g - w).abs() <= 2e-5 * w, "n={n} {level:?} f32: {g} vs {w}");
                }
            }
        }
    }

    #[test]
    fn same_bits_for_any_thread_count_and_rounds() {
        let pts = cloud(3000, 0.6);
        let ra = [0.02; 3];
        let cloud = SortedCloud::new(&pts, ra.map(|r| 1.0 / r)).unwrap();
        for precision in [Precision::Double, Precision::Single] {
            let bits = |threads: usize, round_pairs: u64| -> Vec<u64> {
                let pool = rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()
                    .unwrap();
                let d = pool
                    .install(|| sorted_sums(&cloud, ra, kernel(), precision, round_pairs, &never))
                    .unwrap();
                d.iter().map(|v| v.to_bits()).collect()
            };
            let reference = bits(1, ROUND_PAIRS);
            for (threads, round_pairs) in [(2, ROUND_PAIRS), (3, 1), (8, 7), (2, 100)] {
                assert!(
                    bits(threads, round_pairs) == reference,
                    "{precision:?}, {threads} threads, rounds of {round_pairs}"
                );
            }
        }
    }

    #[test]
    fn bands_cover_the_rows_in_order() {
        for costs in [
            vec![(1, 0)],
            (0..300).map(|t| (300 - t as u64, 299)).collect::<Vec<_>>(),
        ] {
            let b = bands(&costs);
            assert_eq!(b.len(), CHUNKS);
            assert_eq!(b[0].rows.start, 0);
            assert_eq!(b[CHUNKS - 1].rows.end, costs.len());
            for k in 1..CHUNKS {
                assert_eq!(b[k].rows.start, b[k - 1].rows.end);
            }
            assert_eq!(
                b.iter().map(|b| b.total).sum::<u64>(),
                costs.iter().map(|c| c.0).sum::<u64>()
            );
        }
    }

    #[test]
    fn interrupt_is_checked_between_rounds() {
        let pts = cloud(2000, 0.0);
        let cloud = SortedCloud::new(&pts, [50.0; 3]).unwrap();
        let calls = std::cell::Cell::new(0);
        let third = || {
            calls.set(calls.get() + 1);
            calls.get() == 3
        };
        let got = sorted_sums(&cloud, [0.02; 3], kernel(), Precision::Double, 10, &third);
        assert_eq!(got, Err(Error::Interrupted));
        assert_eq!(calls.get(), 3);
    }

    #[test]
    fn interrupt_stops() {
        let pts: Vec<Point> = (0..10_000).map(|i| [i as f64 * 1e-4, 0.0, 0.0]).collect();
        let cloud = SortedCloud::new(&pts, [50.0; 3]).unwrap();
        assert_eq!(
            density_exact(&cloud, [0.02; 3], Precision::Double, &|| true),
            Err(Error::Interrupted)
        );
    }
}
