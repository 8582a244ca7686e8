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
use crate::spatial::SortedCloud;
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
/// Largest cell index per axis (keeps keys exact and the grid meaningful).
const MAX_CELLS_PER_AXIS: f64 = 1e12;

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
    /// Per occupied cell: its key and its range in `members`.
    cells: Vec<([i64; 3], usize, usize)>,
    map: CellMap,
}

impl Grid {
    /// Builds the grid, or `None` when cells of size `h` would be degenerate (zero, or so
    /// small against the cloud's extent that keys lose exactness).
    pub fn new(raw: &[Point], h: [f64; 3]) -> Option<Grid> {
        if raw.is_empty() || !h.iter().all(|v| v.is_finite() && *v > 0.0) {
            return None;
        }
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        for p in raw {
            for a in 0..3 {
                lo[a] = lo[a].min(p[a]);
                hi[a] = hi[a].max(p[a]);
            }
        }
        if (0..3).any(|a| !((hi[a] - lo[a]) / h[a] < MAX_CELLS_PER_AXIS)) {
            return None;
        }
        let key = |p: &Point| -> [i64; 3] { std::array::from_fn(|a| ((p[a] - lo[a]) / h[a]).floor() as i64) };
        let mut keyed: Vec<([i64; 3], usize)> = raw.par_iter().enumerate().map(|(i, p)| (key(p), i)).collect();
        keyed.par_sort_unstable();
        let mut cells = Vec::new();
        let mut start = 0;
        while start < keyed.len() {
            let k = keyed[start].0;
            let mut end = start + 1;
            while end < keyed.len() && keyed[end].0 == k {
                end += 1;
            }
            cells.push((k, start, end));
            start = end;
        }
        let map: CellMap = cells.iter().enumerate().map(|(c, &(k, _, _))| (k, c)).collect();
        let members = keyed.into_iter().map(|(_, i)| i).collect();
        Some(Grid { h, lo, members, cells, map })
    }

    fn members_of(&self, cell: usize) -> &[usize] {
        let (_, s, e) = self.cells[cell];
        &self.members[s..e]
    }

    /// Copies the points of the 27 cells around `cell` into `scratch`.
    fn gather(&self, cloud: &SortedCloud, cell: usize, scratch: &mut Scratch) {
        scratch.clear();
        let k = self.cells[cell].0;
        for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    if let Some(&c) = self.map.get(&[k[0] + dx, k[1] + dy, k[2] + dz]) {
                        for &q in self.members_of(c) {
                            scratch.push(cloud.raw[q], cloud.weight[q], q);
                        }
                    }
                }
            }
        }
    }

    /// Distance from `p` (in cell `cell`) to the boundary of its 27-cell block: any point
    /// outside the block is at least this far away.
    fn certified_radius(&self, cell: usize, p: &Point) -> f64 {
        let k = self.cells[cell].0;
        (0..3)
            .map(|a| {
                let cell_lo = self.lo[a] + k[a] as f64 * self.h[a];
                let inside = (p[a] - cell_lo).min(cell_lo + self.h[a] - p[a]).max(0.0);
                inside + self.h[a]
            })
            .fold(f64::INFINITY, f64::min)
    }
}

/// The neighbourhood of one cell, axis by axis.
#[derive(Default)]
struct Scratch {
    x: Vec<f64>,
    y: Vec<f64>,
    z: Vec<f64>,
    w: Vec<f64>,
    pos: Vec<usize>,
    rows: Vec<Point>,
    pick: Vec<(f64, usize)>,
}

impl Scratch {
    fn clear(&mut self) {
        self.x.clear();
        self.y.clear();
        self.z.clear();
        self.w.clear();
        self.pos.clear();
    }
    fn push(&mut self, p: Point, w: f64, pos: usize) {
        self.x.push(p[0]);
        self.y.push(p[1]);
        self.z.push(p[2]);
        self.w.push(w);
        self.pos.push(pos);
    }
    /// Number of gathered points.
    fn len(&self) -> usize {
        self.pos.len()
    }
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
    grid.gather(cloud, cell, s);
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
    for j in 0..s.len() {
        let (qx, qy, qz, w) = (s.x[j], s.y[j], s.z[j], s.w[j]);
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
    let grid = Grid::new(&cloud.raw, ra.map(|r| r * cutoff))?;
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
    for nn in cloud.tree.nearest_n::<SquaredEuclidean>(&cloud.scaled[p], want) {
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

/// Mean k-NN distances of one cell's points from its 27-cell block, falling back to the
/// tree where the block cannot certify the answer.
fn knn_rows(cloud: &SortedCloud, grid: &Grid, cell: usize, k: usize, s: &mut Scratch) -> Vec<f64> {
    grid.gather(cloud, cell, s);
    let m = s.len();
    grid.members_of(cell)
        .iter()
        .map(|&i| {
            let p = cloud.raw[i];
            let mut remaining = k as f64 - (cloud.weight[i] - 1.0);
            if remaining <= 0.0 {
                return 0.0;
            }
            // The k + 1 nearest candidates, kept sorted while scanning.
            let keep = (k + 1).min(m);
            s.pick.clear();
            for j in 0..m {
                let dx = p[0] - s.x[j];
                let dy = p[1] - s.y[j];
                let dz = p[2] - s.z[j];
                let d2 = dx * dx + dy * dy + dz * dz;
                if s.pick.len() == keep {
                    match s.pick.last() {
                        Some(&(worst, _)) if d2 < worst => {
                            s.pick.pop();
                        }
                        _ => continue,
                    }
                }
                let at = s.pick.partition_point(|&(e, _)| e <= d2);
                s.pick.insert(at, (d2, j));
            }
            let mut sum = 0.0;
            let mut last = 0.0f64;
            for &(d2, j) in s.pick.iter() {
                if s.pos[j] == i {
                    continue;
                }
                let take = s.w[j].min(remaining);
                let d = d2.sqrt();
                sum += take * d;
                last = d;
                remaining -= take;
                if remaining <= 0.0 {
                    break;
                }
            }
            if remaining > 0.0 || last > grid.certified_radius(cell, &p) {
                return knn_tree(cloud, i, k);
            }
            sum / k as f64
        })
        .collect()
}

/// Mean distance to the k nearest other points for every sorted position of `cloud`
/// (tree in caller units). The cell size is the 75th percentile of the k-NN distance of a
/// sample, so most points are certified by their 27-cell block.
pub fn grid_knn(cloud: &SortedCloud, k: usize, interrupt: Interrupt) -> Result<Vec<f64>> {
    let n = cloud.len();
    let stride = (n / 2048).max(1);
    let mut sample: Vec<f64> = (0..n).step_by(stride).map(|p| kth_distance(cloud, p, k)).collect();
    sample.sort_by(|a, b| a.total_cmp(b));
    let h = sample.get(sample.len() * 3 / 4).copied().unwrap_or(0.0);
    match Grid::new(&cloud.raw, [h; 3]) {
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

/// Distance from sorted position `p` to its (k+1)-th nearest distinct point (itself first).
fn kth_distance(cloud: &SortedCloud, p: usize, k: usize) -> f64 {
    let want = NonZero::new((k + 1).min(cloud.len())).unwrap_or(NonZero::<usize>::MIN);
    cloud
        .tree
        .nearest_n::<SquaredEuclidean>(&cloud.scaled[p], want)
        .last()
        .map(|nn| nn.distance.sqrt())
        .unwrap_or(0.0)
}

