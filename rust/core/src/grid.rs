//! A uniform cell grid over a cloud's distinct points, for the kernel that dominates the
//! clustering: the truncated Eq. 5 density.
//!
//! Points are grouped by cells of size cutoff x ra (cells in Morton order, so neighbouring
//! cells are near in memory, coordinates stored contiguously per cell); every neighbour in a
//! cell's 27-cell block is streamed against the cell's points in a branch-free loop the
//! compiler vectorises.

use crate::error::{Error, Result};
use crate::interrupt::{Interrupt, Poll};
use crate::isa::{self, Isa, Kernel};
use crate::lane::exp_neg;
use crate::point::Point;
use crate::spatial::{bounds, spread_bits, SortedCloud};
use rayon::prelude::*;
use std::collections::HashMap;
use std::hash::{BuildHasherDefault, Hasher};

/// Rows of a cell are padded to a multiple of this (the fast kernel's chunk of rows).
const ROW_PAD: usize = CHUNK;
/// Coordinate of padding rows: far from everything, with a finite square.
const PAD: f64 = 1e150;
/// Cells processed between two interrupt checks.
const CELL_CHUNK: usize = 1 << 13;
/// Cells per axis must fit the 21 bits of a packed key (else the tree answers).
const MAX_CELLS_PER_AXIS: f64 = 2_000_000.0;

/// The inverse of `spread_bits`: every third bit of `v`, packed.
pub(crate) fn compact_bits(v: u64) -> u64 {
    let mut x = v & 0x1249_2492_4924_9249;
    x = (x | (x >> 2)) & 0x10c3_0c30_c30c_30c3;
    x = (x | (x >> 4)) & 0x100f_00f0_0f00_f00f;
    x = (x | (x >> 8)) & 0x001f_0000_ff00_00ff;
    x = (x | (x >> 16)) & 0x001f_0000_0000_ffff;
    x = (x | (x >> 32)) & 0x1f_ffff;
    x
}

/// A small multiplicative hasher for integer cell keys (SipHash would dominate lookups).
#[derive(Default)]
pub(crate) struct CellHasher(u64);

impl Hasher for CellHasher {
    fn write(&mut self, bytes: &[u8]) {
        // [i64; 3] keys arrive here as 24 bytes: take them 8 at a time, not byte by byte.
        let mut words = bytes.chunks_exact(8);
        for w in &mut words {
            let mut a = [0u8; 8];
            a.copy_from_slice(w);
            self.write_u64(u64::from_le_bytes(a));
        }
        for &b in words.remainder() {
            self.write_u64(b as u64);
        }
    }
    fn write_u64(&mut self, v: u64) {
        self.0 = (self.0.rotate_left(5) ^ v).wrapping_mul(0x51_7c_c1_b7_27_22_0a_95);
    }
    fn write_i64(&mut self, v: i64) {
        self.write_u64(v as u64);
    }
    fn write_usize(&mut self, v: usize) {
        self.write_u64(v as u64);
    }
    fn finish(&self) -> u64 {
        self.0
    }
}

type CellMap = HashMap<[i64; 3], usize, BuildHasherDefault<CellHasher>>;

/// The distinct points of a [`SortedCloud`] grouped by cells of size `h` (per axis).
pub(crate) struct Grid {
    /// Cloud sorted positions, grouped by cell.
    members: Vec<usize>,
    /// Coordinates and weights in `members` order, so that a cell's points are contiguous.
    xs: Vec<f64>,
    ys: Vec<f64>,
    zs: Vec<f64>,
    ws: Vec<f64>,
    /// Per occupied cell: its key and its range in `members`.
    cells: Vec<([i64; 3], usize, usize)>,
    map: CellMap,
}

impl Grid {
    /// Builds the grid, or `None` when cells of size `h` would be degenerate (zero, or so
    /// small against the cloud's extent that keys lose exactness).
    pub(crate) fn new(raw: &[Point], weight: &[f64], h: [f64; 3]) -> Option<Grid> {
        if raw.is_empty() || !h.iter().all(|v| v.is_finite() && *v > 0.0) {
            return None;
        }
        let (lo, hi) = bounds(raw);
        // (NaN, from an infinite extent, refuses too)
        let cells = |a: usize| (hi[a] - lo[a]) / h[a];
        if (0..3).any(|a| cells(a).is_nan() || cells(a) >= MAX_CELLS_PER_AXIS) {
            return None;
        }
        // Cell indices of 21 bits per axis interleaved into one Morton key: cells sort along
        // a Z-curve, so a cell's neighbours mostly sit nearby in memory.
        let key = |p: &Point| -> u64 {
            let c: [u64; 3] = std::array::from_fn(|a| ((p[a] - lo[a]) / h[a]).floor() as u64);
            spread_bits(c[0]) | (spread_bits(c[1]) << 1) | (spread_bits(c[2]) << 2)
        };
        let mut keyed: Vec<(u64, u32)> = raw
            .par_iter()
            .enumerate()
            .map(|(i, p)| (key(p), i as u32))
            .collect();
        keyed.par_sort_unstable();
        let unpack = |k: u64| -> [i64; 3] { std::array::from_fn(|a| compact_bits(k >> a) as i64) };
        let mut cells = Vec::new();
        let mut start = 0;
        while start < keyed.len() {
            let k = keyed[start].0;
            let mut end = start + 1;
            while end < keyed.len() && keyed[end].0 == k {
                end += 1;
            }
            cells.push((unpack(k), start, end));
            start = end;
        }
        let map: CellMap = cells
            .iter()
            .enumerate()
            .map(|(c, &(k, _, _))| (k, c))
            .collect();
        let members: Vec<usize> = keyed.into_iter().map(|(_, i)| i as usize).collect();
        let xs = members.iter().map(|&i| raw[i][0]).collect();
        let ys = members.iter().map(|&i| raw[i][1]).collect();
        let zs = members.iter().map(|&i| raw[i][2]).collect();
        let ws = members.iter().map(|&i| weight[i]).collect();
        Some(Grid {
            members,
            xs,
            ys,
            zs,
            ws,
            cells,
            map,
        })
    }

    fn members_of(&self, cell: usize) -> &[usize] {
        let (_, s, e) = self.cells[cell];
        &self.members[s..e]
    }

    /// The `members` ranges of the occupied cells of the 3 x 3 x 3 block around `cell`.
    fn block(&self, cell: usize, out: &mut Vec<(usize, usize)>) {
        out.clear();
        let k = self.cells[cell].0;
        for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    if let Some(&c) = self.map.get(&[k[0] + dx, k[1] + dy, k[2] + dz]) {
                        let (_, s, e) = self.cells[c];
                        out.push((s, e));
                    }
                }
            }
        }
    }
}

/// Per-thread work space.
#[derive(Default)]
struct Scratch {
    ranges: Vec<(usize, usize)>,
    /// The current cell's rows, axis by axis.
    rows: [Vec<f64>; 3],
    /// Pair terms since the task last polled the interrupt.
    ticks: usize,
}

/// Runs `per_cell` over every occupied cell in parallel (chunks of cells between interrupt
/// checks; inside a cell the kernels poll it every few thousand pair terms, so that one huge
/// cell stops too) and writes each cell's values to its members' sorted positions.
fn over_cells<F>(grid: &Grid, n: usize, interrupt: Interrupt, per_cell: F) -> Result<Vec<f64>>
where
    F: Fn(usize, &mut Scratch, &Poll) -> Vec<f64> + Sync,
{
    let mut out = vec![0.0; n];
    let ncells = grid.cells.len();
    let poll = Poll::new(interrupt);
    let mut start = 0;
    while start < ncells {
        if poll.check() {
            return Err(Error::Interrupted);
        }
        let end = (start + CELL_CHUNK).min(ncells);
        let values: Vec<Vec<f64>> = (start..end)
            .into_par_iter()
            .map_init(Scratch::default, |s, c| per_cell(c, s, &poll))
            .collect();
        if poll.stopped() {
            return Err(Error::Interrupted);
        }
        for (c, vals) in (start..end).zip(values) {
            for (&q, v) in grid.members_of(c).iter().zip(vals) {
                out[q] = v;
            }
        }
        start = end;
    }
    Ok(out)
}

// ---------------------------------------------------------------------------------------
// Truncated density

/// The rows of one cell, axis by axis, padded to whole vectors with far-away rows.
fn load_rows(cloud: &SortedCloud, grid: &Grid, cell: usize, s: &mut Scratch) -> usize {
    let members = grid.members_of(cell);
    let padded = members.len().div_ceil(ROW_PAD) * ROW_PAD;
    for (a, v) in s.rows.iter_mut().enumerate() {
        v.clear();
        v.extend(members.iter().map(|&i| cloud.points()[i][a]));
        v.resize(padded, PAD);
    }
    members.len()
}

/// The contract's formula in the reference's operation order (divisions, square root):
/// used for cells where the fast kernel met a pair within rounding of the cutoff.
#[inline(always)]
fn density_rows_exact<const FMA: bool>(
    grid: &Grid,
    ra: [f64; 3],
    cutoff: f64,
    s: &Scratch,
    m: usize,
    poll: &Poll,
    ticks: &mut usize,
) -> Vec<f64> {
    let [rx, ry, rz] = &s.rows;
    let mut acc = vec![0.0f64; rx.len()];
    for &(start, end) in &s.ranges {
        for j in start..end {
            if poll.tick(ticks, rx.len()) {
                // Stopped: the caller discards every cell's values.
                return acc;
            }
            let (qx, qy, qz, w) = (grid.xs[j], grid.ys[j], grid.zs[j], grid.ws[j]);
            for (((a, &x), &y), &z) in acc.iter_mut().zip(rx).zip(ry).zip(rz) {
                let dx = (x - qx) / ra[0];
                let dy = (y - qy) / ra[1];
                let dz = (z - qz) / ra[2];
                let d2 = dx * dx + dy * dy + dz * dz;
                let term = w * exp_neg::<FMA>(-4.0 * d2);
                *a += if d2.sqrt() <= cutoff { term } else { 0.0 };
            }
        }
    }
    acc.truncate(m);
    acc
}

/// Rows of a cell handled together against each neighbour: one AVX2 vector of f64 (two
/// half-vectors in the baseline build, half an AVX-512 one). A fixed-size chunk keeps its
/// sums in registers across the whole neighbour loop, and a cell of a few points runs as
/// one vector instead of the scalar remainder of a wider unrolled loop (a chunk of 8 was
/// no faster on the AVX2 machine).
const CHUNK: usize = 4;

/// The cell's density sums, or `None` when some pair lies so close to the cutoff that
/// rounding could decide it (then the caller runs [`density_rows_exact`]). Multiplies by
/// 1/ra and compares d2 against the square of the cutoff instead of dividing and taking a
/// square root per pair (those were most of the time): the terms agree with the exact
/// formula to ~1e-15, and every pair outside a 1e-12 band around the cutoff is decided as
/// the exact formula decides it.
///
/// The rows go in chunks of [`CHUNK`]; each chunk meets every neighbour j in a fixed
/// order, so each row's sum runs over j in the block's order whatever the vector width.
/// When no row of the chunk is within the band's outer edge of j, the chunk's terms are
/// all exactly 0 and the exponential is skipped (adding 0.0 to the sums would not change
/// a bit): with ~4x more candidates in a 27-cell block than pairs within the cutoff, most
/// (chunk, neighbour) meetings are of that kind.
#[inline(always)]
fn density_rows_fast<const FMA: bool>(
    grid: &Grid,
    inv: [f64; 3],
    band: [f64; 2],
    s: &Scratch,
    m: usize,
    poll: &Poll,
    ticks: &mut usize,
) -> Option<Vec<f64>> {
    let [rx, ry, rz] = &s.rows;
    let mut acc = vec![0.0f64; rx.len()];
    // (an integer OR: a floating-point count would be a sequential reduction and keep the
    // loop from vectorising)
    let mut unsure = 0u64;
    let block: usize = s.ranges.iter().map(|&(a, b)| b - a).sum();
    for (((out, cx), cy), cz) in acc
        .chunks_exact_mut(CHUNK)
        .zip(rx.chunks_exact(CHUNK))
        .zip(ry.chunks_exact(CHUNK))
        .zip(rz.chunks_exact(CHUNK))
    {
        if poll.tick(ticks, CHUNK * block) {
            // Stopped: the caller discards every cell's values (and must not retry).
            return Some(acc);
        }
        let x: [f64; CHUNK] = std::array::from_fn(|l| cx[l]);
        let y: [f64; CHUNK] = std::array::from_fn(|l| cy[l]);
        let z: [f64; CHUNK] = std::array::from_fn(|l| cz[l]);
        let mut a = [0.0f64; CHUNK];
        let mut un = [0u64; CHUNK];
        for &(start, end) in &s.ranges {
            for j in start..end {
                let (qx, qy, qz, w) = (grid.xs[j], grid.ys[j], grid.zs[j], grid.ws[j]);
                let d2: [f64; CHUNK] = std::array::from_fn(|l| {
                    let dx = (x[l] - qx) * inv[0];
                    let dy = (y[l] - qy) * inv[1];
                    let dz = (z[l] - qz) * inv[2];
                    dx * dx + dy * dy + dz * dz
                });
                let near = d2.iter().fold(false, |n, &v| n | (v <= band[1]));
                if !near {
                    continue;
                }
                for l in 0..CHUNK {
                    let term = w * exp_neg::<FMA>(-4.0 * d2[l]);
                    a[l] += if d2[l] <= band[0] { term } else { 0.0 };
                    un[l] |= (d2[l] > band[0] && d2[l] <= band[1]) as u64;
                }
            }
        }
        out.copy_from_slice(&a);
        unsure |= un.iter().fold(0, |u, &v| u | v);
    }
    if unsure != 0 {
        return None;
    }
    acc.truncate(m);
    Some(acc)
}

#[inline(always)]
fn density_rows<const FMA: bool>(
    cloud: &SortedCloud,
    grid: &Grid,
    cell: usize,
    ra: [f64; 3],
    cutoff: f64,
    s: &mut Scratch,
    poll: &Poll,
) -> Vec<f64> {
    grid.block(cell, &mut s.ranges);
    let m = load_rows(cloud, grid, cell, s);
    let inv = ra.map(|r| 1.0 / r);
    let c2 = cutoff * cutoff;
    let band = [c2 * (1.0 - 1e-12), c2 * (1.0 + 1e-12)];
    // (the relative-error argument needs normal numbers: extreme radii take the exact path)
    let fast_ok = c2.is_normal() && c2 < 1e300 && inv.iter().all(|v| v.is_normal() && *v < 1e100);
    let mut ticks = std::mem::take(&mut s.ticks);
    let sums = fast_ok
        .then(|| density_rows_fast::<FMA>(grid, inv, band, s, m, poll, &mut ticks))
        .flatten()
        .unwrap_or_else(|| density_rows_exact::<FMA>(grid, ra, cutoff, s, m, poll, &mut ticks));
    s.ticks = ticks;
    sums
}

/// [`density_rows`] of one cell as a [`Kernel`] for the dispatch.
struct CellDensity<'a> {
    cloud: &'a SortedCloud,
    grid: &'a Grid,
    cell: usize,
    ra: [f64; 3],
    cutoff: f64,
    scratch: &'a mut Scratch,
    poll: &'a Poll<'a>,
}

impl Kernel for CellDensity<'_> {
    type Output = Vec<f64>;
    #[inline(always)]
    fn run<const FMA: bool>(self) -> Vec<f64> {
        density_rows::<FMA>(
            self.cloud,
            self.grid,
            self.cell,
            self.ra,
            self.cutoff,
            self.scratch,
            self.poll,
        )
    }
}

/// Eq. 5 truncated at `cutoff` (ra-normalised), on cells of `cutoff * ra`; the result is
/// per sorted position of `cloud`. `None` when the grid would be degenerate.
pub(crate) fn grid_density(
    cloud: &SortedCloud,
    ra: [f64; 3],
    cutoff: f64,
    interrupt: Interrupt,
) -> Option<Result<Vec<f64>>> {
    grid_density_with(cloud, ra, cutoff, isa::detected(), interrupt)
}

/// [`grid_density`] with the kernel built for `level` (or the widest level the CPU
/// supports, if that is narrower).
pub(crate) fn grid_density_with(
    cloud: &SortedCloud,
    ra: [f64; 3],
    cutoff: f64,
    level: Isa,
    interrupt: Interrupt,
) -> Option<Result<Vec<f64>>> {
    let grid = Grid::new(cloud.points(), cloud.weights(), ra.map(|r| r * cutoff))?;
    Some(over_cells(
        &grid,
        cloud.len(),
        interrupt,
        |cell, scratch, poll| {
            isa::run(
                level,
                CellDensity {
                    cloud,
                    grid: &grid,
                    cell,
                    ra,
                    cutoff,
                    scratch,
                    poll,
                },
            )
        },
    ))
}

/// The work guard's pair estimate (python/fruitcluster/_guards.py `density_pairs`) on a
/// sample: the distinct points (exact duplicates count once, as SortedCloud merges them)
/// grouped by cells of `h` metres per axis from their minimum corner, and each cell's
/// points times the points of its 3 x 3 x 3 block. Returns (the sum over cells, the largest
/// cell's product); counts, so exact in f64 below 2^53. `h` must be positive and the cell
/// coordinates within i64 (the guard checks the spread first).
pub fn cell_block_pairs(points: &[Point], h: [f64; 3]) -> (f64, f64) {
    // (+ 0.0: -0.0 and 0.0 are one point, as SortedCloud merges them)
    let mut pts: Vec<Point> = points.iter().map(|p| p.map(|v| v + 0.0)).collect();
    pts.sort_unstable_by(|a, b| {
        a[0].total_cmp(&b[0])
            .then(a[1].total_cmp(&b[1]))
            .then(a[2].total_cmp(&b[2]))
    });
    pts.dedup();
    if pts.is_empty() {
        return (0.0, 0.0);
    }
    let (lo, _) = bounds(&pts);
    let mut counts: CellMap = CellMap::default();
    for p in &pts {
        let key: [i64; 3] = std::array::from_fn(|a| ((p[a] - lo[a]) / h[a]).floor() as i64);
        *counts.entry(key).or_insert(0) += 1;
    }
    let (mut total, mut largest) = (0.0f64, 0.0f64);
    for (k, &own) in &counts {
        let mut block = 0usize;
        for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    block += counts
                        .get(&[k[0] + dx, k[1] + dy, k[2] + dz])
                        .copied()
                        .unwrap_or(0);
                }
            }
        }
        let pairs = (own * block) as f64;
        total += pairs;
        largest = largest.max(pairs);
    }
    (total, largest)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::interrupt::never;
    use crate::isa::supported_levels;
    use crate::spatial::normalised_sq;

    /// Eq. 5 truncated at `cutoff`, by brute force over the original points (std's exp, the
    /// contract's inclusion rule), in the caller's order.
    fn brute(points: &[Point], ra: [f64; 3], cutoff: f64) -> Vec<f64> {
        points
            .iter()
            .map(|p| {
                points
                    .iter()
                    .map(|q| normalised_sq(p, q, &ra))
                    .filter(|d2| d2.sqrt() <= cutoff)
                    .map(|d2| (-4.0 * d2).exp())
                    .sum()
            })
            .collect()
    }

    /// Blobs and a sparse spray, every ninth point an exact copy (weights above 1).
    fn cloud(n: usize, seed: u64) -> Vec<Point> {
        let mut u = crate::test_rng::uniform(seed | 1);
        let mut pts: Vec<Point> = Vec::with_capacity(n);
        while pts.len() < n {
            if pts.len() % 9 == 8 {
                let p = pts[pts.len() / 3];
                pts.push(p);
            } else if pts.len().is_multiple_of(13) {
                pts.push([u() - 0.5, u() - 0.5, 0.2 * u()]);
            } else {
                let blob = (u() * 6.0).floor();
                pts.push([0.1 * blob + 0.03 * u(), 0.04 * u(), 0.02 * u() - 0.3]);
            }
        }
        pts
    }

    fn density_at(pts: &[Point], ra: [f64; 3], cutoff: f64, level: Isa) -> Vec<f64> {
        let cloud = SortedCloud::new(pts, ra.map(|r| 1.0 / r)).unwrap();
        let sorted = grid_density_with(&cloud, ra, cutoff, level, &never)
            .expect("a regular grid")
            .unwrap();
        cloud.to_original(&sorted)
    }

    #[test]
    fn matches_brute_force_at_every_level() {
        for (n, ra, cutoff) in [
            (1, [0.02; 3], 1.0),
            (2000, [0.02; 3], 1.0),
            (1500, [0.02, 0.035, 0.01], 1.5),
            (800, [0.05; 3], 0.3),
        ] {
            let pts = cloud(n, 17 + n as u64);
            let want = brute(&pts, ra, cutoff);
            let base = density_at(&pts, ra, cutoff, Isa::Baseline);
            for level in supported_levels() {
                let got = density_at(&pts, ra, cutoff, level);
                for (i, ((g, w), b)) in got.iter().zip(&want).zip(&base).enumerate() {
                    assert!(
                        (g - w).abs() <= 1e-13 * w,
                        "n={n} {level:?} point {i}: {g} vs {w}"
                    );
                    assert!((g - b).abs() <= 1e-14 * b, "{level:?} vs baseline: {g} {b}");
                }
            }
        }
    }

    #[test]
    fn the_fma_levels_agree_bit_for_bit() {
        // AVX2 and AVX-512 run the same fused operations per row; only the width differs.
        let levels: Vec<Isa> = supported_levels()
            .into_iter()
            .filter(|&l| l > Isa::Baseline)
            .collect();
        let pts = cloud(3000, 5);
        let ra = [0.02, 0.03, 0.025];
        if let Some(&first) = levels.first() {
            let one = density_at(&pts, ra, 1.0, first);
            for &level in &levels[1..] {
                let other = density_at(&pts, ra, 1.0, level);
                assert!(one
                    .iter()
                    .zip(&other)
                    .all(|(a, b)| a.to_bits() == b.to_bits()));
            }
        }
    }

    #[test]
    fn pairs_at_the_cutoff_follow_the_contract() {
        // A lattice whose spacing is exactly the cutoff radius: every neighbour sits on
        // the boundary, within rounding, and the slow exact path must decide it as the
        // contract's formula does.
        let ra = [0.1; 3];
        let pts: Vec<Point> = (0..125)
            .map(|i| {
                [
                    (i % 5) as f64 * 0.1,
                    (i / 5 % 5) as f64 * 0.1,
                    (i / 25) as f64 * 0.1,
                ]
            })
            .collect();
        for level in supported_levels() {
            let got = density_at(&pts, ra, 1.0, level);
            for (g, w) in got.iter().zip(brute(&pts, ra, 1.0)) {
                assert!((g - w).abs() <= 1e-13 * w, "{level:?}: {g} vs {w}");
            }
        }
    }

    /// A check that says stop from its second call on: a kernel that checks only between
    /// chunks of cells runs a single huge cell to the end.
    fn second_call_stops() -> impl Fn() -> bool + Sync {
        let calls = std::sync::atomic::AtomicUsize::new(0);
        move || calls.fetch_add(1, std::sync::atomic::Ordering::Relaxed) >= 1
    }

    #[test]
    fn interrupt_is_polled_inside_one_huge_cell() {
        let pts = cloud(3000, 5);
        let cloud = SortedCloud::new(&pts, [1.0; 3]).unwrap();
        let stop = second_call_stops();
        let got = grid_density(&cloud, [1e3; 3], 1.0, &stop).expect("a grid of one cell");
        assert_eq!(got, Err(Error::Interrupted));
    }

    #[test]
    fn cell_block_pairs_counts_each_cells_block() {
        // Two points in one cell, one in the next, one far away; a duplicate counts once
        // (-0.0 and 0.0 too).
        let pts = [
            [-0.0, 0.0, 0.0],
            [0.0, 0.0, 0.0],
            [0.5, 0.5, 0.5],
            [0.5, 0.5, 0.5],
            [1.5, 0.0, 0.0],
            [9.0, 9.0, 9.0],
        ];
        // cells (0,0,0): 2 points, block 3; (1,0,0): 1, block 3; (9,9,9): 1, block 1
        assert_eq!(cell_block_pairs(&pts, [1.0; 3]), (6.0 + 3.0 + 1.0, 6.0));
        assert_eq!(cell_block_pairs(&[], [1.0; 3]), (0.0, 0.0));
        // by brute force on a random cloud
        let pts = cloud(3000, 11);
        let h = [0.02, 0.03, 0.025];
        let mut d = pts.clone();
        d.sort_by(|a, b| a.partial_cmp(b).unwrap());
        d.dedup();
        let lo: [f64; 3] =
            std::array::from_fn(|a| d.iter().map(|p| p[a]).fold(f64::INFINITY, f64::min));
        let cell = |p: &Point| -> [i64; 3] {
            std::array::from_fn(|a| ((p[a] - lo[a]) / h[a]).floor() as i64)
        };
        let near = |a: [i64; 3], b: [i64; 3]| (0..3).all(|i| (a[i] - b[i]).abs() <= 1);
        let want: usize = d
            .iter()
            .map(|p| d.iter().filter(|q| near(cell(p), cell(q))).count())
            .sum();
        assert_eq!(cell_block_pairs(&pts, h).0, want as f64);
    }

    #[test]
    fn degenerate_cells_are_refused() {
        let pts = cloud(50, 3);
        let w = vec![1.0; pts.len()];
        assert!(Grid::new(&pts, &w, [0.0, 1.0, 1.0]).is_none());
        assert!(Grid::new(&pts, &w, [f64::NAN, 1.0, 1.0]).is_none());
        assert!(Grid::new(&[], &[], [1.0; 3]).is_none());
        // More than 2e6 cells along an axis: the keys would lose their exactness.
        assert!(Grid::new(&pts, &w, [1e-9; 3]).is_none());
        assert!(Grid::new(&pts, &w, [0.01; 3]).is_some());
    }

    #[test]
    fn interrupt_stops() {
        let pts = cloud(40_000, 9);
        let ra = [0.02; 3];
        let cloud = SortedCloud::new(&pts, ra.map(|r| 1.0 / r)).unwrap();
        let got = grid_density(&cloud, ra, 1.0, &|| true).expect("a regular grid");
        assert_eq!(got, Err(Error::Interrupted));
    }
}
