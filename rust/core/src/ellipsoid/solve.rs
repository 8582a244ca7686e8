//! Levenberg-Marquardt on the Huber loss of the residuals plus the shape priors, over 12
//! parameters: centre (3), a rotation increment (3, applied on the right; the turn about the
//! main axis held at 0), log semi-axes (3), taper (1), bend (2). The normal equations are accumulated in one pass over the points
//! (analytic Jacobian, [`super::model::residual_grad_l`]); candidate steps are judged on the
//! cost alone (a cheaper pass), and the normal equations are rebuilt only at accepted steps
//! that do not end the fit.
//!
//! Both passes are compiled per instruction-set level through [`crate::isa`] and vectorised
//! across points: the normal equations' pass computes the residuals and Jacobians of four
//! points side by side on [`super::lanes::F4`] (the compiler's loop vectorizer made it
//! slower), the cost pass runs the scalar residual over chunks of eight points, a loop the
//! compiler vectorises (6 % faster than the lanes in 200 cap fits). Then each sum is taken
//! over the points in their order, and of `J^T W J` only the lower triangle, a row's chunk
//! of four columns at once. Every sum is therefore the one of a per-point loop bit for bit,
//! at every level (the unit test below holds the per-point loop).

use super::lanes::{Real, F4, LANES};
use super::model::{residual_e, residual_grad_l, Shape};
use super::{EllipsoidParams, SizePrior};
use crate::isa::{self, Isa, Kernel};
use nalgebra::{Rotation3, SMatrix, SVector, Vector3};

pub(super) const NP: usize = 12;

type Mat = SMatrix<f64, NP, NP>;
type Vec12 = SVector<f64, NP>;

const W0: usize = 3; // turn about the main axis
const L: usize = 6; // log semi-axes
const T: usize = 9; // taper
const K: usize = 10; // bend
/// The size prior's scale on the main semi-axis relative to the equatorial ones (a tenth of
/// the weight): a fruit's length is seen from its side, its depth is not; the full pull
/// toward `axis_prior` shortened long fruit (tuning families: length error 6.9 -> 5.8 %,
/// FPR 7.4 -> 4.5 %).
const MAIN_SIZE: f64 = 0.316;
/// Smallest Marquardt scale of a parameter, relative to the largest of its group.
const FLOOR: f64 = 1e-2;

/// Fit state: centre (in centred coordinates), orientation, log semi-axes, taper, bend.
#[derive(Clone, Copy, Debug)]
pub(super) struct State {
    pub c: Vector3<f64>,
    pub rot: Rotation3<f64>,
    pub l: [f64; 3],
    pub t: f64,
    pub k: [f64; 2],
}

impl State {
    pub fn shape(&self) -> Shape {
        Shape {
            a: self.l.map(f64::exp),
            t: self.t,
            k: self.k,
        }
    }
}

pub(super) struct Problem<'a> {
    pts: Soa,
    /// The instruction-set level the passes over the points run at (the results are the
    /// same at every level).
    level: Isa,
    pub prm: &'a EllipsoidParams,
    /// sqrt(weight * n) * axis_prior: the scale of each prior residual.
    pub w_size: f64,
    pub w_sym: f64,
    pub w_bound: f64,
    pub w_taper: f64,
    pub w_bend: f64,
}

#[inline(always)]
fn huber<R: Real>(e: R, k: f64) -> R {
    let ae = e.abs();
    let kk = R::splat(k);
    R::select(
        ae.le(kk),
        R::splat(0.5) * e * e,
        kk * ae - R::splat(0.5 * k * k),
    )
}

/// Points per chunk of the passes' loops (whole lane vectors).
const CHUNK: usize = 2 * LANES;

/// The points (centred) as coordinate arrays `x`, `y`, `z`, each padded with zeros to whole
/// chunks; `n` of them are real.
struct Soa {
    x: Vec<f64>,
    y: Vec<f64>,
    z: Vec<f64>,
    n: usize,
}

impl Soa {
    fn new(q: &[Vector3<f64>]) -> Soa {
        let len = q.len().div_ceil(CHUNK) * CHUNK;
        let col =
            |k: usize| -> Vec<f64> { (0..len).map(|i| q.get(i).map_or(0.0, |v| v[k])).collect() };
        Soa {
            x: col(0),
            y: col(1),
            z: col(2),
            n: q.len(),
        }
    }

    /// Lane blocks.
    fn blocks(&self) -> usize {
        self.x.len() / LANES
    }

    /// The real lanes of block `b`.
    #[inline(always)]
    fn real(&self, b: usize) -> usize {
        self.n.saturating_sub(b * LANES).min(LANES)
    }

    #[inline(always)]
    fn block(v: &[f64], b: usize) -> F4 {
        let s = &v[b * LANES..(b + 1) * LANES];
        F4([s[0], s[1], s[2], s[3]])
    }
}

/// A state's pose as plain numbers: the rotation `r` (`r[i][j]`, row i, column j) and the
/// centre.
#[derive(Clone, Copy)]
struct Pose {
    r: [[f64; 3]; 3],
    c: [f64; 3],
}

impl Pose {
    fn of(st: &State) -> Pose {
        let m = st.rot.matrix();
        Pose {
            r: std::array::from_fn(|i| std::array::from_fn(|j| m[(i, j)])),
            c: [st.c.x, st.c.y, st.c.z],
        }
    }

    /// Local coordinates `R^T (v - c)` of block `b`, as nalgebra's product sums them
    /// (column by column), so that the fit is the scalar one's bit for bit.
    #[inline(always)]
    fn local(&self, pts: &Soa, b: usize) -> [F4; 3] {
        let sp = F4::splat;
        let d = [
            Soa::block(&pts.x, b) - sp(self.c[0]),
            Soa::block(&pts.y, b) - sp(self.c[1]),
            Soa::block(&pts.z, b) - sp(self.c[2]),
        ];
        let r = &self.r;
        std::array::from_fn(|i| sp(r[0][i]) * d[0] + sp(r[1][i]) * d[1] + sp(r[2][i]) * d[2])
    }
}

/// The Huber cost of the residuals of a pose and shape (without the priors): the points'
/// terms added in their order.
struct CostKernel<'a> {
    pts: &'a Soa,
    pose: Pose,
    sh: Shape,
    k: f64,
}

impl Kernel for CostKernel<'_> {
    type Output = f64;
    #[inline(always)]
    fn run<const FMA: bool>(self) -> f64 {
        // (no fused multiply-adds at any level: the cost is the same everywhere)
        let at_centre = huber(Problem::at_centre(&self.sh), self.k);
        let (r, c) = (&self.pose.r, &self.pose.c);
        let pts = self.pts;
        let mut cost = 0.0;
        for ch in 0..pts.x.len() / CHUNK {
            let (mut hub, mut ok) = ([0.0f64; CHUNK], [false; CHUNK]);
            let base = ch * CHUNK;
            let (xs, ys, zs) = (
                &pts.x[base..base + CHUNK],
                &pts.y[base..base + CHUNK],
                &pts.z[base..base + CHUNK],
            );
            for l in 0..CHUNK {
                let d = [xs[l] - c[0], ys[l] - c[1], zs[l] - c[2]];
                let u: [f64; 3] =
                    std::array::from_fn(|i| r[0][i] * d[0] + r[1][i] * d[1] + r[2][i] * d[2]);
                let (e, valid) = residual_e::<f64>(u, &self.sh);
                hub[l] = huber(e, self.k);
                ok[l] = valid;
            }
            for l in 0..CHUNK.min(pts.n.saturating_sub(base)) {
                cost += if ok[l] { hub[l] } else { at_centre };
            }
        }
        cost
    }
}

/// The data term's normal equations: the cost, the lower triangle of `J^T W J` as rows
/// of lane-wide chunks (`h[a][c]` holds columns `4c .. 4c + 4` of row `a`; the entries
/// right of the diagonal are not meaningful) and `J^T W e` in chunks. Each entry is summed
/// over the points in their order (the lanes of a block one after the other), so it is the
/// per-point loop's bit for bit; the lanes only compute the points' Jacobians side by side
/// and add a row's chunk of columns at once.
struct NormalKernel<'a> {
    pts: &'a Soa,
    pose: Pose,
    sh: Shape,
    k: f64,
}

/// Lane chunks per row of the normal equations.
const CH: usize = NP.div_ceil(LANES);

type Chunks = [[f64; LANES]; CH];

impl Kernel for NormalKernel<'_> {
    type Output = (f64, [Chunks; NP], Chunks);
    #[inline(always)]
    fn run<const FMA: bool>(self) -> Self::Output {
        let sp = F4::splat;
        let zero = sp(0.0);
        let k = self.k;
        let at_centre = huber(Problem::at_centre(&self.sh), k);
        let r = &self.pose.r;
        let mut cost = 0.0;
        let mut h = [[[0.0f64; LANES]; CH]; NP];
        let mut g = [[0.0f64; LANES]; CH];
        for b in 0..self.pts.blocks() {
            let real = self.pts.real(b);
            let u = self.pose.local(self.pts, b);
            let (e, _, valid, grad) = residual_grad_l(u, &self.sh);
            let hub = huber(e, k);
            let mut on = valid;
            for (l, o) in on.iter_mut().enumerate() {
                *o &= l < real;
                if l < real {
                    cost += if valid[l] { hub.0[l] } else { at_centre };
                }
            }
            let ae = e.abs();
            let w0 = sp(k) / F4::select(ae.le(sp(1e-12)), sp(1e-12), ae);
            let w = F4::select(on, F4::select(w0.le(sp(1.0)), w0, sp(1.0)), zero);
            let we = F4::select(on, w * e, zero);
            let gu = [grad[0], grad[1], grad[2]];
            // d e / d centre = -R gu; d e / d turn = gu x u
            let gc: [F4; 3] = std::array::from_fn(|i| {
                -(sp(r[i][0]) * gu[0] + sp(r[i][1]) * gu[1] + sp(r[i][2]) * gu[2])
            });
            let gw = [
                gu[1] * u[2] - gu[2] * u[1],
                gu[2] * u[0] - gu[0] * u[2],
                gu[0] * u[1] - gu[1] * u[0],
            ];
            let mut j = [
                gc[0], gc[1], gc[2], gw[0], gw[1], gw[2], grad[3], grad[4], grad[5], grad[6],
                grad[7], grad[8],
            ];
            for v in j.iter_mut() {
                *v = F4::select(on, *v, zero);
            }
            // point-major copies: the lanes' rows of J and of w J
            let mut jt = [[0.0f64; CH * LANES]; LANES];
            let mut wjt = [[0.0f64; NP]; LANES];
            for a in 0..NP {
                let wj = w * j[a];
                for l in 0..LANES {
                    jt[l][a] = j[a].0[l];
                    wjt[l][a] = wj.0[l];
                }
            }
            for (a, row) in h.iter_mut().enumerate() {
                for (c, acc) in row.iter_mut().enumerate().take(a / LANES + 1) {
                    for (wl, jl) in wjt.iter().zip(&jt) {
                        let wa = wl[a];
                        for (x, jb) in acc.iter_mut().zip(&jl[c * LANES..(c + 1) * LANES]) {
                            *x += wa * jb;
                        }
                    }
                }
            }
            for (c, acc) in g.iter_mut().enumerate() {
                for (&wel, jl) in we.0.iter().zip(&jt) {
                    for (x, ja) in acc.iter_mut().zip(&jl[c * LANES..(c + 1) * LANES]) {
                        *x += wel * ja;
                    }
                }
            }
        }
        (cost, h, g)
    }
}

impl<'a> Problem<'a> {
    /// The problem of the points `q` (centred): each prior's scale `sqrt(weight * n)
    /// axis_prior`, so that the priors weigh the same against the data for any `n`.
    pub fn new(q: &'a [Vector3<f64>], prm: &'a EllipsoidParams) -> Problem<'a> {
        let scale_of = |w: f64| (w * q.len() as f64).max(0.0).sqrt() * prm.axis_prior;
        Problem {
            pts: Soa::new(q),
            level: isa::detected(),
            prm,
            w_size: scale_of(prm.prior_weight),
            w_sym: scale_of(prm.symmetry_weight),
            w_bound: scale_of(prm.bound_weight),
            w_taper: scale_of(prm.taper_weight),
            w_bend: scale_of(prm.bend_weight),
        }
    }

    /// The same problem, its passes run at `level` (tests).
    #[cfg(test)]
    pub fn at_level(mut self, level: Isa) -> Problem<'a> {
        self.level = level;
        self
    }

    fn taper_free(&self) -> bool {
        self.prm.max_taper > 0.0
    }

    fn bend_free(&self) -> bool {
        self.prm.max_bend > 0.0
    }

    /// Prior residuals and their (sparse) Jacobian rows: `each(residual, &[(index, value)])`.
    fn priors(&self, st: &State, mut each: impl FnMut(f64, &[(usize, f64)])) {
        let prm = self.prm;
        let l = &st.l;
        let l0 = prm.axis_prior.ln();
        let (lmin, lmax, lasp) = (prm.min_axis.ln(), prm.max_axis.ln(), prm.max_aspect.ln());
        let wb = self.w_bound;
        let mean_mode = prm.size_prior == SizePrior::Mean;
        if mean_mode {
            // the scale only: the mean log semi-axis
            let ws = self.w_size;
            let lm = (l[0] + l[1] + l[2]) / 3.0;
            each(
                ws * (lm - l0),
                &[(L, ws / 3.0), (L + 1, ws / 3.0), (L + 2, ws / 3.0)],
            );
        }
        for (k, &lk) in l.iter().enumerate() {
            let ws = if k == 0 {
                self.w_size * MAIN_SIZE
            } else {
                self.w_size
            };
            // (the scale prior keeps the main axis' own pull: a cap seen end-on does not
            // show its depth along the axis)
            if !mean_mode || k == 0 {
                each(ws * (lk - l0), &[(L + k, ws)]);
            }
            if lk > lmax {
                each(wb * (lk - lmax), &[(L + k, wb)]);
            } else if lk < lmin {
                each(wb * (lk - lmin), &[(L + k, wb)]);
            }
        }
        each(
            self.w_sym * (l[1] - l[2]),
            &[(L + 1, self.w_sym), (L + 2, -self.w_sym)],
        );
        // aspect of the main axis against the mean equatorial (log) axis
        let t = l[0] - 0.5 * (l[1] + l[2]);
        if t.abs() > lasp {
            let sg = wb * t.signum();
            each(
                wb * (t.abs() - lasp),
                &[(L, sg), (L + 1, -0.5 * sg), (L + 2, -0.5 * sg)],
            );
        }
        if self.taper_free() {
            each(self.w_taper * st.t, &[(T, self.w_taper)]);
            if st.t.abs() > prm.max_taper {
                each(
                    wb * (st.t.abs() - prm.max_taper),
                    &[(T, wb * st.t.signum())],
                );
            }
        }
        if self.bend_free() {
            each(self.w_bend * st.k[0], &[(K, self.w_bend)]);
            each(self.w_bend * st.k[1], &[(K + 1, self.w_bend)]);
            let kn = st.k[0].hypot(st.k[1]);
            if kn > prm.max_bend {
                each(
                    wb * (kn - prm.max_bend),
                    &[(K, wb * st.k[0] / kn), (K + 1, wb * st.k[1] / kn)],
                );
            }
        }
    }

    /// The residual of a point at the centre (no gradient): minus the smallest semi-axis.
    fn at_centre(sh: &Shape) -> f64 {
        sh.a[0].min(sh.a[1]).min(sh.a[2])
    }

    /// Total cost (Huber data term plus half the squared priors) at `st`.
    pub fn cost(&self, st: &State) -> f64 {
        let mut cost = isa::run(
            self.level,
            CostKernel {
                pts: &self.pts,
                pose: Pose::of(st),
                sh: st.shape(),
                k: self.prm.huber,
            },
        );
        self.priors(st, |r, _| cost += 0.5 * r * r);
        cost
    }

    /// The cost at `st` and the Gauss-Newton normal equations there (IRLS Huber weights),
    /// in one pass over the points.
    pub fn normal(&self, st: &State) -> (f64, Mat, Vec12) {
        let (mut cost, hl, gl) = isa::run(
            self.level,
            NormalKernel {
                pts: &self.pts,
                pose: Pose::of(st),
                sh: st.shape(),
                k: self.prm.huber,
            },
        );
        // the lower triangle (h[a][b], b <= a) of the data term's J^T W J
        let mut h = [[0.0f64; NP]; NP];
        for a in 0..NP {
            for b in 0..=a {
                h[a][b] = hl[a][b / LANES][b % LANES];
            }
        }
        let mut g: [f64; NP] = std::array::from_fn(|a| gl[a / LANES][a % LANES]);
        self.priors(st, |res, jr| {
            cost += 0.5 * res * res;
            for &(a, va) in jr {
                g[a] += res * va;
                for &(b, vb) in jr {
                    if b <= a {
                        h[a][b] += va * vb;
                    }
                }
            }
        });
        let mut hm = Mat::zeros();
        for a in 0..NP {
            for b in 0..=a {
                hm[(a, b)] = h[a][b];
                hm[(b, a)] = h[a][b];
            }
        }
        // (the data term and the priors filled the lower triangle)
        // the turn about the main axis is fixed (the frame's equatorial axes stay those of
        // the start): for a near-round cross-section it and a turn of the bend's
        // components are one flat direction, along which the steps ran back and forth
        // without changing the cost; the bend's two components still point it anywhere
        for b in 0..NP {
            hm[(W0, b)] = 0.0;
            hm[(b, W0)] = 0.0;
        }
        hm[(W0, W0)] = 1.0;
        g[W0] = 0.0;
        // fixed deformations: identity rows, no step
        if !self.taper_free() {
            hm[(T, T)] = 1.0;
            for b in 0..NP {
                if b != T {
                    hm[(T, b)] = 0.0;
                    hm[(b, T)] = 0.0;
                }
            }
            g[T] = 0.0;
        }
        if !self.bend_free() {
            for kk in [K, K + 1] {
                for b in 0..NP {
                    hm[(kk, b)] = 0.0;
                    hm[(b, kk)] = 0.0;
                }
                hm[(kk, kk)] = 1.0;
                g[kk] = 0.0;
            }
        }
        (cost, hm, Vec12::from_row_slice(&g))
    }

    fn step(st: &State, d: &Vec12) -> State {
        let w = Vector3::new(d[3], d[4], d[5]);
        State {
            c: st.c + Vector3::new(d[0], d[1], d[2]),
            rot: st.rot * Rotation3::new(w),
            l: [st.l[0] + d[L], st.l[1] + d[L + 1], st.l[2] + d[L + 2]],
            t: st.t + d[T],
            k: [st.k[0] + d[K], st.k[1] + d[K + 1]],
        }
    }

    /// Levenberg-Marquardt from `st`, at most `iterations` accepted steps, damping `mu0`
    /// (relative to the diagonal) to begin with; the final state, its cost and the last
    /// damping. Nielsen's damping update on the ratio of the actual to the predicted
    /// decrease. Stops once a step moves the centre by less than `1e-5` m and the other
    /// parameters by less than `1e-4`, or lowers the cost by less than `rel` of it.
    pub fn solve(
        &self,
        mut st: State,
        iterations: usize,
        rel: f64,
        mu0: f64,
    ) -> Option<(State, f64, f64)> {
        let (mut cost, mut h, mut g) = self.normal(&st);
        if !cost.is_finite() {
            return None;
        }
        let mut mu = mu0;
        let mut nu = 2.0;
        for it in 0..iterations {
            // Marquardt's scaling with a floor per group (centre; the others, all in square
            // metres): a direction the data hardly see (the turn about the axis of a round
            // cross-section) is damped like the rest instead of taking huge, useless steps
            let floor_c = FLOOR * (0..3).map(|t| h[(t, t)]).fold(0.0, f64::max);
            let floor_o = FLOOR * (3..NP).map(|t| h[(t, t)]).fold(0.0, f64::max);
            let mut accepted = None;
            for _ in 0..8 {
                let mut m = h;
                for t in 0..NP {
                    let fl = if t < 3 { floor_c } else { floor_o };
                    m[(t, t)] += mu * h[(t, t)].max(fl).max(1e-12) + 1e-15;
                }
                let Some(d) = m.cholesky().map(|c| c.solve(&(-g))) else {
                    mu *= nu;
                    nu *= 2.0;
                    continue;
                };
                let cand = Self::step(&st, &d);
                let c2 = self.cost(&cand);
                let pred = -(g.dot(&d) + 0.5 * d.dot(&(h * d)));
                if c2.is_finite() && c2 <= cost {
                    let rho = if pred > 0.0 { (cost - c2) / pred } else { 0.0 };
                    mu *= (1.0 - (2.0 * rho - 1.0).powi(3)).max(1.0 / 3.0);
                    mu = mu.max(1e-9);
                    nu = 2.0;
                    accepted = Some((cand, c2, d));
                    break;
                }
                mu *= nu;
                nu *= 2.0;
            }
            let Some((cand, c2, d)) = accepted else {
                break;
            };
            let small = d.fixed_rows::<3>(0).amax() < 1e-5 && d.fixed_rows::<9>(3).amax() < 1e-4;
            let done = (cost - c2) <= rel * cost.max(1e-30);
            st = cand;
            cost = c2;
            if small || done || it + 1 == iterations {
                // (after the last iteration nothing reads the normal equations: a caller
                // that goes on from this state builds them again)
                break;
            }
            (_, h, g) = self.normal(&st);
        }
        Some((st, cost, mu))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ellipsoid::model::{residual, residual_grad};
    use crate::isa::supported_levels;
    use crate::test_rng::uniform;

    /// The data term's cost and normal equations one point at a time with nalgebra's
    /// operators: the form the lane kernels replace (and must equal bit for bit).
    fn reference(q: &[Vector3<f64>], st: &State, k: f64) -> (f64, f64, [[f64; NP]; NP], [f64; NP]) {
        let r = *st.rot.matrix();
        let rt = r.transpose();
        let sh = st.shape();
        let mut h = [[0.0f64; NP]; NP];
        let mut g = [0.0f64; NP];
        let (mut cost, mut cost_only) = (0.0, 0.0);
        let mut grad = [0.0; 9];
        let mut j = [0.0f64; NP];
        let hub = |e: f64| huber::<f64>(e, k);
        for v in q {
            let u = rt * (v - st.c);
            cost_only += match residual(&[u.x, u.y, u.z], &sh) {
                Some((e, _, _)) => hub(e),
                None => hub(Problem::at_centre(&sh)),
            };
            let Some((e, _)) = residual_grad(&[u.x, u.y, u.z], &sh, &mut grad) else {
                cost += hub(Problem::at_centre(&sh));
                continue;
            };
            cost += hub(e);
            let w = (k / e.abs().max(1e-12)).min(1.0);
            let gu = Vector3::new(grad[0], grad[1], grad[2]);
            let gc = -(r * gu);
            let gw = gu.cross(&u);
            j[..3].copy_from_slice(gc.as_slice());
            j[3..6].copy_from_slice(gw.as_slice());
            j[6..12].copy_from_slice(&grad[3..9]);
            for a in 0..NP {
                let wa = w * j[a];
                for (hb, jb) in h[a].iter_mut().zip(j.iter()) {
                    *hb += wa * jb;
                }
                g[a] += w * e * j[a];
            }
        }
        (cost_only, cost, h, g)
    }

    #[test]
    fn lane_kernels_are_the_per_point_loop_bit_for_bit_at_every_level() {
        let mut u = uniform(0x5eed_e111);
        let mut cases = 0;
        for trial in 0..60 {
            let n = 1 + trial % 23;
            let st = State {
                c: Vector3::new(u() - 0.5, u() - 0.5, u() - 0.5) * 0.02,
                rot: Rotation3::new(Vector3::new(u() - 0.5, u() - 0.5, u() - 0.5) * 6.0),
                l: [
                    0.03f64.ln() + u() - 0.5,
                    0.02f64.ln() + u() - 0.5,
                    0.025f64.ln(),
                ],
                // beyond +-1 the taper factor clamps at the tips
                t: 2.5 * (u() - 0.5),
                k: [u() - 0.5, u() - 0.5],
            };
            let mut q: Vec<Vector3<f64>> = (0..n)
                .map(|_| Vector3::new(u() - 0.5, u() - 0.5, u() - 0.5) * 0.12)
                .collect();
            if trial % 5 == 0 {
                q[n / 2] = st.c; // a point at the centre: no residual
            }
            let k = [0.003, 0.03, 1.0][trial % 3];
            let prm = EllipsoidParams {
                huber: k,
                ..EllipsoidParams::default()
            };
            let (cost_only, cost, h, g) = reference(&q, &st, k);
            for level in supported_levels() {
                let prob = Problem::new(&q, &prm).at_level(level);
                let kern = NormalKernel {
                    pts: &prob.pts,
                    pose: Pose::of(&st),
                    sh: st.shape(),
                    k,
                };
                let (c2, hl, gl) = isa::run(level, kern);
                assert_eq!(c2.to_bits(), cost.to_bits(), "{level:?} n={n}");
                for a in 0..NP {
                    assert_eq!(gl[a / LANES][a % LANES].to_bits(), g[a].to_bits());
                    for b in 0..=a {
                        assert_eq!(
                            hl[a][b / LANES][b % LANES].to_bits(),
                            h[a][b].to_bits(),
                            "{level:?} n={n} h[{a}][{b}]"
                        );
                    }
                }
                let c3 = isa::run(
                    level,
                    CostKernel {
                        pts: &prob.pts,
                        pose: Pose::of(&st),
                        sh: st.shape(),
                        k,
                    },
                );
                assert_eq!(c3.to_bits(), cost_only.to_bits(), "{level:?} n={n}");
                cases += 1;
            }
        }
        assert!(cases >= 60);
    }
}
