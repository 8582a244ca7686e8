//! The cloud cut into tiles of [`TILE`] Morton-consecutive points, stored axis by axis
//! (SoA) in half-ra units, in f64 ([`Tiles`]) and, for the f32 kernel, relative to each
//! tile's centre ([`Tiles32`]); [`LaneTiles`] is what the one kernel reads of either.

use crate::lane::Lane;
use crate::point::Point;
use crate::spatial::midpoint;

/// Points per tile.
pub(crate) const TILE: usize = 64;
/// Tile pairs farther apart than this squared distance (half-ra units) add exactly 0.
const SKIP_SQ: f64 = 746.0;
/// Coordinate of padding points: far from everything, with a finite square.
const PAD: f64 = 1e150;
/// Coordinate of f32 padding points (finite square).
const PAD32: f32 = 1e18;

/// The points of one cloud, tiled.
pub(super) struct Tiles {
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
    pub(super) fn new(points: &[Point], weight: &[f64], ra: [f64; 3]) -> Tiles {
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

    pub(super) fn ntiles(&self) -> usize {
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
    pub(super) fn near(&self, a: usize, b: usize) -> bool {
        self.gap_sq(a, b) <= SKIP_SQ
    }
}

/// Tile `t` of an axis padded to whole tiles.
fn tile_of<T>(v: &[T], t: usize) -> &[T; TILE] {
    // The vectors are padded to whole tiles, so every tile slice has TILE entries.
    v[t * TILE..(t + 1) * TILE]
        .try_into()
        .unwrap_or_else(|_| unreachable!("tiles are padded to TILE"))
}

/// Tile `t` of each of the four axes (x, y, z, weights), the same fill for either lane type.
#[inline(always)]
fn tile4<T>(axes: [&[T]; 4], t: usize) -> [&[T; TILE]; 4] {
    axes.map(|v| tile_of(v, t))
}

/// The tiles again in f32, each relative to its own centre so that f32 keeps the digits
/// that matter (differences of nearby points), whatever the cloud's extent or offset.
pub(super) struct Tiles32 {
    x: Vec<f32>,
    y: Vec<f32>,
    z: Vec<f32>,
    w: Vec<f32>,
    centre: Vec<[f64; 3]>,
}

impl Tiles32 {
    pub(super) fn new(t: &Tiles) -> Tiles32 {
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
}

/// The tiles as one lane type sees them: a row tile's coordinates and weights as stored,
/// and a column tile's in the row tile's frame.
pub(super) trait LaneTiles: Sync {
    type Lane: Lane;
    /// Rows the kernel keeps in registers at once (two AVX-512 vectors of the lane type).
    const ROWS: usize;
    /// x, y, z and weights of row tile `t`.
    fn rows(&self, t: usize) -> [&[Self::Lane; TILE]; 4];
    /// x, y, z and weights of column tile `jt` in the frame of row tile `it` (written to
    /// `buf` where that takes a conversion).
    fn columns<'a>(
        &'a self,
        it: usize,
        jt: usize,
        buf: &'a mut [[Self::Lane; TILE]; 3],
    ) -> [&'a [Self::Lane; TILE]; 4];
}

impl LaneTiles for Tiles {
    type Lane = f64;
    const ROWS: usize = 16;

    #[inline(always)]
    fn rows(&self, t: usize) -> [&[f64; TILE]; 4] {
        tile4([&self.x, &self.y, &self.z, &self.w], t)
    }

    /// One frame for the whole cloud: the tile as stored.
    #[inline(always)]
    fn columns<'a>(
        &'a self,
        _it: usize,
        jt: usize,
        _buf: &'a mut [[f64; TILE]; 3],
    ) -> [&'a [f64; TILE]; 4] {
        self.rows(jt)
    }
}

impl LaneTiles for Tiles32 {
    type Lane = f32;
    const ROWS: usize = 32;

    #[inline(always)]
    fn rows(&self, t: usize) -> [&[f32; TILE]; 4] {
        tile4([&self.x, &self.y, &self.z, &self.w], t)
    }

    /// Tile jt's points relative to tile it's centre (one rounding each).
    #[inline(always)]
    fn columns<'a>(
        &'a self,
        it: usize,
        jt: usize,
        buf: &'a mut [[f32; TILE]; 3],
    ) -> [&'a [f32; TILE]; 4] {
        let o: [f64; 3] = std::array::from_fn(|a| self.centre[jt][a] - self.centre[it][a]);
        let (xj, yj, zj) = (
            tile_of(&self.x, jt),
            tile_of(&self.y, jt),
            tile_of(&self.z, jt),
        );
        let [xs, ys, zs] = buf;
        for j in 0..TILE {
            xs[j] = (xj[j] as f64 + o[0]) as f32;
            ys[j] = (yj[j] as f64 + o[1]) as f32;
            zs[j] = (zj[j] as f64 + o[2]) as f32;
        }
        [xs, ys, zs, tile_of(&self.w, jt)]
    }
}
