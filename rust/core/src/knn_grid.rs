//! Exact k-nearest-neighbour mean distances (Eq. 2) on the cells of the cloud's own Morton
//! order.
//!
//! Why: a k-d tree query for k = 16 costs ~2.5 us at 1e6 points (a descent, a heap, a
//! branch per candidate), while a plant scan is a surface whose k nearest neighbours sit in
//! the few cells around each point.
//!
//! Cells: [`SortedCloud`] sorts its distinct points by Morton key (21 bits per axis over the
//! bounding cube), so the points of any power-of-two cell (a key prefix) are one contiguous
//! range of sorted positions: no second sort, and each coarser level is the finer one's
//! runs merged. The level is chosen from the data ([`choose_level`]) so that the median
//! point shares its cell with about k others, on surfaces, lines and volumes alike.
//!
//! Kernel ([`cell_knn`]): each cell copies the points of its 3 x 3 x 3 block of cells ONCE
//! into contiguous buffers (one per axis); each of its points streams them in a loop the
//! compiler vectorises, marks the candidates under a threshold in bit masks, and ranks the
//! few it keeps by counting, 16 or 32 at a time. Neighbour cells come from the parents'
//! blocks ([`cascade`]), so only every few cells look cells up in a hash map.
//!
//! Exactness: every point outside a block is at least `s + margin` from the point (`s` the
//! cell size, `margin` its distance to the nearest face of its cell), so the kernel takes
//! neighbours only from within that radius. The ~5 % of points whose k nearest reach
//! beyond it (sparse points, outliers, edges) try the block of their cell's parent (cells
//! twice as wide, already at hand through [`cascade`]); the ~2.5 % still unanswered get a
//! best-first descent of the levels ([`best_first`]), bounded by what their blocks already
//! found. A block too full to be
//! worth streaming (a dense knot finer than the finest cell) leaves its points to the
//! k-d tree, or, for a handful of points, to a scan of the whole cloud.
//!
//! Bit-identical results whatever the path and the thread count: squared distances use one
//! formula (`(dx*dx + dy*dy) + dz*dz` on the caller's coordinates, even where the tree found
//! the candidates), and every path applies one rule
//! ([`canonical_mean`]): ties at the k-th distance go to the lowest sorted positions, and the
//! k distances are summed in ascending sorted position (the order of the block's candidates,
//! so the kernel sums without sorting them), so neither the order in which candidates were
//! met nor how many equidistant points a search kept can change a bit. Thresholds and
//! guesses change only how much work a point takes.

use crate::error::{Error, Interrupt, Point, Result};
use crate::exact::{kernel, Kernel};
use crate::grid::{compact_bits, CellHasher};
use crate::spatial::{euclidean_sq, spread_bits, MortonFrame, SortedCloud, CHUNK};
use kiddo::SquaredEuclidean;
use rayon::prelude::*;
use std::cmp::Reverse;
use std::collections::{BinaryHeap, HashMap};
use std::hash::BuildHasherDefault;
use std::num::NonZero;
use std::sync::OnceLock;

/// Bits per axis of the Morton keys (as in spatial.rs).
const LEVELS: u32 = 21;
/// Cells handed to one rayon task (a few hundred points: enough to amortise the task).
const BLOCK: usize = 32;
/// Cells processed between two interrupt checks.
const CELL_CHUNK: usize = 1 << 13;
/// Median number of distinct points per occupied cell aimed at, per neighbour asked for.
const PER_CELL_PER_K: f64 = 0.75;
/// Blocks with more candidates than this (or 64 k) leave their points to the tree:
/// streaming them would cost more than a tree query.
const MAX_CANDIDATES: usize = 4096;
/// Cells of at most this many points are scanned whole by [`best_first`] rather than opened.
const LEAF: usize = 32;
/// Levels above the finest through which the blocks are derived ([`cascade`]).
const CASCADE: usize = 3;
/// Levels above the finest whose blocks [`cell_knn`] tries for the points its own block
/// cannot answer.
const RETRY_LEVELS: usize = 1;
/// Levels above the finest that [`best_first`] starts from (cells 8 times as wide); the
/// few points whose neighbours lie farther start again from the root.
const SEARCH_LEVELS: usize = 3;
/// Up to this many points the grid gives up on are answered by streaming the whole cloud
/// (about a millisecond each at 1e6 points) rather than from a tree built for them.
const BRUTE_MAX: usize = 64;
/// The value of a point the finest level could not answer is minus an upper bound of the
/// squared distance to its farthest needed neighbour, or this when none is known.
const UNBOUNDED: f64 = f64::NEG_INFINITY;
/// No cell.
const NONE: u32 = u32::MAX;

/// For a child in octant `o` of its parent, and each of its 27 block offsets: the parent's
/// block entry holding that neighbour and the neighbour's octant within it.
const CHILD_BLOCK: [[(u8, u8); 27]; 8] = {
    let mut table = [[(0u8, 0u8); 27]; 8];
    let mut o = 0;
    while o < 8 {
        let mut i = 0;
        while i < 27 {
            let d = [
                (i / 9) as i64 - 1,
                (i / 3 % 3) as i64 - 1,
                (i % 3) as i64 - 1,
            ];
            let mut at = 0;
            let mut oc = 0;
            let mut a = 0;
            while a < 3 {
                let t = ((o >> a) & 1) as i64 + d[a];
                // The parent one step down for t = -1, the same for 0 and 1, one up for 2.
                let up = if t < 0 {
                    0
                } else if t < 2 {
                    1
                } else {
                    2
                };
                at = at * 3 + up;
                oc |= (((t + 2) & 1) as u8) << a;
                a += 1;
            }
            table[o][i] = (at as u8, oc);
            i += 1;
        }
        o += 1;
    }
    table
};
/// The value of a point the grid gives up on (its block is overfull): the tree answers it.
const TREE: f64 = f64::INFINITY;

type CellMap = HashMap<u64, u32, BuildHasherDefault<CellHasher>>;

/// The Morton quantisation of the sorted cloud's keys, and the keys.
struct Frame<'a> {
    keys: &'a [u64],
    lo: Point,
    /// Finest (level 21) cells per caller unit.
    scale: f64,
    /// An absolute slack far above the rounding of cell boxes and of the tree coordinates
    /// against the caller's (a few ulps of the largest coordinate and of the extent).
    slack: f64,
}

impl Frame<'_> {
    /// `None` for a single distinct point, or if the keys are not sorted (never: the cloud
    /// was sorted by them) or the scale is not finite.
    fn new(cloud: &SortedCloud) -> Option<Frame<'_>> {
        let keys = &cloud.keys[..];
        if !keys.windows(2).all(|w| w[0] <= w[1]) {
            return None;
        }
        let m = &cloud.morton;
        if !(m.extent > 0.0 && m.scale.is_finite() && m.scale > 0.0) {
            return None;
        }
        Some(Frame {
            keys,
            lo: m.lo,
            scale: m.scale,
            slack: slack(m),
        })
    }
}

/// An absolute slack (caller units) far above the rounding of cell boxes and of the tree
/// coordinates against the caller's: a few ulps of the largest coordinate and of the extent.
fn slack(m: &MortonFrame) -> f64 {
    let largest = (0..3)
        .map(|a| m.lo[a].abs().max(m.hi[a].abs()))
        .fold(0.0_f64, f64::max);
    64.0 * f64::EPSILON * (largest + m.extent)
}

/// One occupied cell: its key prefix, its range of sorted positions, its lowest corner
/// (caller units) and, above the finest level, its range of cells one level finer.
#[derive(Clone, Copy)]
struct Cell {
    prefix: u64,
    start: usize,
    end: usize,
    lo: Point,
    first: u32,
    last: u32,
    /// Above the finest level: which of the eight child octants are occupied.
    octants: u8,
    /// Below the top level built: the parent's index one level up.
    parent: u32,
}

/// The occupied cells of one Morton level (cells of 2^-level of the bounding cube).
struct Level {
    level: u32,
    /// Edge of a cell, caller units.
    size: f64,
    cells: Vec<Cell>,
    /// Prefix -> index in `cells`; only occupied cells, so at most one entry per point.
    /// Built on first use: only the top level built is ever looked up (the others derive
    /// their blocks from it, [`cascade`]).
    map: OnceLock<CellMap>,
}

impl Level {
    /// Fills in the corners and the map.
    fn with_cells(frame: &Frame, level: u32, mut cells: Vec<Cell>) -> Level {
        let shift = LEVELS - level;
        cells.par_iter_mut().for_each(|cell| {
            let index = Level::index(cell.prefix);
            cell.lo =
                std::array::from_fn(|a| frame.lo[a] + (index[a] << shift) as f64 / frame.scale);
        });
        let size = (1u64 << shift) as f64 / frame.scale;
        Level {
            level,
            size,
            cells,
            map: OnceLock::new(),
        }
    }

    /// Prefix -> index in `cells`.
    fn map(&self) -> &CellMap {
        self.map.get_or_init(|| {
            self.cells
                .iter()
                .enumerate()
                .map(|(c, cell)| (cell.prefix, c as u32))
                .collect()
        })
    }

    /// The cells of `level`, from the keys: runs of equal prefixes.
    fn new(frame: &Frame, level: u32) -> Level {
        let shift = 3 * (LEVELS - level);
        let keys = frame.keys;
        // Each part of the keys lists the runs that start in it (in order, so the parts'
        // lists concatenate into the sequential one).
        let cells: Vec<Cell> = (0..keys.len().div_ceil(PART))
            .into_par_iter()
            .flat_map_iter(|part| {
                runs_in_part(keys, shift, part).map(|(start, end)| Cell {
                    prefix: keys[start] >> shift,
                    start,
                    end,
                    lo: [0.0; 3],
                    first: 0,
                    last: 0,
                    octants: 0,
                    parent: NONE,
                })
            })
            .collect();
        Level::with_cells(frame, level, cells)
    }

    /// The next level up (cells twice as wide): runs of this level's cells merged.
    fn coarser(&self, frame: &Frame) -> Level {
        let mut cells: Vec<Cell> = Vec::new();
        for (c, cell) in self.cells.iter().enumerate() {
            let prefix = cell.prefix >> 3;
            let octant = 1u8 << (cell.prefix & 7);
            match cells.last_mut() {
                Some(last) if last.prefix == prefix => {
                    last.end = cell.end;
                    last.last = c as u32 + 1;
                    last.octants |= octant;
                }
                _ => cells.push(Cell {
                    prefix,
                    start: cell.start,
                    end: cell.end,
                    lo: [0.0; 3],
                    first: c as u32,
                    last: c as u32 + 1,
                    octants: octant,
                    parent: NONE,
                }),
            }
        }
        Level::with_cells(frame, self.level - 1, cells)
    }

    /// Cell indices per axis of a prefix.
    fn index(prefix: u64) -> [u64; 3] {
        std::array::from_fn(|a| compact_bits(prefix >> a))
    }

    /// The 3 x 3 x 3 block around cell `c` by hash lookups: entry `9 (dx + 1) + 3 (dy + 1) +
    /// (dz + 1)` is the neighbour at offset (dx, dy, dz), `NONE` where unoccupied.
    fn block27(&self, c: usize) -> [u32; 27] {
        let index = Level::index(self.cells[c].prefix);
        let top = 1i64 << self.level;
        let mut out = [NONE; 27];
        for (i, o) in out.iter_mut().enumerate() {
            let d = [
                (i / 9) as i64 - 1,
                (i / 3 % 3) as i64 - 1,
                (i % 3) as i64 - 1,
            ];
            let n: [i64; 3] = std::array::from_fn(|a| index[a] as i64 + d[a]);
            if n.iter().all(|&v| v >= 0 && v < top) {
                let key = spread_bits(n[0] as u64)
                    | (spread_bits(n[1] as u64) << 1)
                    | (spread_bits(n[2] as u64) << 2);
                if let Some(&found) = self.map().get(&key) {
                    *o = found;
                }
            }
        }
        out
    }

    /// The block of `child` (a cell one level finer, `fine`) from the block of its parent
    /// here, without a lookup: each neighbour of the child is a child of one of the
    /// parent's neighbours, found through that cell's occupied octants.
    fn child_block27(&self, parent_block: &[u32; 27], fine: &Level, child: usize) -> [u32; 27] {
        let table = &CHILD_BLOCK[(fine.cells[child].prefix & 7) as usize];
        let mut out = [NONE; 27];
        for (slot, &(at, oc)) in out.iter_mut().zip(table) {
            let q = parent_block[at as usize];
            if q != NONE {
                let qc = &self.cells[q as usize];
                if qc.octants & (1 << oc) != 0 {
                    *slot = qc.first + (qc.octants & ((1u8 << oc) - 1)).count_ones();
                }
            }
        }
        out
    }

    /// The box of cell `c` (caller units): lowest and highest coordinate per axis.
    fn cell_box(&self, c: usize) -> (Point, Point) {
        let lo = self.cells[c].lo;
        (lo, lo.map(|v| v + self.size))
    }

    /// The radius (caller units) within which the block around a cell with box `(lo, hi)`
    /// holds every point near `p`: the cell size plus `p`'s distance to the nearest face of
    /// its cell, less a slack far above the rounding of the keys (a few ulps of 2^21 finest
    /// cells) and of the coordinates (`frame.slack`).
    #[inline]
    fn certified_radius(&self, frame: &Frame, (lo, hi): &(Point, Point), p: &Point) -> f64 {
        let mut margin = f64::INFINITY;
        for a in 0..3 {
            margin = margin.min(p[a] - lo[a]).min(hi[a] - p[a]);
        }
        (self.size + margin.max(0.0)) - (1e-6 * self.size + frame.slack)
    }
}

/// Squared distances from `p` to the nearest and the farthest point of the box
/// `[lo, lo + size]` (nearest 0 inside).
#[inline]
fn box_distances_sq(p: &Point, lo: &Point, size: f64) -> (f64, f64) {
    let (mut near, mut far) = (0.0, 0.0);
    for a in 0..3 {
        let below = lo[a] - p[a];
        let above = p[a] - (lo[a] + size);
        let d = below.max(above).max(0.0);
        let f = (-below).max(-above);
        near += d * d;
        far += f * f;
    }
    (near, far)
}

/// Keys per part when runs of equal prefixes are found in parallel ([`runs_in_part`]).
const PART: usize = 1 << 16;

/// The runs of equal prefixes (`key >> shift`) of the sorted `keys` that start in `part`
/// (positions `part * PART ..`), as ranges of positions, in order; the last may reach past
/// the part. Every run starts in exactly one part, so the parts' runs together are the
/// sequential list, whatever the thread count.
fn runs_in_part(
    keys: &[u64],
    shift: u32,
    part: usize,
) -> impl Iterator<Item = (usize, usize)> + '_ {
    let end_of_part = ((part + 1) * PART).min(keys.len());
    let mut start = part * PART;
    // A run continued from the part before belongs to that part.
    while start > 0 && start < end_of_part && keys[start] >> shift == keys[start - 1] >> shift {
        start += 1;
    }
    std::iter::from_fn(move || {
        if start >= end_of_part {
            return None;
        }
        let prefix = keys[start] >> shift;
        let mut end = start + 1;
        while end < keys.len() && keys[end] >> shift == prefix {
            end += 1;
        }
        let run = (start, end);
        start = end;
        Some(run)
    })
}

/// The median, over the sorted points, of how many of them share their cell at `level`.
fn median_occupancy(keys: &[u64], level: u32) -> usize {
    const CAP: usize = 1 << 12;
    let shift = 3 * (LEVELS - level);
    // Histogram of the run lengths (weighted by length), each part of the keys counting the
    // runs that start in it: integer sums, whatever the thread count.
    let hist = (0..keys.len().div_ceil(PART))
        .into_par_iter()
        .map(|part| {
            let mut hist = vec![0usize; CAP + 1];
            for (start, end) in runs_in_part(keys, shift, part) {
                hist[(end - start).min(CAP)] += end - start;
            }
            hist
        })
        .reduce(
            || vec![0usize; CAP + 1],
            |mut a, b| {
                a.iter_mut().zip(&b).for_each(|(x, y)| *x += y);
                a
            },
        );
    let half = keys.len().div_ceil(2);
    let mut seen = 0;
    for (len, &count) in hist.iter().enumerate() {
        seen += count;
        if seen >= half {
            return len;
        }
    }
    CAP
}

/// The level whose median occupancy is nearest (in ratio) to `PER_CELL_PER_K * k`.
///
/// Measured rather than assumed: plant scans are surfaces (occupancy grows as s^2), but a
/// line of points grows as s and a noisy volume as s^3. The median ignores a minority of
/// sparse points (outliers, the far edge of a scan), which coarser levels answer. Occupancy
/// only grows towards coarser levels, so a binary search finds the crossing.
fn choose_level(keys: &[u64], k: usize) -> u32 {
    let target = (PER_CELL_PER_K * k as f64).max(2.0);
    // Each level's median counted once (a pass over the keys each).
    let mut known = [None; LEVELS as usize + 1];
    let mut occupancy = |level: u32| {
        *known[level as usize].get_or_insert_with(|| median_occupancy(keys, level)) as f64
    };
    // Finest level whose median occupancy still reaches the target (level 0 holds all).
    let (mut coarse, mut fine) = (0u32, LEVELS + 1);
    while fine - coarse > 1 {
        let mid = (coarse + fine) / 2;
        if occupancy(mid) >= target {
            coarse = mid;
        } else {
            fine = mid;
        }
    }
    if coarse == LEVELS {
        return LEVELS;
    }
    let above = occupancy(coarse) / target;
    let below = target / occupancy(coarse + 1);
    if above <= below {
        coarse
    } else {
        coarse + 1
    }
}

/// A candidate neighbour: its sorted position, squared distance and copies (weight).
type Cand = (usize, f64, f64);

/// The k-NN mean of a point from `cands`, `need` copies wanted (k less the point's own other
/// copies), with the squared distance of the farthest neighbour used; `None` if the
/// candidates hold fewer copies. `cands` (reordered here) must hold every other point
/// within that distance.
///
/// The canonical rule every path follows, so that results are bit-identical whatever
/// answered a point: the neighbours are the points nearer than the `need`-th copy's
/// distance t, then copies at exactly t by ascending sorted position; their square roots
/// (times the copies taken) are summed in ascending sorted position. Neither the order in
/// which candidates were met nor how many equidistant ones a search kept can change a bit.
// (Out of line: the grid kernel takes it only for copies and ties, and its two sorts would
// otherwise be inlined into the kernel's hot loop.)
#[inline(never)]
fn canonical_mean(cands: &mut [Cand], need: f64, k: usize) -> Option<(f64, f64)> {
    cands.sort_unstable_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
    let mut remaining = need;
    let mut taken = 0;
    let mut farthest = 0.0;
    for c in cands.iter_mut() {
        if remaining <= 0.0 {
            break;
        }
        c.2 = c.2.min(remaining);
        remaining -= c.2;
        farthest = c.1;
        taken += 1;
    }
    if remaining > 0.0 {
        return None;
    }
    let chosen = &mut cands[..taken];
    chosen.sort_unstable_by_key(|c| c.0);
    let sum = chosen.iter().fold(0.0, |sum, c| sum + c.2 * c.1.sqrt());
    Some((sum / k as f64, farthest))
}

/// The squared distance within which the first of `best` (ascending squared distance, with
/// their copies) hold `need` copies, and how many of them lie within it (ties included).
fn enough_within(best: &[(f64, usize)], weight: &[f64], need: f64) -> Option<(f64, usize)> {
    let mut copies = 0.0;
    for (i, &(d2, j)) in best.iter().enumerate() {
        copies += weight[j];
        if copies >= need {
            let end = i + 1 + best[i + 1..].iter().take_while(|b| b.0 == d2).count();
            return Some((d2, end));
        }
    }
    None
}

/// Copies of other points wanted: k less the point's own other copies (at distance 0).
#[inline]
fn wanted(weight: f64, k: usize) -> f64 {
    k as f64 - (weight - 1.0)
}

/// The k-NN mean of sorted position `p` from the tree (exact; for what the grid gives up).
fn tree_knn(cloud: &SortedCloud, p: usize, k: usize) -> f64 {
    let remaining = wanted(cloud.weight[p], k);
    if remaining <= 0.0 {
        return 0.0;
    }
    // k + 1 distinct points, the query included, always hold enough copies.
    let want = NonZero::new((k + 1).min(cloud.len())).unwrap_or(NonZero::<usize>::MIN);
    let (query, q) = (&cloud.scaled()[p], &cloud.raw[p]);
    let mut nn: Vec<(f64, usize)> = cloud
        .tree()
        .nearest_n::<SquaredEuclidean>(query, want)
        .into_iter()
        .filter(|nn| nn.item as usize != p)
        .map(|nn| {
            (
                euclidean_sq(q, &cloud.raw[nn.item as usize]),
                nn.item as usize,
            )
        })
        .collect();
    nn.sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    let Some((kth2, _)) = enough_within(&nn, &cloud.weight, remaining) else {
        return 0.0;
    };
    // Every point as near as the farthest needed one (the tree's k + 1 may have left out
    // some at exactly that distance); the radius widened far above the rounding of tree
    // coordinates against the caller's and of the tree's distance formula, then cut by
    // the kernel's.
    let radius = kth2.sqrt() * (1.0 + 1e-9) + 2.0 * slack(&cloud.morton);
    let mut cands: Vec<Cand> = cloud
        .within(query, radius)
        .filter(|&j| j != p)
        .map(|j| (j, euclidean_sq(q, &cloud.raw[j]), cloud.weight[j]))
        .filter(|c| c.1 <= kth2)
        .collect();
    canonical_mean(&mut cands, remaining, k).map_or(0.0, |m| m.0)
}

/// The k-NN mean of sorted position `p` by streaming the whole cloud: for the few points the
/// grid gives up on, when that is cheaper than building the tree.
fn brute_knn(cloud: &SortedCloud, p: usize, k: usize) -> f64 {
    let need = wanted(cloud.weight[p], k);
    if need <= 0.0 {
        return 0.0;
    }
    // Every point holds at least one copy: the nearest `need` others suffice to find the
    // farthest needed distance (kept in ascending order; ties at it are collected below).
    let m = need as usize;
    let q = cloud.raw[p];
    let mut best: Vec<(f64, usize)> = Vec::with_capacity(m + 1);
    for (j, c) in cloud.raw.iter().enumerate() {
        let d2 = euclidean_sq(&q, c);
        if j != p && (best.len() < m || best.last().is_some_and(|&(worst, _)| d2 < worst)) {
            let at = best.partition_point(|&(e, _)| e <= d2);
            best.insert(at, (d2, j));
            best.truncate(m);
        }
    }
    let Some((kth2, _)) = enough_within(&best, &cloud.weight, need) else {
        return 0.0;
    };
    // Every point as near as the farthest needed one (ties the list above left out).
    let mut cands: Vec<Cand> = (0..cloud.len())
        .filter(|&j| j != p)
        .map(|j| (j, euclidean_sq(&q, &cloud.raw[j]), cloud.weight[j]))
        .filter(|c| c.1 <= kth2)
        .collect();
    canonical_mean(&mut cands, need, k).map_or(0.0, |m| m.0)
}

/// Work space of [`best_first`].
#[derive(Default)]
struct Search {
    /// Cells to visit, nearest box first: the squared box distance in single precision,
    /// rounded down, in the high bits, the cell's place in `open` in the low ones (one
    /// integer compare per step of the heap).
    heap: BinaryHeap<Reverse<u64>>,
    /// The cells pushed so far: (level index, cell).
    open: Vec<(u32, u32)>,
    cells: Vec<u32>,
    /// The top cell whose block `cells` holds.
    top_cell: Option<usize>,
    /// The nearest others met so far: (squared distance, sorted position), ascending; at
    /// most those within the farthest needed copy's distance, ties included.
    best: Vec<(f64, usize)>,
    /// Squared distances to the points of one cell.
    leaf: Vec<f64>,
    cands: Vec<Cand>,
}

/// The k-NN mean of sorted position `p` by a best-first descent of the Morton levels
/// (`levels[0]` the finest): cells are opened nearest box first, from the 3 x 3 x 3 block
/// around `p`'s cell at the top level, until no unopened cell can hold a point nearer than
/// the farthest needed one. `upper2` bounds that distance (squared) if known; `unit`: no point
/// stands for several (the farthest needed is then the `m`-th nearest). `None` if
/// the answer may lie beyond the top block.
///
/// For the few points whose neighbours lie beyond the finest block (sparse points,
/// outliers): their search radius varies from point to point, which suits a descent better
/// than fixed blocks.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn best_first(
    cloud: &SortedCloud,
    frame: &Frame,
    levels: &[Level],
    unit: bool,
    p: usize,
    k: usize,
    upper2: f64,
    s: &mut Search,
) -> Option<f64> {
    let need = wanted(cloud.weight[p], k);
    if need <= 0.0 {
        return Some(0.0);
    }
    let m = need as usize;
    let li_top = levels.len() - 1;
    let lv = &levels[li_top];
    let top = *lv
        .map()
        .get(&(frame.keys[p] >> (3 * (LEVELS - lv.level))))? as usize;
    if s.top_cell != Some(top) {
        s.cells.clear();
        s.cells
            .extend(lv.block27(top).iter().copied().filter(|&o| o != NONE));
        s.top_cell = Some(top);
    }
    let raw = cloud.raw[p];
    let everything = s
        .cells
        .iter()
        .map(|&o| lv.cells[o as usize].end - lv.cells[o as usize].start)
        .sum::<usize>()
        == cloud.len();
    let cert = if everything {
        f64::INFINITY
    } else {
        lv.certified_radius(frame, &lv.cell_box(top), &raw)
    };
    // Squared distance within which enough copies are known (at first: as far as the
    // block reaches), and the squared reach of a box that may hold a nearer point: widened
    // by a slack far above the rounding of the cell boxes' corners.
    let slack = 2e-6 * levels[0].size + 2.0 * frame.slack;
    let reach2_of = |kth2: f64| {
        let r = kth2.sqrt() * (1.0 + 1e-9) + slack;
        r * r
    };
    let mut kth2 = upper2.min(cert * cert);
    let mut reach2 = reach2_of(kth2);
    s.best.clear();
    s.heap.clear();
    s.open.clear();
    for i in 0..s.cells.len() {
        let o = s.cells[i];
        let (near, _) = box_distances_sq(&raw, &lv.cells[o as usize].lo, lv.size);
        if near <= reach2 {
            push_cell(s, near, li_top as u32, o);
        }
    }
    while let Some(Reverse(key)) = s.heap.pop() {
        // (A lower bound of the box's distance: at worst a cell at the edge is opened.)
        if f32::from_bits((key >> 32) as u32) as f64 > reach2 {
            break;
        }
        let (li, c) = s.open[(key & u32::MAX as u64) as usize];
        let lvl = &levels[li as usize];
        let cell = lvl.cells[c as usize];
        if li == 0 || cell.end - cell.start <= LEAF {
            // All the cell's distances first (vectorised), then the few under the bound.
            let (a, b) = (cell.start, cell.end);
            s.leaf.clear();
            s.leaf
                .extend(cloud.raw[a..b].iter().map(|c| euclidean_sq(&raw, c)));
            for (j, d2) in (a..b).zip(0..) {
                let d2 = s.leaf[d2];
                if j == p || d2 > kth2 {
                    continue;
                }
                // Into the ascending list, by hand (after equal distances).
                s.best.push((d2, j));
                let mut i = s.best.len() - 1;
                while i > 0 && s.best[i - 1].0 > d2 {
                    s.best.swap(i - 1, i);
                    i -= 1;
                }
                // The farthest needed copy so far, and only what lies within it kept: `m`
                // points hold `m` copies at least, fewer may do when some stand for several.
                if unit {
                    // Single copies: the `m`-th is the farthest needed, ties after it kept.
                    if s.best.len() >= m {
                        kth2 = s.best[m - 1].0;
                        reach2 = reach2_of(kth2);
                        let ties = s.best[m..].iter().take_while(|b| b.0 == kth2).count();
                        s.best.truncate(m + ties);
                    }
                } else if s.best.len() >= m || cloud.weight[j] > 1.0 {
                    if let Some((e, end)) = enough_within(&s.best, &cloud.weight, need) {
                        kth2 = e;
                        reach2 = reach2_of(kth2);
                        s.best.truncate(end);
                    }
                }
            }
        } else {
            let child_level = &levels[li as usize - 1];
            for ch in cell.first..cell.last {
                let (near, _) =
                    box_distances_sq(&raw, &child_level.cells[ch as usize].lo, child_level.size);
                if near <= reach2 {
                    push_cell(s, near, li - 1, ch);
                }
            }
        }
    }
    s.cands.clear();
    s.cands
        .extend(s.best.iter().map(|&(d2, j)| (j, d2, cloud.weight[j])));
    canonical_mean(&mut s.cands, need, k).map(|m| m.0)
}

/// Onto the heap of [`best_first`]: cell `c` of `levels[li]`, at squared box distance `near`.
#[inline(always)]
fn push_cell(s: &mut Search, near: f64, li: u32, c: u32) {
    let mut low = near as f32;
    if low as f64 > near {
        // One step down (`low` > near >= 0: the next float below, never negative).
        low = low.next_down();
    }
    // Non-negative floats order as their bits; the place in `open` fits the low 32 bits
    // (a search opens far fewer than 2^32 cells).
    s.heap.push(Reverse(
        ((low.to_bits() as u64) << 32) | s.open.len() as u64,
    ));
    s.open.push((li, c));
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512dq,avx2,fma")]
#[allow(clippy::too_many_arguments)]
fn best_first_avx512(
    cloud: &SortedCloud,
    frame: &Frame,
    levels: &[Level],
    unit: bool,
    p: usize,
    k: usize,
    upper2: f64,
    s: &mut Search,
) -> Option<f64> {
    best_first(cloud, frame, levels, unit, p, k, upper2, s)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
fn best_first_avx2(
    cloud: &SortedCloud,
    frame: &Frame,
    levels: &[Level],
    unit: bool,
    p: usize,
    k: usize,
    upper2: f64,
    s: &mut Search,
) -> Option<f64> {
    best_first(cloud, frame, levels, unit, p, k, upper2, s)
}

/// [`best_first`] on the widest instruction set the CPU has.
#[allow(clippy::too_many_arguments)]
fn best_first_on(
    isa: Kernel,
    cloud: &SortedCloud,
    frame: &Frame,
    levels: &[Level],
    unit: bool,
    p: usize,
    k: usize,
    upper2: f64,
    s: &mut Search,
) -> Option<f64> {
    match isa {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: `kernel()` returned Avx512 only after checking these features at run time.
        Kernel::Avx512 => unsafe { best_first_avx512(cloud, frame, levels, unit, p, k, upper2, s) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: `kernel()` returned Avx2 only after checking these features at run time.
        Kernel::Avx2 => unsafe { best_first_avx2(cloud, frame, levels, unit, p, k, upper2, s) },
        _ => best_first(cloud, frame, levels, unit, p, k, upper2, s),
    }
}

/// Per-task work space, reused from cell to cell.
#[derive(Default)]
struct Scratch {
    ranges: Vec<(usize, usize)>,
    /// The candidates (structure of arrays); weights as integers.
    bx: Vec<f64>,
    by: Vec<f64>,
    bz: Vec<f64>,
    bw: Vec<u32>,
    /// Every candidate holds a single copy (no duplicates): counts are popcounts, and `bw`
    /// is left empty when the whole cloud has no duplicates (`bx.len()` counts them).
    unit: bool,
    /// Squared distances from the current point to every candidate, NaN-padded to whole
    /// masks of 64.
    d2: Vec<f64>,
    /// One bit per candidate under the current threshold.
    masks: Vec<u64>,
    /// The kept candidates, in candidate order: index and squared distance; for
    /// [`nearest_single_copies`] the distance rounded to single precision, its rank, and
    /// the root and distance of those among the nearest (0.0 for the others); for
    /// [`canonical_mean`] the kept with their copies.
    sel: Vec<u32>,
    sd: Vec<f64>,
    sd32: Vec<f32>,
    rank: Vec<u32>,
    roots: Vec<f64>,
    kept: Vec<f64>,
    cands: Vec<Cand>,
    /// Copies found under the last threshold tried.
    copies: u64,
    /// Per level above the finest: the cell whose block is cached, and the block.
    chain: Vec<(u32, [u32; 27])>,
    /// The last farthest-neighbour distance found, squared: the next point's first
    /// threshold guess (neighbouring points have similar ones). It changes only how much
    /// work a point takes, never its result.
    guess2: f64,
}

/// The sorted points (the caller's coordinates), one array per axis, and their weights as
/// integers: a block's candidates are then a few contiguous copies.
struct Soa {
    x: Vec<f64>,
    y: Vec<f64>,
    z: Vec<f64>,
    w: Vec<u32>,
    /// No point stands for several (no duplicates): every block's candidates are single
    /// copies, without a look, and `w` is left empty.
    unit: bool,
}

impl Soa {
    fn new(cloud: &SortedCloud) -> Soa {
        // One pass over the points for the three axes.
        let (x, (y, z)): (Vec<f64>, (Vec<f64>, Vec<f64>)) =
            cloud.raw.par_iter().map(|q| (q[0], (q[1], q[2]))).unzip();
        let unit = cloud.weight.par_iter().all(|&w| w == 1.0);
        // Weights count points, so they fit u32 (at most u32::MAX points); none are needed
        // when every point is a single copy.
        let w: Vec<u32> = if unit {
            Vec::new()
        } else {
            cloud.weight.par_iter().map(|&w| w as u32).collect()
        };
        Soa { x, y, z, w, unit }
    }
}

/// Copies the points of `ranges` into the candidate buffers.
#[inline(always)]
fn gather(soa: &Soa, ranges: &[(usize, usize)], s: &mut Scratch) {
    s.bx.clear();
    s.by.clear();
    s.bz.clear();
    s.bw.clear();
    for &(a, b) in ranges {
        s.bx.extend_from_slice(&soa.x[a..b]);
        s.by.extend_from_slice(&soa.y[a..b]);
        s.bz.extend_from_slice(&soa.z[a..b]);
        // Weights only where some point stands for several.
        if !soa.unit {
            s.bw.extend_from_slice(&soa.w[a..b]);
        }
    }
    let total = s.bx.len();
    // (A fold rather than `all`, which stops early and so is not vectorised.)
    s.unit = soa.unit || s.bw.iter().fold(true, |all, &w| all & (w == 1));
    // Every distance is written before it is read; only the padding to whole masks of 64
    // needs its NaN.
    s.d2.resize(total.div_ceil(64) * 64, f64::NAN);
    s.d2[total..].fill(f64::NAN);
    s.sel.resize(total, 0);
    s.sd.resize(total, 0.0);
}

/// The k-NN mean of sorted position `p` over the gathered candidates (`at`: its own place
/// among them) if its nearest lie within `cert2` (squared); else minus an upper bound of
/// the squared distance to its farthest needed neighbour (the candidates' own, if `bound`
/// and they hold enough copies) or [`UNBOUNDED`].
#[inline(always)]
fn answer(
    cloud: &SortedCloud,
    s: &mut Scratch,
    p: usize,
    at: usize,
    cert2: f64,
    k: usize,
    bound: bool,
) -> f64 {
    let need = wanted(cloud.weight[p], k);
    if need <= 0.0 {
        return 0.0;
    }
    let q = cloud.raw[p];
    // Same formula and operand order as `euclidean_sq(q, candidate)`.
    for (((d, &x), &y), &z) in s.d2.iter_mut().zip(&s.bx).zip(&s.by).zip(&s.bz) {
        let dx = q[0] - x;
        let dy = q[1] - y;
        let dz = q[2] - z;
        *d = dx * dx + dy * dy + dz * dz;
    }
    // The point itself: NaN passes no threshold.
    s.d2[at] = f64::NAN;
    match nearest(s, need as u64, k, cert2) {
        Some((mean, last2)) => {
            s.guess2 = last2;
            mean
        }
        None if bound => {
            // The candidates are a subset of the cloud: their own farthest needed neighbour
            // is at least as far as the true one. It bounds the next level's search.
            let (guess2, copies) = (s.guess2, s.copies);
            s.guess2 = 2.25 * cert2;
            let found = nearest(s, need as u64, k, f64::INFINITY);
            s.guess2 = guess2;
            s.copies = copies;
            found.map_or(UNBOUNDED, |(_, last2)| -last2)
        }
        None => UNBOUNDED,
    }
}

/// The k-NN mean over the candidates in `s.d2` if the nearest `need` copies all lie within
/// squared radius `cert2`, with the squared distance of the farthest neighbour used.
///
/// A threshold around the previous point's answer keeps only ~k candidates (a count per
/// threshold, vectorised, tells whether it keeps enough); those are ranked by counting,
/// then summed in candidate order (the canonical rule, [`canonical_mean`]).
#[inline(always)]
fn nearest(s: &mut Scratch, need: u64, k: usize, cert2: f64) -> Option<(f64, f64)> {
    // Thresholds to try: around the previous answer, then the certified radius itself.
    let mut limits = [f64::NAN; 3];
    if s.guess2 > 0.0 {
        // (Distance factors 1.15 and 1.6, squared.)
        for (l, factor2) in limits.iter_mut().zip([1.3225, 2.56]) {
            let g2 = s.guess2 * factor2;
            if g2 < cert2 {
                *l = g2;
            }
        }
    }
    limits[2] = cert2;
    // The largest threshold known to keep too few, and the smallest known to keep enough.
    let mut short = 0.0;
    let mut enough = None;
    for &limit in limits.iter().filter(|l| !l.is_nan()) {
        let copies = threshold(s, limit);
        if copies >= need {
            enough = Some((limit, copies));
            break;
        }
        short = limit;
    }
    let (mut limit, mut copies) = enough?;
    if !limit.is_finite() {
        // No bound (the whole cloud is in the block): the farthest candidate is one.
        limit =
            s.d2.iter()
                .filter(|d| d.is_finite())
                .fold(0.0, |a: f64, &d| a.max(d));
    }
    // Far more than needed (a poor guess): halve the threshold's excess a few times, so
    // that ranking stays cheap. Any threshold keeping enough gives the same answer.
    let mut tries = 0;
    while copies > 2 * need + 16 && tries < 6 {
        let mid = 0.5 * (short + limit);
        let c = threshold(s, mid);
        if c >= need {
            (limit, copies) = (mid, c);
        } else {
            short = mid;
        }
        tries += 1;
    }
    if s.copies != copies {
        threshold(s, limit);
    }
    // Compaction, in candidate order (ascending sorted position): only the kept
    // candidates cost a scalar step. (Through local slices: the stores could otherwise
    // alias the vectors' own fields, which would then be reloaded at every step.)
    let mut n = 0;
    {
        let (d2, sel, sd) = (&s.d2[..], &mut s.sel[..], &mut s.sd[..]);
        for (c, &mask) in s.masks.iter().enumerate() {
            let mut mask = mask;
            while mask != 0 {
                let j = c * 64 + mask.trailing_zeros() as usize;
                sel[n] = j as u32;
                sd[n] = d2[j];
                n += 1;
                mask &= mask - 1;
            }
        }
    }
    if s.unit {
        if let Some(found) = nearest_single_copies(s, n, need as usize, k) {
            return Some(found);
        }
    }
    // Copies, or ties at the farthest needed distance: the general rule over the kept.
    s.cands.clear();
    let copies_of = |j: usize| s.bw.get(j).map_or(1.0, |&w| w as f64);
    s.cands
        .extend((0..n).map(|i| (s.sel[i] as usize, s.sd[i], copies_of(s.sel[i] as usize))));
    canonical_mean(&mut s.cands, need as f64, k)
}

/// The k-NN mean over the `n` kept candidates (`s.sd`, candidate order), all single copies,
/// when their `m` nearest are set apart from the rest: ranked by counting in single
/// precision, sixteen or thirty-two to a register, then summed in candidate order as the
/// canonical rule does. `None` (left to [`canonical_mean`]) if a tie, true or made by the
/// rounding, straddles the `m`-th place.
///
/// Exactness: with `rank(i) = #{j: f32(d_j) < f32(d_i)}`, if exactly `m` candidates rank
/// below `m`, every candidate left out has a rounded value above every one kept (an equal
/// or lower one would rank as low), so its distance is larger too: the kept are the `m`
/// nearest.
#[inline(always)]
fn nearest_single_copies(s: &mut Scratch, n: usize, m: usize, k: usize) -> Option<(f64, f64)> {
    let n16 = n.div_ceil(16) * 16;
    s.sd32.clear();
    s.sd32.extend(s.sd[..n].iter().map(|&d| d as f32));
    s.sd32.resize(n16, f32::INFINITY);
    s.rank.resize(n16, 0);
    let (sd32, rank) = (&s.sd32[..], &mut s.rank[..]);
    if n16 == 32 {
        // The common case (a little over k kept): all ranks in one pass.
        rank_lanes::<32>(sd32, &sd32[..n], rank);
    } else {
        for (r16, d16) in rank.chunks_exact_mut(16).zip(sd32.chunks_exact(16)) {
            rank_lanes::<16>(d16, &sd32[..n], r16);
        }
    }
    let below = rank[..n]
        .iter()
        .fold(0, |c, &r| c + ((r as usize) < m) as usize);
    if below != m {
        return None;
    }
    // The kept roots and distances, the others zeroed, in one vectorised pass (a branch per
    // candidate would be mispredicted half the time); then the roots added in order:
    // adding 0.0 leaves a sum of non-negative terms unchanged.
    s.roots.resize(n, 0.0);
    s.kept.resize(n, 0.0);
    for (((root, kept), &d), &r) in s
        .roots
        .iter_mut()
        .zip(s.kept.iter_mut())
        .zip(&s.sd[..n])
        .zip(&rank[..n])
    {
        // All ones or all zeros; applied to the bits, not chosen by a branch.
        let mask = 0u64.wrapping_sub(((r as usize) < m) as u64);
        *root = f64::from_bits(d.sqrt().to_bits() & mask);
        *kept = f64::from_bits(d.to_bits() & mask);
    }
    let sum = s.roots.iter().fold(0.0, |sum, &root| sum + root);
    let farthest = s.kept.iter().fold(0.0, |far: f64, &d| far.max(d));
    Some((sum / k as f64, farthest))
}

/// `rank[l] = #{j: all[j] < of[l]}` for the `L` values `of`, in registers (`L` a multiple of
/// the vector width).
#[inline(always)]
fn rank_lanes<const L: usize>(of: &[f32], all: &[f32], rank: &mut [u32]) {
    let mut di = [0.0f32; L];
    di.copy_from_slice(&of[..L]);
    let mut acc = [0u32; L];
    // (The exit on NaN, which never comes, keeps the compiler from vectorising along the
    // candidates instead, into L reductions.)
    for &dj in all {
        if dj.is_nan() {
            break;
        }
        for l in 0..L {
            acc[l] += (dj < di[l]) as u32;
        }
    }
    rank[..L].copy_from_slice(&acc);
}

/// Marks the candidates within squared distance `limit` in `s.masks` (one bit each; the
/// compares vectorise) and returns how many copies they hold (also left in `s.copies`).
#[inline(always)]
fn threshold(s: &mut Scratch, limit: f64) -> u64 {
    let total = s.bx.len();
    s.masks.clear();
    s.masks.extend(s.d2.chunks_exact(64).map(|chunk| {
        let mut mask = 0u64;
        for (b, &d) in chunk.iter().enumerate().take(64) {
            mask |= ((d <= limit) as u64) << b;
        }
        mask
    }));
    s.copies = if s.unit {
        s.masks.iter().map(|m| m.count_ones() as u64).sum()
    } else {
        s.d2[..total]
            .iter()
            .zip(&s.bw)
            .map(|(&d, &w)| if d <= limit { w as u64 } else { 0 })
            .sum()
    };
    s.copies
}

/// The block (as in [`Level::block27`]) of cell `c` of `levels[li]`, derived from its
/// ancestors' blocks, which `chain` caches (`chain[i]`: `levels[i + 1]`): consecutive cells
/// share ancestors, so only the topmost level looks cells up, once per ancestor.
fn cascade(levels: &[Level], chain: &mut Vec<(u32, [u32; 27])>, li: usize, c: usize) -> [u32; 27] {
    if li + 1 == levels.len() {
        return levels[li].block27(c);
    }
    chain.resize(levels.len() - 1, (NONE, [NONE; 27]));
    let parent = levels[li].cells[c].parent;
    if chain[li].0 != parent {
        let block = cascade(levels, chain, li + 1, parent as usize);
        chain[li] = (parent, block);
    }
    levels[li + 1].child_block27(&chain[li].1, &levels[li], c)
}

/// A point the finest level could not answer.
#[derive(Clone, Copy)]
struct Pending {
    p: usize,
    /// Enough copies lie within this squared distance (infinite if unknown).
    upper2: f64,
    /// The answer once found, NaN before.
    value: f64,
}

/// The grid data the kernel reads.
struct Grids<'a> {
    cloud: &'a SortedCloud,
    frame: &'a Frame<'a>,
    soa: &'a Soa,
    /// The finest level and a few above it.
    levels: &'a [Level],
}

/// Gathers the points of the 3 x 3 x 3 block around cell `c` of `levels[li]` into the
/// candidate buffers (`s.ranges`: their ranges of sorted positions, merged); false, with
/// nothing gathered, if the block is too full to be worth streaming.
#[inline(always)]
fn gather_block(g: &Grids, li: usize, c: usize, k: usize, s: &mut Scratch) -> bool {
    let lv = &g.levels[li];
    // The block, through the ancestors' (looked up once for all their descendants).
    let block = if li + 1 < g.levels.len() {
        cascade(g.levels, &mut s.chain, li, c)
    } else {
        lv.block27(c)
    };
    // Its ranges in memory order, neighbours that touch merged: fewer, longer copies.
    s.ranges.clear();
    s.ranges.extend(
        block
            .iter()
            .filter(|&&o| o != NONE)
            .map(|&o| (lv.cells[o as usize].start, lv.cells[o as usize].end)),
    );
    s.ranges.sort_unstable();
    let mut merged = 0;
    for i in 0..s.ranges.len() {
        if merged > 0 && s.ranges[merged - 1].1 == s.ranges[i].0 {
            s.ranges[merged - 1].1 = s.ranges[i].1;
        } else {
            s.ranges[merged] = s.ranges[i];
            merged += 1;
        }
    }
    s.ranges.truncate(merged);
    let total: usize = s.ranges.iter().map(|&(a, b)| b - a).sum();
    if total > MAX_CANDIDATES.max(64 * k) {
        return false;
    }
    let ranges = std::mem::take(&mut s.ranges);
    gather(g.soa, &ranges, s);
    s.ranges = ranges;
    true
}

/// Where sorted position `p` (a point of the gathered block) sits among the candidates.
#[inline(always)]
fn place_in(ranges: &[(usize, usize)], p: usize) -> usize {
    let mut before = 0;
    for &(a, b) in ranges {
        if (a..b).contains(&p) {
            return before + (p - a);
        }
        before += b - a;
    }
    before
}

/// The k-NN means of the points of cell `c` of the finest level into `out` (one per
/// point: a mean, minus a bound ([`answer`]) or [`TREE`]).
///
/// Points whose neighbours reach beyond the block try the blocks of the cell's ancestors
/// (cells twice as wide each time, up to [`RETRY_LEVELS`]), as long as those stay small
/// enough to stream.
#[inline(always)]
fn cell_knn(g: &Grids, c: usize, k: usize, s: &mut Scratch, out: &mut [f64]) {
    let cloud = g.cloud;
    let cell = g.levels[0].cells[c];
    let mut around = c;
    for li in 0..g.levels.len().min(RETRY_LEVELS + 1) {
        if li > 0 {
            if !out.iter().any(|&o| o < 0.0) {
                return;
            }
            around = g.levels[li - 1].cells[around].parent as usize;
        }
        if !gather_block(g, li, around, k, s) {
            if li == 0 {
                out.fill(TREE);
            }
            return;
        }
        let lv = &g.levels[li];
        // `own`: where the cell's points start among the candidates (a cell lies whole in
        // one of the block's ranges, at every level).
        let own = place_in(&s.ranges, cell.start);
        // The whole cloud is in the block: nothing lies outside.
        let everything = s.bx.len() == cloud.len();
        let cell_box = lv.cell_box(around);
        for (o, p) in out.iter_mut().zip(cell.start..cell.end) {
            if li > 0 && *o >= 0.0 {
                continue;
            }
            let cert = if everything {
                f64::INFINITY
            } else {
                lv.certified_radius(g.frame, &cell_box, &cloud.raw[p])
            };
            let v = answer(cloud, s, p, own + (p - cell.start), cert * cert, k, true);
            // A mean, or the tighter of two bounds (both negative).
            *o = if li == 0 || v >= 0.0 { v } else { o.max(v) };
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512dq,avx2,fma")]
fn cell_knn_avx512(g: &Grids, c: usize, k: usize, s: &mut Scratch, out: &mut [f64]) {
    cell_knn(g, c, k, s, out)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn cell_knn_avx2(g: &Grids, c: usize, k: usize, s: &mut Scratch, out: &mut [f64]) {
    cell_knn(g, c, k, s, out)
}

/// [`cell_knn`] on the widest instruction set the CPU has.
fn cell_knn_on(isa: Kernel, g: &Grids, c: usize, k: usize, s: &mut Scratch, out: &mut [f64]) {
    match isa {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: `kernel()` returned Avx512 only after checking these features at run time.
        Kernel::Avx512 => unsafe { cell_knn_avx512(g, c, k, s, out) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: `kernel()` returned Avx2 only after checking these features at run time.
        Kernel::Avx2 => unsafe { cell_knn_avx2(g, c, k, s, out) },
        _ => cell_knn(g, c, k, s, out),
    }
}

/// Mean distance to the k nearest other points (1 <= k < original point count) for every
/// sorted position of `cloud`, exact.
pub(crate) fn grid_knn(cloud: &SortedCloud, k: usize, interrupt: Interrupt) -> Result<Vec<f64>> {
    let n = cloud.len();
    let mut out = vec![TREE; n];
    if let Some(frame) = Frame::new(cloud) {
        on_grid(cloud, &frame, k, interrupt, &mut out)?;
    }
    // The rest (normally none: dense knots, a single distinct point) from the tree.
    let rest: Vec<usize> = (0..n)
        .filter(|&p| !(out[p] >= 0.0 && out[p].is_finite()))
        .collect();
    for chunk in rest.chunks(CHUNK) {
        if interrupt() {
            return Err(Error::Interrupted);
        }
        // Streaming the cloud once per point beats building the tree for a few points.
        let brute = rest.len() <= BRUTE_MAX;
        let values: Vec<f64> = chunk
            .par_iter()
            .map(|&p| {
                if brute {
                    brute_knn(cloud, p, k)
                } else {
                    tree_knn(cloud, p, k)
                }
            })
            .collect();
        for (&p, v) in chunk.iter().zip(values) {
            out[p] = v;
        }
    }
    Ok(out)
}

/// Adds the level above the top one (linking parents); false at the root.
fn push_coarser(frame: &Frame, levels: &mut Vec<Level>) -> bool {
    let Some(top) = levels.last_mut().filter(|lv| lv.level > 0) else {
        return false;
    };
    let up = top.coarser(frame);
    for (i, cell) in up.cells.iter().enumerate() {
        for child in &mut top.cells[cell.first as usize..cell.last as usize] {
            child.parent = i as u32;
        }
    }
    levels.push(up);
    true
}

/// The grid: every point from its cell's block at the chosen level, then a best-first
/// descent for the points that reach beyond it; leaves [`TREE`] where the tree must answer.
fn on_grid(
    cloud: &SortedCloud,
    frame: &Frame,
    k: usize,
    interrupt: Interrupt,
    out: &mut [f64],
) -> Result<()> {
    let isa = kernel();
    let mut levels = vec![Level::new(frame, choose_level(frame.keys, k))];
    // A few levels up, for the blocks: a lookup per ancestor rather than per cell.
    while levels.len() <= CASCADE {
        if !push_coarser(frame, &mut levels) {
            break;
        }
    }
    let fine = &levels[0];
    let soa = Soa::new(cloud);
    // The finest level: cells tile the sorted positions, so each task owns a slice of `out`.
    let ncells = fine.cells.len();
    let mut rest: &mut [f64] = out;
    let mut c0 = 0;
    while c0 < ncells {
        if interrupt() {
            return Err(Error::Interrupted);
        }
        let c1 = (c0 + CELL_CHUNK).min(ncells);
        let mut tasks = Vec::with_capacity((c1 - c0).div_ceil(BLOCK));
        for b in (c0..c1).step_by(BLOCK) {
            let e = (b + BLOCK).min(c1);
            let len = fine.cells[e - 1].end - fine.cells[b].start;
            let (head, tail) = std::mem::take(&mut rest).split_at_mut(len);
            tasks.push((b, e, head));
            rest = tail;
        }
        let g = Grids {
            cloud,
            frame,
            soa: &soa,
            levels: &levels,
        };
        let g = &g;
        tasks
            .into_par_iter()
            .for_each_init(Scratch::default, |s, (b, e, slice)| {
                let base = fine.cells[b].start;
                for c in b..e {
                    let cell = fine.cells[c];
                    cell_knn_on(
                        isa,
                        g,
                        c,
                        k,
                        s,
                        &mut slice[cell.start - base..cell.end - base],
                    );
                }
            });
        c0 = c1;
    }
    // The points not answered yet (negative values: minus a bound): a best-first descent
    // from a few levels up; from the root, whose block is everything, for the isolated
    // points (no bound) and the rare point whose neighbours lie farther still.
    let mut pending: Vec<Pending> = out
        .iter()
        .enumerate()
        .filter(|(_, &v)| v < 0.0)
        .map(|(p, &v)| Pending {
            p,
            upper2: -v,
            value: f64::NAN,
        })
        .collect();
    for top in [SEARCH_LEVELS, LEVELS as usize] {
        if pending.is_empty() {
            break;
        }
        while levels.len() <= top && push_coarser(frame, &mut levels) {}
        let levels = &levels;
        for chunk in pending.chunks_mut(CHUNK) {
            if interrupt() {
                return Err(Error::Interrupted);
            }
            chunk.par_iter_mut().for_each_init(Search::default, |s, q| {
                // Points whose blocks held too few points for a bound are isolated: a search
                // from a few levels up often fails for them and is repeated from the root;
                // starting there costs less in all.
                if top == SEARCH_LEVELS && q.upper2 == f64::INFINITY {
                    return;
                }
                q.value = best_first_on(isa, cloud, frame, levels, soa.unit, q.p, k, q.upper2, s)
                    .unwrap_or(f64::NAN);
            });
        }
        for q in &pending {
            if !q.value.is_nan() {
                out[q.p] = q.value;
            }
        }
        pending.retain(|q| q.value.is_nan());
    }
    for q in &pending {
        out[q.p] = TREE;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::error::never;
    use crate::knn::knn_mean_distance;

    /// The definition, on the original points (copies included): the k smallest of all
    /// distances, summed in ascending order.
    fn brute(points: &[Point], k: usize) -> Vec<f64> {
        let k = k.min(points.len().saturating_sub(1));
        points
            .par_iter()
            .enumerate()
            .map(|(i, p)| {
                if k == 0 {
                    return 0.0;
                }
                let mut d: Vec<f64> = points
                    .iter()
                    .enumerate()
                    .filter(|(j, _)| *j != i)
                    .map(|(_, q)| euclidean_sq(p, q).sqrt())
                    .collect();
                d.select_nth_unstable_by(k - 1, |a, b| a.total_cmp(b));
                d[..k].sort_by(|a, b| a.total_cmp(b));
                d[..k].iter().sum::<f64>() / k as f64
            })
            .collect()
    }

    fn assert_close(got: &[f64], want: &[f64], what: &str) {
        assert_eq!(got.len(), want.len());
        for (i, (g, w)) in got.iter().zip(want).enumerate() {
            assert!(
                (g - w).abs() <= 1e-12 * w.abs().max(1e-300),
                "{what}: point {i}: {g} vs {w}"
            );
        }
    }

    /// xorshift64*, uniform in [0, 1).
    struct Rng(u64);
    impl Rng {
        fn uniform(&mut self) -> f64 {
            self.0 ^= self.0 >> 12;
            self.0 ^= self.0 << 25;
            self.0 ^= self.0 >> 27;
            (self.0.wrapping_mul(0x2545_f491_4f6c_dd1d) >> 11) as f64 / (1u64 << 53) as f64
        }
    }

    /// Leaves (noisy discs) of varying density, sparse outliers around them, and a few
    /// exact copies: every path of the kernel (blocks, bounds, descents) gets used.
    fn scan_like(n: usize, seed: u64) -> Vec<Point> {
        let mut rng = Rng(seed | 1);
        let mut pts = Vec::with_capacity(n);
        while pts.len() < n * 95 / 100 {
            let leaf = (pts.len() / 300) as f64;
            let (cx, cy) = ((leaf * 0.37).sin() * 0.3, (leaf * 0.71).cos() * 0.3);
            let r = 0.05 * rng.uniform().sqrt() * (1.0 + (leaf * 0.13).sin().abs());
            let a = std::f64::consts::TAU * rng.uniform();
            pts.push([
                cx + r * a.cos(),
                cy + r * a.sin(),
                0.3 * cx + 0.2 * cy + 0.002 * rng.uniform(),
            ]);
        }
        while pts.len() < n * 99 / 100 {
            pts.push([
                rng.uniform() - 0.5,
                rng.uniform() - 0.5,
                rng.uniform() - 0.5,
            ]);
        }
        while pts.len() < n {
            let copy = pts[(rng.uniform() * pts.len() as f64) as usize];
            pts.push(copy);
        }
        pts
    }

    #[test]
    fn matches_the_definition_on_a_scan() {
        let pts = scan_like(3000, 7);
        for k in [1, 2, 5, 16, 40] {
            assert_close(
                &knn_mean_distance(&pts, k, &never).unwrap(),
                &brute(&pts, k),
                &format!("k={k}"),
            );
        }
    }

    #[test]
    fn matches_the_definition_on_degenerate_layouts() {
        // A lattice (ties everywhere), a line and a plane at 1 mm, far from the origin.
        let lattice: Vec<Point> = (0..1000)
            .map(|i| [(i % 10) as f64, (i / 10 % 10) as f64, (i / 100) as f64])
            .collect();
        let line: Vec<Point> = (0..1500)
            .map(|i| [1e6 + i as f64 * 1e-3, -2e6, 3e6])
            .collect();
        let plane: Vec<Point> = (0..1600)
            .map(|i| [(i % 40) as f64 * 1e-3, (i / 40) as f64 * 1e-3, 0.5])
            .collect();
        for (name, pts) in [("lattice", &lattice), ("line", &line), ("plane", &plane)] {
            for k in [1, 6, 16, 30] {
                assert_close(
                    &knn_mean_distance(pts, k, &never).unwrap(),
                    &brute(pts, k),
                    &format!("{name} k={k}"),
                );
            }
        }
    }

    #[test]
    fn dense_knots_and_far_points() {
        // A knot far finer than the finest cell, too full for a block (the tree answers),
        // beside clusters and points 1e3 away; the knot sits at the middle of the bounding
        // box, where tree coordinates keep all its digits.
        let mut rng = Rng(11);
        let knot = |rng: &mut Rng| {
            [
                rng.uniform() * 1e-9,
                rng.uniform() * 1e-9,
                rng.uniform() * 1e-9,
            ]
        };
        let mut pts: Vec<Point> = (0..MAX_CANDIDATES + 100).map(|_| knot(&mut rng)).collect();
        pts.extend((0..300).map(|_| {
            [
                5.0 + rng.uniform(),
                rng.uniform() - 0.5,
                rng.uniform() - 0.5,
            ]
        }));
        pts.extend((0..300).map(|_| {
            [
                -6.0 + rng.uniform(),
                rng.uniform() - 0.5,
                rng.uniform() - 0.5,
            ]
        }));
        pts.extend([[1e3, 1.0, 1.0], [-1e3, -1.0, -1.0]]);
        assert_close(
            &knn_mean_distance(&pts, 16, &never).unwrap(),
            &brute(&pts, 16),
            "k=16",
        );
        // A knot small enough for one block, with far points.
        let mut few: Vec<Point> = (0..40).map(|_| knot(&mut rng)).collect();
        few.extend([[1e3, 1.0, 1.0], [-1e3, -1.0, -1.0]]);
        for k in [1, 8, 41] {
            assert_close(
                &knn_mean_distance(&few, k, &never).unwrap(),
                &brute(&few, k),
                &format!("few k={k}"),
            );
        }
    }

    #[test]
    fn near_ties_in_single_precision_take_the_exact_rule() {
        // Shells of points whose distances from the middle differ by ~1e-13 relative: equal
        // once rounded to single precision, so the kernel's ranking cannot part them and
        // must leave them to the canonical rule; exact ties (the two shells' mirror points)
        // too. Every point's answer must equal the whole-cloud scan bit for bit.
        let mut pts: Vec<Point> = vec![[0.0; 3]];
        for i in 0..60 {
            let f = i as f64;
            let r = 1.0 + f * 1e-13;
            let (a, b) = (f * 0.713, f * 1.117);
            let dir = [a.cos() * b.sin(), a.sin() * b.sin(), b.cos()];
            pts.push(dir.map(|v| v * r));
            pts.push(dir.map(|v| -v * r));
        }
        pts.extend((0..400).map(|i| {
            let f = i as f64;
            [3.0 + (f * 0.37).sin(), (f * 0.53).cos(), (f * 0.91).sin()]
        }));
        let cloud = SortedCloud::new(&pts, [1.0; 3]).unwrap();
        for k in [5, 16, 40] {
            let grid = grid_knn(&cloud, k, &never).unwrap();
            let scan: Vec<f64> = (0..cloud.len()).map(|p| brute_knn(&cloud, p, k)).collect();
            assert!(
                grid.iter()
                    .zip(&scan)
                    .all(|(a, b)| a.to_bits() == b.to_bits()),
                "k={k}"
            );
        }
    }

    #[test]
    fn fallbacks_match_the_definition() {
        let pts = scan_like(800, 9);
        let cloud = SortedCloud::new(&pts, [1.0; 3]).unwrap();
        let want = brute(&pts, 16);
        let tree: Vec<f64> = (0..cloud.len()).map(|p| tree_knn(&cloud, p, 16)).collect();
        let scan: Vec<f64> = (0..cloud.len()).map(|p| brute_knn(&cloud, p, 16)).collect();
        assert_close(&cloud.to_original(&tree), &want, "tree");
        assert_close(&cloud.to_original(&scan), &want, "scan");
        // The grid's own answers agree bit for bit with both.
        let grid = grid_knn(&cloud, 16, &never).unwrap();
        assert!(grid
            .iter()
            .zip(&scan)
            .all(|(a, b)| a.to_bits() == b.to_bits()));
    }

    #[test]
    fn same_bits_whatever_the_thread_count() {
        let pts = scan_like(10_000, 3);
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| knn_mean_distance(&pts, 16, &never).unwrap())
        };
        let one = run(1);
        for threads in [2, 3, 8] {
            let other = run(threads);
            assert!(
                one.iter()
                    .zip(&other)
                    .all(|(a, b)| a.to_bits() == b.to_bits()),
                "{threads} threads"
            );
        }
    }

    #[test]
    fn canonical_mean_ignores_the_order_met() {
        // Sorted positions 0..5; positions 2, 3 and 4 tie at the farthest needed distance.
        let cands: Vec<Cand> = vec![
            (4, 2.0, 5.0),
            (0, 1.0, 1.0),
            (3, 2.0, 1.0),
            (2, 2.0, 2.0),
            (1, 3.0, 1.0),
        ];
        let mut a = cands.clone();
        let mut b: Vec<Cand> = cands.iter().rev().copied().collect();
        let (ma, mb) = (
            canonical_mean(&mut a, 4.0, 4),
            canonical_mean(&mut b, 4.0, 4),
        );
        assert_eq!(ma, mb);
        // 1 copy at 1, then 3 at 2 by ascending position: 2 from position 2, 1 from 3;
        // summed in position order.
        let want = ((1.0 + 2.0 * 2f64.sqrt()) + 2f64.sqrt()) / 4.0;
        assert_eq!(ma, Some((want, 2.0)));
        assert_eq!(canonical_mean(&mut [(0, 1.0, 1.0)], 2.0, 2), None);
    }

    #[test]
    fn occupancy_counts_runs_across_parts() {
        // Runs of 1..=700 equal prefixes at level 20 (keys grouped by 8), straddling the
        // parallel parts: the histogram must be the sequential one.
        let mut keys = Vec::new();
        let mut run = 0u64;
        while keys.len() < 300_000 {
            let len = 1 + (run * 7919) % 700;
            keys.extend((0..len).map(|i| (run << 3) | (i % 8)));
            run += 1;
        }
        let sequential = |level: u32| {
            let shift = 3 * (LEVELS - level);
            let mut sizes: Vec<usize> = Vec::new();
            let mut start = 0;
            while start < keys.len() {
                let end = start
                    + keys[start..]
                        .iter()
                        .take_while(|&&k| k >> shift == keys[start] >> shift)
                        .count();
                sizes.extend(std::iter::repeat_n(end - start, end - start));
                start = end;
            }
            sizes.sort_unstable();
            sizes[keys.len().div_ceil(2) - 1]
        };
        for level in [LEVELS, LEVELS - 1, LEVELS - 2, 10] {
            assert_eq!(
                median_occupancy(&keys, level),
                sequential(level).min(1 << 12),
                "level {level}"
            );
        }
    }

    #[test]
    fn occupancy_of_runs() {
        // Level 21: every key its own cell; level 0: one cell; level 20 groups keys by 8.
        let keys: Vec<u64> = (0..100).collect();
        assert_eq!(median_occupancy(&keys, LEVELS), 1);
        assert_eq!(median_occupancy(&keys, 0), 100);
        assert_eq!(median_occupancy(&keys, LEVELS - 1), 8);
    }

    #[test]
    fn level_cells_are_the_runs_of_prefixes_across_parts() {
        // Runs straddling the parallel parts of `Level::new` (64 k keys each) must come out
        // whole, once each, in order.
        let pts = scan_like(300_000, 9);
        let cloud = SortedCloud::new(&pts, [1.0; 3]).unwrap();
        let frame = Frame::new(&cloud).unwrap();
        for level in [4, 9, 14] {
            let lv = Level::new(&frame, level);
            let shift = 3 * (LEVELS - level);
            let mut at = 0;
            for cell in &lv.cells {
                assert_eq!(cell.start, at);
                assert!(cell.end > cell.start);
                assert!(frame.keys[cell.start..cell.end]
                    .iter()
                    .all(|&key| key >> shift == cell.prefix));
                at = cell.end;
            }
            assert_eq!(at, frame.keys.len());
            assert!(
                lv.cells.windows(2).all(|w| w[0].prefix < w[1].prefix),
                "level {level}"
            );
        }
    }

    #[test]
    fn child_blocks_match_lookups() {
        // Deriving a block from the parent's must give what the hash lookups give.
        let pts = scan_like(5000, 5);
        let cloud = SortedCloud::new(&pts, [1.0; 3]).unwrap();
        let frame = Frame::new(&cloud).unwrap();
        let mut levels = vec![Level::new(&frame, 7)];
        for _ in 0..3 {
            assert!(push_coarser(&frame, &mut levels));
        }
        let mut chain = Vec::new();
        for c in 0..levels[0].cells.len() {
            assert_eq!(
                cascade(&levels, &mut chain, 0, c),
                levels[0].block27(c),
                "cell {c}"
            );
        }
    }
}
