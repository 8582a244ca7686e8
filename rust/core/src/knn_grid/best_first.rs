//! The best-first descent of the Morton levels, for the few points whose neighbours lie
//! beyond their cell's block.

use super::canonical::{canonical_mean, enough_within, wanted, Cand};
use super::levels::{box_distances_sq, Frame, Level};
use super::{LEAF, LEVELS, NONE};
use crate::isa::{self, Isa, Kernel};
use crate::spatial::{euclidean_sq, SortedCloud};
use std::cmp::Reverse;
use std::collections::BinaryHeap;

/// Work space of [`best_first`].
#[derive(Default)]
pub(super) struct Search {
    /// Cells to visit, nearest box first: the squared box distance in single precision,
    /// rounded down, in the high bits, the cell's place in `open` in the low ones (one
    /// integer compare per step of the heap).
    heap: BinaryHeap<Reverse<u64>>,
    /// The cells pushed so far: (level index, cell).
    open: Vec<(u32, u32)>,
    cells: Vec<u32>,
    /// The top level and cell whose block `cells` holds.
    top_cell: Option<(usize, usize)>,
    /// The nearest others met so far: (squared distance, sorted position), ascending; at
    /// most those within the farthest needed copy's distance, ties included.
    best: Vec<(f64, usize)>,
    /// Squared distances to the points of one cell.
    leaf: Vec<f64>,
    cands: Vec<Cand>,
    /// Work since this task last polled the interrupt.
    pub(super) ticks: usize,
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
pub(super) fn best_first(
    cloud: &SortedCloud,
    frame: &Frame,
    levels: &[Level],
    unit: bool,
    p: usize,
    k: usize,
    upper2: f64,
    s: &mut Search,
) -> Option<f64> {
    let need = wanted(cloud.weights()[p], k);
    if need <= 0.0 {
        return Some(0.0);
    }
    let m = need as usize;
    let li_top = levels.len() - 1;
    let lv = &levels[li_top];
    let top = *lv
        .map()
        .get(&(frame.keys[p] >> (3 * (LEVELS - lv.level))))? as usize;
    if s.top_cell != Some((li_top, top)) {
        s.cells.clear();
        s.cells
            .extend(lv.block27(top).iter().copied().filter(|&o| o != NONE));
        s.top_cell = Some((li_top, top));
    }
    let raw = cloud.points()[p];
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
                .extend(cloud.points()[a..b].iter().map(|c| euclidean_sq(&raw, c)));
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
                } else if s.best.len() >= m || cloud.weights()[j] > 1.0 {
                    if let Some((e, end)) = enough_within(&s.best, cloud.weights(), need) {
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
        .extend(s.best.iter().map(|&(d2, j)| (j, d2, cloud.weights()[j])));
    canonical_mean(&mut s.cands, need, k).map(|m| m.0)
}

/// Onto the heap of [`best_first`]: cell `c` of `levels[li]`, at squared box distance `near`.
#[inline(always)]
pub(super) fn push_cell(s: &mut Search, near: f64, li: u32, c: u32) {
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

/// One [`best_first`] search as a [`Kernel`] for the dispatch (no FMA in it: the wider
/// builds only vectorise its distance loops).
struct BestFirst<'a> {
    cloud: &'a SortedCloud,
    frame: &'a Frame<'a>,
    levels: &'a [Level],
    unit: bool,
    p: usize,
    k: usize,
    upper2: f64,
    search: &'a mut Search,
}

impl Kernel for BestFirst<'_> {
    type Output = Option<f64>;
    #[inline(always)]
    fn run<const FMA: bool>(self) -> Option<f64> {
        best_first(
            self.cloud,
            self.frame,
            self.levels,
            self.unit,
            self.p,
            self.k,
            self.upper2,
            self.search,
        )
    }
}

/// [`best_first`] at instruction-set `level`.
#[allow(clippy::too_many_arguments)]
pub(super) fn best_first_on(
    level: Isa,
    cloud: &SortedCloud,
    frame: &Frame,
    levels: &[Level],
    unit: bool,
    p: usize,
    k: usize,
    upper2: f64,
    search: &mut Search,
) -> Option<f64> {
    isa::run(
        level,
        BestFirst {
            cloud,
            frame,
            levels,
            unit,
            p,
            k,
            upper2,
            search,
        },
    )
}
