//! The exact Eq. 5 density, summed over all pairs without an N x N buffer.
//!
//! Points are Morton-sorted into tiles of [`TILE`] points stored axis by axis (SoA), in
//! half-ra units (u = (x - mid) / (ra / 2)), so a term is exp(-|u_i - u_j|^2) ([`tiles`]).
//! A tile pair whose bounding boxes are farther apart than sqrt(746) contributes exactly 0
//! in f64 (exp underflows below -745.1) and is skipped; the rest goes through a
//! lane-parallel kernel with a polynomial exp that the compiler vectorises ([`kernel`],
//! one body for the f64 and the f32 lanes). The term is symmetric, so each unordered pair
//! of tiles is computed once and every term is added to both its row's and its column's sum
//! (half the work of summing each row over all tiles). The kernel is compiled per
//! instruction-set level and picked at run time ([`crate::isa`]).
//!
//! Determinism: the row tiles are cut into [`CHUNKS`] bands by pair count, a fixed number
//! whatever the thread count. Each band adds its terms in a fixed order into its own f64
//! buffer, and a point's density adds the bands' buffers in band order, so the result is
//! bit-identical for any number of threads and any split of the work into rounds.

mod kernel;
mod tiles;

use crate::error::{Error, Result};
use crate::interrupt::Interrupt;
use crate::isa::{self, Isa};
use crate::spatial::SortedCloud;
use kernel::run_column;
use rayon::prelude::*;
use std::ops::Range;
use tiles::{Tiles, Tiles32, TILE};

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

/// Bands of row tiles: a fixed number, whatever the thread count, so that every sum is
/// formed in the same order on any machine. 32 keeps two threads (and up to some 16)
/// evenly loaded by work stealing; the bands' buffers hold at most 32 f64 per point
/// (about 20 when every tile is near every other, since a band's buffer starts at its
/// first row tile).
const CHUNKS: usize = 32;
/// Row tiles of a band done together: each column tile's per-lane sums are folded once per
/// group (see [`kernel`]), and the group's tiles stay in L1.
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
        level: Isa,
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

/// Eq. 5 over all pairs of a prepared cloud, with the kernel built for this CPU's widest
/// instruction set; the result is in the caller's order.
pub(crate) fn density_exact(
    cloud: &SortedCloud,
    ra: [f64; 3],
    precision: Precision,
    interrupt: Interrupt,
) -> Result<Vec<f64>> {
    density_exact_with(cloud, ra, isa::detected(), precision, interrupt)
}

/// Eq. 5 over all pairs with the kernel built for `level` (or the widest level the CPU
/// supports, if that is narrower).
pub(crate) fn density_exact_with(
    cloud: &SortedCloud,
    ra: [f64; 3],
    level: Isa,
    precision: Precision,
    interrupt: Interrupt,
) -> Result<Vec<f64>> {
    if cloud.is_empty() {
        return Ok(Vec::new());
    }
    let sorted = sorted_sums(cloud, ra, level, precision, ROUND_PAIRS, interrupt)?;
    Ok(cloud.to_original(&sorted))
}

/// The densities in sorted order. The bands run in parallel in rounds of about
/// `round_pairs` tile pairs, with an interrupt check before each; the rounds only decide
/// where each band pauses, never the order of its sums.
fn sorted_sums(
    cloud: &SortedCloud,
    ra: [f64; 3],
    level: Isa,
    precision: Precision,
    round_pairs: u64,
    interrupt: Interrupt,
) -> Result<Vec<f64>> {
    let tiles = Tiles::new(cloud.points(), cloud.weights(), ra);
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

#[cfg(test)]
mod tests;
