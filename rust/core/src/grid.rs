//! A uniform cell grid over a cloud's distinct points, for the two neighbourhood kernels
//! that dominate the pipeline: the truncated Eq. 5 density and the Eq. 2 k-NN distances.
//!
//! Points are grouped by cell (cells in key order, so neighbouring cells are near in
//! memory); a cell's 27-cell neighbourhood is copied once into a contiguous scratch buffer
//! (structure of arrays) and streamed against the cell's points in a branch-free loop the
//! compiler vectorises. The k-d tree stays as the
//! exact fallback for the rare point whose answer the 27 cells cannot certify.

use crate::error::{Error, Interrupt, Point, Result};
use crate::exact::{exp_neg, kernel, Kernel};
use crate::spatial::{bounds, spread_bits, SortedCloud};
use kiddo::SquaredEuclidean;
use rayon::prelude::*;
use std::collections::HashMap;
use std::hash::{BuildHasherDefault, Hasher};
use std::num::NonZero;

/// Rows of a cell are padded to a multiple of this (one AVX-512 vector of f64).
const ROW_PAD: usize = 8;
/// Coordinate of padding rows: far from everything, with a finite square.
const PAD: f64 = 1e150;
/// Cells processed between two interrupt checks.
const CELL_CHUNK: usize = 1 << 13;
/// Cells per axis must fit the 21 bits of a packed key (else the tree answers).
const MAX_CELLS_PER_AXIS: f64 = 2_000_000.0;

/// The inverse of `spread_bits`: every third bit of `v`, packed.
fn compact_bits(v: u64) -> u64 {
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
pub struct CellHasher(u64);

impl Hasher for CellHasher {
    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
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
pub struct Grid {
    h: [f64; 3],
    lo: [f64; 3],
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
    pub fn new(raw: &[Point], weight: &[f64], h: [f64; 3]) -> Option<Grid> {
        if raw.is_empty() || !h.iter().all(|v| v.is_finite() && *v > 0.0) {
            return None;
        }
        let (lo, hi) = bounds(raw);
        if (0..3).any(|a| !((hi[a] - lo[a]) / h[a] < MAX_CELLS_PER_AXIS)) {
            return None;
        }
        // Cell indices of 21 bits per axis interleaved into one Morton key: cells sort along
        // a Z-curve, so a cell's neighbours mostly sit nearby in memory.
        let key = |p: &Point| -> u64 {
            let c: [u64; 3] = std::array::from_fn(|a| ((p[a] - lo[a]) / h[a]).floor() as u64);
            spread_bits(c[0]) | (spread_bits(c[1]) << 1) | (spread_bits(c[2]) << 2)
        };
        let mut keyed: Vec<(u64, u32)> = raw.par_iter().enumerate().map(|(i, p)| (key(p), i as u32)).collect();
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
        let map: CellMap = cells.iter().enumerate().map(|(c, &(k, _, _))| (k, c)).collect();
        let members: Vec<usize> = keyed.into_iter().map(|(_, i)| i as usize).collect();
        let xs = members.iter().map(|&i| raw[i][0]).collect();
        let ys = members.iter().map(|&i| raw[i][1]).collect();
        let zs = members.iter().map(|&i| raw[i][2]).collect();
        let ws = members.iter().map(|&i| weight[i]).collect();
        Some(Grid { h, lo, members, xs, ys, zs, ws, cells, map })
    }

    fn members_of(&self, cell: usize) -> &[usize] {
        let (_, s, e) = self.cells[cell];
        &self.members[s..e]
    }

    /// The `members` ranges of the occupied cells within `reach` cells of `cell` per axis.
    /// The cell itself comes first (its points are the likeliest nearest).
    fn block(&self, cell: usize, reach: i64, out: &mut Vec<(usize, usize)>) {
        out.clear();
        let (k, own_start, own_end) = self.cells[cell];
        out.push((own_start, own_end));
        for dx in -reach..=reach {
            for dy in -reach..=reach {
                for dz in -reach..=reach {
                    if (dx, dy, dz) == (0, 0, 0) {
                        continue;
                    }
                    if let Some(&c) = self.map.get(&[k[0] + dx, k[1] + dy, k[2] + dz]) {
                        let (_, s, e) = self.cells[c];
                        out.push((s, e));
                    }
                }
            }
        }
    }

    /// Distance from `p` (in cell `cell`) to the boundary of the block of cells within
    /// `reach` of it: any point outside the block is at least this far away.
    fn certified_radius(&self, cell: usize, p: &Point, reach: i64) -> f64 {
        let k = self.cells[cell].0;
        (0..3)
            .map(|a| {
                let cell_lo = self.lo[a] + k[a] as f64 * self.h[a];
                let inside = (p[a] - cell_lo).min(cell_lo + self.h[a] - p[a]).max(0.0);
                inside + reach as f64 * self.h[a]
            })
            .fold(f64::INFINITY, f64::min)
    }
}

/// Per-thread work space.
#[derive(Default)]
struct Scratch {
    ranges: Vec<(usize, usize)>,
    rows: Vec<Point>,
    pick: Vec<(f64, usize)>,
}

/// Runs `per_cell` over every occupied cell in parallel (chunks of cells between interrupt
/// checks) and writes each cell's values to its members' sorted positions.
fn over_cells<F>(grid: &Grid, n: usize, interrupt: Interrupt, per_cell: F) -> Result<Vec<f64>>
where
    F: Fn(usize, &mut Scratch) -> Vec<f64> + Sync,
{
    let mut out = vec![0.0; n];
    let ncells = grid.cells.len();
    let mut start = 0;
    while start < ncells {
        if interrupt() {
            return Err(Error::Interrupted);
        }
        let end = (start + CELL_CHUNK).min(ncells);
        let values: Vec<Vec<f64>> =
            (start..end).into_par_iter().map_init(Scratch::default, |s, c| per_cell(c, s)).collect();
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

#[inline(always)]
fn density_rows<const FMA: bool>(
    cloud: &SortedCloud,
    grid: &Grid,
    cell: usize,
    ra: [f64; 3],
    cutoff: f64,
    s: &mut Scratch,
) -> Vec<f64> {
    grid.block(cell, 1, &mut s.ranges);
    let members = grid.members_of(cell);
    s.rows.clear();
    for &i in members {
        s.rows.push(cloud.raw[i]);
    }
    // Whole vectors only: padding rows sit far away and are dropped at the end.
    s.rows.resize(members.len().div_ceil(ROW_PAD) * ROW_PAD, [PAD; 3]);
    let mut acc = vec![0.0f64; s.rows.len()];
    // For each neighbour j, one element-wise pass over the cell's rows i: the compiler
    // vectorises it over i; each row's sum runs over j in a fixed order.
    for &(start, end) in &s.ranges {
        for j in start..end {
            let (qx, qy, qz, w) = (grid.xs[j], grid.ys[j], grid.zs[j], grid.ws[j]);
            for (a, p) in acc.iter_mut().zip(s.rows.iter()) {
                // The contract's formula, in the same operation order as the reference.
                let dx = (p[0] - qx) / ra[0];
                let dy = (p[1] - qy) / ra[1];
                let dz = (p[2] - qz) / ra[2];
                let d2 = dx * dx + dy * dy + dz * dz;
                let term = w * exp_neg::<FMA>(-4.0 * d2);
                *a += if d2.sqrt() <= cutoff { term } else { 0.0 };
            }
        }
    }
    acc.truncate(members.len());
    acc
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512dq,avx2,fma")]
fn density_rows_avx512(cloud: &SortedCloud, grid: &Grid, cell: usize, ra: [f64; 3], cutoff: f64, s: &mut Scratch) -> Vec<f64> {
    density_rows::<true>(cloud, grid, cell, ra, cutoff, s)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn density_rows_avx2(cloud: &SortedCloud, grid: &Grid, cell: usize, ra: [f64; 3], cutoff: f64, s: &mut Scratch) -> Vec<f64> {
    density_rows::<true>(cloud, grid, cell, ra, cutoff, s)
}

/// Eq. 5 truncated at `cutoff` (ra-normalised), on cells of `cutoff * ra`; the result is
/// per sorted position of `cloud`. `None` when the grid would be degenerate.
pub fn grid_density(cloud: &SortedCloud, ra: [f64; 3], cutoff: f64, interrupt: Interrupt) -> Option<Result<Vec<f64>>> {
    let grid = Grid::new(&cloud.raw, &cloud.weight, ra.map(|r| r * cutoff))?;
    let level = kernel();
    Some(over_cells(&grid, cloud.len(), interrupt, |c, s| match level {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: `kernel()` returned Avx512 only after checking these features at run time.
        Kernel::Avx512 => unsafe { density_rows_avx512(cloud, &grid, c, ra, cutoff, s) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: `kernel()` returned Avx2 only after checking these features at run time.
        Kernel::Avx2 => unsafe { density_rows_avx2(cloud, &grid, c, ra, cutoff, s) },
        _ => density_rows::<false>(cloud, &grid, c, ra, cutoff, s),
    }))
}

// ---------------------------------------------------------------------------------------
// k nearest neighbours

/// Mean distance from sorted position `p` to its k nearest others, with the tree.
pub fn knn_tree(cloud: &SortedCloud, p: usize, k: usize) -> f64 {
    let mut remaining = k as f64 - (cloud.weight[p] - 1.0);
    if remaining <= 0.0 {
        return 0.0;
    }
    let want = NonZero::new((k + 1).min(cloud.len())).unwrap_or(NonZero::<usize>::MIN);
    let mut sum = 0.0;
    for nn in cloud.tree().nearest_n::<SquaredEuclidean>(&cloud.scaled[p], want) {
        let q = nn.item as usize;
        if q == p {
            continue;
        }
        let take = cloud.weight[q].min(remaining);
        sum += take * nn.distance.sqrt();
        remaining -= take;
        if remaining <= 0.0 {
            break;
        }
    }
    sum / k as f64
}

/// The k + 1 nearest of the points in `ranges` to `p`, sorted, into `pick`.
/// Candidates farther than `bound2` (squared) are known not to be among them.
fn nearest_in(
    grid: &Grid,
    ranges: &[(usize, usize)],
    p: &Point,
    keep: usize,
    bound2: f64,
    pick: &mut Vec<(f64, usize)>,
) {
    pick.clear();
    for &(start, end) in ranges {
        for j in start..end {
            let dx = p[0] - grid.xs[j];
            let dy = p[1] - grid.ys[j];
            let dz = p[2] - grid.zs[j];
            let d2 = dx * dx + dy * dy + dz * dz;
            if d2 > bound2 {
                continue;
            }
            if pick.len() == keep {
                match pick.last() {
                    Some(&(worst, _)) if d2 < worst => {
                        pick.pop();
                    }
                    _ => continue,
                }
            }
            // Insertion into the short sorted list, shifting by hand (no memmove call).
            pick.push((d2, j));
            let mut t = pick.len() - 1;
            while t > 0 && pick[t - 1].0 > d2 {
                pick[t] = pick[t - 1];
                t -= 1;
            }
            pick[t] = (d2, j);
        }
    }
}

/// Mean distance from the grid's `pick` (sorted candidates) to the k nearest others of
/// sorted position `i`, and the largest distance used; `None` if the candidates run out.
fn mean_of_pick(grid: &Grid, pick: &[(f64, usize)], i: usize, weight: f64, k: usize) -> Option<(f64, f64)> {
    let mut remaining = k as f64 - (weight - 1.0);
    if remaining <= 0.0 {
        return Some((0.0, 0.0));
    }
    let mut sum = 0.0;
    for &(d2, j) in pick {
        if grid.members[j] == i {
            continue;
        }
        let take = grid.ws[j].min(remaining);
        let d = d2.sqrt();
        sum += take * d;
        remaining -= take;
        if remaining <= 0.0 {
            return Some((sum / k as f64, d));
        }
    }
    None
}

/// Mean k-NN distances of one cell's points: from the 27-cell block, then the 125-cell
/// block, then the tree, whichever first certifies the answer.
fn knn_rows(cloud: &SortedCloud, grid: &Grid, cell: usize, k: usize, s: &mut Scratch) -> Vec<f64> {
    grid.block(cell, 1, &mut s.ranges);
    let keep = k + 1;
    let mut out = Vec::with_capacity(grid.members_of(cell).len());
    let mut wide: Vec<(usize, usize)> = Vec::new();
    // The previous point's k + 1 nearest candidates bound this point's: they all lie within
    // (their farthest distance + the distance between the two points), by the triangle
    // inequality, so farther candidates can be skipped without a look.
    let mut previous: Option<(Point, f64)> = None;
    for &i in grid.members_of(cell) {
        let p = cloud.raw[i];
        let bound2 = match previous {
            Some((q, reach)) => {
                let b = reach + crate::spatial::euclidean_sq(&p, &q).sqrt();
                b * b * (1.0 + 1e-12)
            }
            None => f64::INFINITY,
        };
        nearest_in(grid, &s.ranges, &p, keep, bound2, &mut s.pick);
        previous = match s.pick.last() {
            Some(&(d2, _)) if s.pick.len() == keep => Some((p, d2.sqrt())),
            _ => None,
        };
        let mut answer = mean_of_pick(grid, &s.pick, i, cloud.weight[i], k)
            .filter(|&(_, last)| last <= grid.certified_radius(cell, &p, 1));
        if answer.is_none() {
            if wide.is_empty() {
                grid.block(cell, 2, &mut wide);
            }
            nearest_in(grid, &wide, &p, keep, f64::INFINITY, &mut s.pick);
            answer = mean_of_pick(grid, &s.pick, i, cloud.weight[i], k)
                .filter(|&(_, last)| last <= grid.certified_radius(cell, &p, 2));
        }
        out.push(match answer {
            Some((mean, _)) => mean,
            None => knn_tree(cloud, i, k),
        });
    }
    out
}

/// A cell size for k-NN: about k / 2 points per occupied cell, found from the occupancy
/// of trial grids (surfaces: occupancy grows as the square of the cell size).
fn knn_cell_size(raw: &[Point], k: usize) -> f64 {
    let (lo, hi) = bounds(raw);
    let extent = (0..3).map(|a| hi[a] - lo[a]).fold(0.0_f64, f64::max);
    let n = raw.len() as f64;
    if !(extent > 0.0) {
        return 0.0;
    }
    let target = (k as f64 / 2.0).max(1.0);
    let mut h = (extent / n.sqrt()).max(extent / MAX_CELLS_PER_AXIS * 2.0);
    for _ in 0..4 {
        let mut occupied: std::collections::HashSet<u64, BuildHasherDefault<CellHasher>> = Default::default();
        for p in raw {
            let c: [u64; 3] = std::array::from_fn(|a| ((p[a] - lo[a]) / h).floor() as u64);
            occupied.insert((c[0] << 42) | (c[1] << 21) | c[2]);
        }
        let occupancy = n / occupied.len() as f64;
        let next = (h * (target / occupancy).sqrt()).max(extent / MAX_CELLS_PER_AXIS * 2.0);
        if (next / h - 1.0).abs() < 0.1 {
            return next;
        }
        h = next;
    }
    h
}

/// Mean distance to the k nearest other points for every sorted position of `cloud`
/// (tree in caller units), from a cell grid sized for about k / 2 points per cell.
pub fn grid_knn(cloud: &SortedCloud, k: usize, interrupt: Interrupt) -> Result<Vec<f64>> {
    let n = cloud.len();
    let h = knn_cell_size(&cloud.raw, k);
    match Grid::new(&cloud.raw, &cloud.weight, [h; 3]) {
        Some(grid) => over_cells(&grid, n, interrupt, |c, s| knn_rows(cloud, &grid, c, k, s)),
        None => {
            let mut out = vec![0.0; n];
            for (chunk_index, chunk) in out.chunks_mut(crate::spatial::CHUNK).enumerate() {
                if interrupt() {
                    return Err(Error::Interrupted);
                }
                let start = chunk_index * crate::spatial::CHUNK;
                chunk.par_iter_mut().enumerate().for_each(|(j, o)| *o = knn_tree(cloud, start + j, k));
            }
            Ok(out)
        }
    }
}
