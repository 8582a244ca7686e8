//! The exact kernel, written once over the lane type ([`LaneTiles`]: f64, or f32 with the
//! sums of a tile pair joining f64 totals) and compiled per instruction-set level through
//! [`crate::isa`].

use super::tiles::{LaneTiles, Tiles, Tiles32, TILE};
use crate::isa::{self, Isa, Kernel};
use crate::lane::{lane_sum, Lane};
use std::ops::Range;

/// The terms between tile `it` (rows) and tile `jt` (columns): adds w_j e_ij to `row[i]`
/// and, with `COLS`, w_i e_ij to lane i % R of `lanes[j]` (a column's terms arrive spread
/// over the lanes of a row block; [`column_sums`] folds them). `COLS = false` is for the
/// diagonal tile, where the rows already see every pair (itself included) once. A row's
/// terms are summed in the lane type over the tile pair (64 terms), then added in f64.
#[inline(always)]
fn pair_sums<T: LaneTiles, const R: usize, const FMA: bool, const COLS: bool>(
    tiles: &T,
    it: usize,
    jt: usize,
    row: &mut [f64; TILE],
    lanes: &mut [[T::Lane; R]; TILE],
) {
    let [xi, yi, zi, wi] = tiles.rows(it);
    let mut buf = [[T::Lane::default(); TILE]; 3];
    let [xj, yj, zj, wj] = tiles.columns(it, jt, &mut buf);
    // For each point j of tile jt, one element-wise pass over a block of R rows: the
    // compiler vectorises it over the rows, and every sum runs in a fixed order. The
    // block's coordinates and row sums stay in registers while tile jt's points stream past.
    for ic in (0..TILE).step_by(R) {
        let mut a = [T::Lane::default(); R];
        let px: [T::Lane; R] = block(xi, ic);
        let py: [T::Lane; R] = block(yi, ic);
        let pz: [T::Lane; R] = block(zi, ic);
        let pw: [T::Lane; R] = block(wi, ic);
        for j in 0..TILE {
            let (qx, qy, qz, w) = (xj[j], yj[j], zj[j], wj[j]);
            let c = &mut lanes[j];
            for l in 0..R {
                let dx = px[l] - qx;
                let dy = py[l] - qy;
                let dz = pz[l] - qz;
                let d2 = T::Lane::madd::<FMA>(dz, dz, T::Lane::madd::<FMA>(dy, dy, dx * dx));
                let e = T::Lane::exp_minus::<FMA>(d2);
                a[l] = T::Lane::madd::<FMA>(w, e, a[l]);
                if COLS {
                    c[l] = T::Lane::madd::<FMA>(pw[l], e, c[l]);
                }
            }
        }
        for l in 0..R {
            row[ic + l] += a[l].to_f64();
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
/// per-lane sums are folded once per group rather than once per tile pair (in the lane
/// type, then added in f64). `buf` holds the band's sums from tile `base` on. Returns the
/// tile pairs done.
#[inline(always)]
fn column_sums<T: LaneTiles, const R: usize, const FMA: bool>(
    near: &Tiles,
    tiles: &T,
    rows: Range<usize>,
    jt: usize,
    base: usize,
    buf: &mut [f64],
) -> u64 {
    let rows = rows.start..rows.end.min(jt + 1);
    if !rows.clone().any(|it| near.near(it, jt)) {
        return 0;
    }
    let mut lanes = [[T::Lane::default(); R]; TILE];
    let mut pairs = 0;
    for it in rows {
        if !near.near(it, jt) {
            continue;
        }
        pairs += 1;
        let mut row = [0.0f64; TILE];
        if it == jt {
            pair_sums::<T, R, FMA, false>(tiles, it, jt, &mut row, &mut lanes);
        } else {
            pair_sums::<T, R, FMA, true>(tiles, it, jt, &mut row, &mut lanes);
        }
        add_tile(buf, it - base, &row);
    }
    let col: [f64; TILE] = std::array::from_fn(|j| lane_sum(lanes[j]).to_f64());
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

/// One step of a band ([`column_sums`]) as a [`Kernel`] for the dispatch.
struct ColumnStep<'a, T, const R: usize> {
    near: &'a Tiles,
    tiles: &'a T,
    rows: Range<usize>,
    jt: usize,
    base: usize,
    buf: &'a mut [f64],
}

impl<T: LaneTiles, const R: usize> Kernel for ColumnStep<'_, T, R> {
    type Output = u64;
    #[inline(always)]
    fn run<const FMA: bool>(self) -> u64 {
        column_sums::<T, R, FMA>(
            self.near, self.tiles, self.rows, self.jt, self.base, self.buf,
        )
    }
}

/// [`column_sums`] at instruction-set `level`, in f64 or (given `t32`) in f32.
pub(super) fn run_column(
    level: Isa,
    tiles: &Tiles,
    t32: Option<&Tiles32>,
    rows: Range<usize>,
    jt: usize,
    base: usize,
    buf: &mut [f64],
) -> u64 {
    match t32 {
        Some(t32) => isa::run(
            level,
            ColumnStep::<Tiles32, { <Tiles32 as LaneTiles>::ROWS }> {
                near: tiles,
                tiles: t32,
                rows,
                jt,
                base,
                buf,
            },
        ),
        None => isa::run(
            level,
            ColumnStep::<Tiles, { <Tiles as LaneTiles>::ROWS }> {
                near: tiles,
                tiles,
                rows,
                jt,
                base,
                buf,
            },
        ),
    }
}
