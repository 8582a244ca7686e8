//! Levenberg-Marquardt on the Huber loss of the residuals plus the shape priors, over 12
//! parameters: centre (3), a rotation increment (3, applied on the right; the turn about the
//! main axis held at 0), log semi-axes (3), taper (1), bend (2). The normal equations are accumulated in one pass over the points
//! (analytic Jacobian, [`super::model::residual_grad`]); candidate steps are judged on the
//! cost alone (a cheaper pass), and the normal equations are rebuilt only at accepted steps
//! that do not end the fit.

use super::model::{residual, residual_grad, Shape};
use super::{EllipsoidParams, SizePrior};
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
    pub q: &'a [Vector3<f64>],
    pub prm: &'a EllipsoidParams,
    /// sqrt(weight * n) * axis_prior: the scale of each prior residual.
    pub w_size: f64,
    pub w_sym: f64,
    pub w_bound: f64,
    pub w_taper: f64,
    pub w_bend: f64,
}

#[inline]
fn huber(e: f64, k: f64) -> f64 {
    let ae = e.abs();
    if ae <= k {
        0.5 * e * e
    } else {
        k * ae - 0.5 * k * k
    }
}

impl<'a> Problem<'a> {
    /// The problem of the points `q` (centred): each prior's scale `sqrt(weight * n)
    /// axis_prior`, so that the priors weigh the same against the data for any `n`.
    pub fn new(q: &'a [Vector3<f64>], prm: &'a EllipsoidParams) -> Problem<'a> {
        let scale_of = |w: f64| (w * q.len() as f64).max(0.0).sqrt() * prm.axis_prior;
        Problem {
            q,
            prm,
            w_size: scale_of(prm.prior_weight),
            w_sym: scale_of(prm.symmetry_weight),
            w_bound: scale_of(prm.bound_weight),
            w_taper: scale_of(prm.taper_weight),
            w_bend: scale_of(prm.bend_weight),
        }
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
        let k = self.prm.huber;
        let rt = st.rot.matrix().transpose();
        let sh = st.shape();
        let mut cost = 0.0;
        for v in self.q {
            let u = rt * (v - st.c);
            let e = match residual(&[u.x, u.y, u.z], &sh) {
                Some((e, _, _)) => e,
                None => Self::at_centre(&sh),
            };
            cost += huber(e, k);
        }
        self.priors(st, |r, _| cost += 0.5 * r * r);
        cost
    }

    /// The cost at `st` and the Gauss-Newton normal equations there (IRLS Huber weights),
    /// in one pass over the points.
    pub fn normal(&self, st: &State) -> (f64, Mat, Vec12) {
        let k = self.prm.huber;
        let r = *st.rot.matrix();
        let rt = r.transpose();
        let sh = st.shape();
        let mut h = [[0.0f64; NP]; NP];
        let mut g = [0.0f64; NP];
        let mut cost = 0.0;
        let mut grad = [0.0; 9];
        let mut j = [0.0f64; NP];
        for v in self.q {
            let u = rt * (v - st.c);
            let Some((e, _)) = residual_grad(&[u.x, u.y, u.z], &sh, &mut grad) else {
                cost += huber(Self::at_centre(&sh), k);
                continue;
            };
            let ae = e.abs();
            cost += huber(e, k);
            let w = (k / ae.max(1e-12)).min(1.0);
            let gu = Vector3::new(grad[0], grad[1], grad[2]);
            let gc = -(r * gu);
            let gw = gu.cross(&u);
            j[0] = gc.x;
            j[1] = gc.y;
            j[2] = gc.z;
            j[3] = gw.x;
            j[4] = gw.y;
            j[5] = gw.z;
            j[6..12].copy_from_slice(&grad[3..9]);
            let we = w * e;
            for a in 0..NP {
                let wa = w * j[a];
                for (hb, jb) in h[a].iter_mut().zip(j.iter()) {
                    *hb += wa * jb;
                }
                g[a] += we * j[a];
            }
        }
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
        // (the data term filled every entry; the priors only the lower triangle)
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
        for _ in 0..iterations {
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
            if small || done {
                break;
            }
            (_, h, g) = self.normal(&st);
        }
        Some((st, cost, mu))
    }
}
