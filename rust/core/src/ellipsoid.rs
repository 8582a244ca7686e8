//! Robust ellipsoid fit: the fruit model of the refinement (a pepper is an elongated, roughly
//! axisymmetric body that one sphere of bounded radius cannot explain).
//!
//! Model: centre `c`, orientation `R` (columns: the fruit's main axis, then two equatorial
//! axes) and semi-axes `a = (a0, a1, a2)` (a0 along the main axis). A point `p` has local
//! coordinates `u = R^T (p - c)`; with `s = |u / a|` (the ellipsoid's scaled norm) the ray from
//! the centre through `p` meets the surface at `u / s`, and the residual is the signed radial
//! distance `e = |u| (1 - 1/s)`: exact for a sphere, a close approximation of the geometric
//! distance for the aspect ratios of fruit, and cheap with an analytic Jacobian.
//!
//! The fit minimises the Huber loss of the residuals (iteratively reweighted) plus shape
//! priors, by Levenberg-Marquardt on (c, a rotation increment, log semi-axes):
//! - a weak pull of every semi-axis toward a typical fruit radius (as the sphere fit's radius
//!   prior), which keeps small caps well posed;
//! - axial symmetry: the two equatorial semi-axes pulled together (a pepper's cross-section is
//!   near round), so a cap seen from one side still has a depth;
//! - hinges (zero inside the plausible range, steep outside) on each semi-axis' range and on
//!   the main axis' aspect ratio to the equatorial ones.
//!
//! The start is the robust sphere fit, with the main axis along the points' principal
//! direction; for nearly round patches (a fruit seen end-on) a second start with the main
//! axis along the patch normal is tried and the lower cost kept.

use crate::point::Point;
use crate::sphere::{fit_sphere, SphereParams};
use nalgebra::{Matrix3, Rotation3, SMatrix, SVector, Vector3};

type Mat9 = SMatrix<f64, 9, 9>;
type Vec9 = SVector<f64, 9>;

/// The parameters of [`fit_ellipsoid`] (metres).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EllipsoidParams {
    /// Typical fruit semi-axis the weak size prior pulls toward.
    pub axis_prior: f64,
    /// Weight of the size prior relative to the data (times the number of points).
    pub prior_weight: f64,
    /// Weight of the axial-symmetry prior (equatorial semi-axes equal).
    pub symmetry_weight: f64,
    /// Plausible semi-axis range (hinge priors outside it).
    pub min_axis: f64,
    pub max_axis: f64,
    /// Largest plausible ratio of the main semi-axis to the equatorial ones (and its inverse).
    pub max_aspect: f64,
    /// Weight of the range and aspect hinges.
    pub bound_weight: f64,
    /// Huber threshold on the residuals.
    pub huber: f64,
    /// Levenberg-Marquardt iterations at most.
    pub iterations: usize,
    /// Residual up to which a point counts as on the surface; `None`: a quarter of the
    /// surface's distance from the centre along the point's ray.
    pub tol: Option<f64>,
    /// Fit an evenly strided subset of at most this many points (0: all).
    pub max_points: usize,
}

impl Default for EllipsoidParams {
    fn default() -> Self {
        EllipsoidParams {
            axis_prior: 0.04,
            prior_weight: 0.005,
            symmetry_weight: 0.5,
            min_axis: 0.012,
            max_axis: 0.16,
            max_aspect: 5.0,
            bound_weight: 10.0,
            huber: 0.003,
            iterations: 40,
            tol: None,
            max_points: 0,
        }
    }
}

/// A fitted ellipsoid.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EllipsoidFit {
    /// Centre, metres.
    pub center: Point,
    /// Semi-axes, metres: `axes[0]` along the main axis, then the two equatorial ones.
    pub axes: [f64; 3],
    /// Orientation: `rotation[k]` is the unit direction of semi-axis k.
    pub rotation: [[f64; 3]; 3],
    /// Robust RMS of the radial residuals (each capped at 3 huber), metres.
    pub rms: f64,
    /// Share of the points within `tol` of the surface.
    pub inlier_fraction: f64,
    /// Points used.
    pub n: usize,
    /// False for fewer than 10 points or a degenerate fit.
    pub ok: bool,
}

/// The failed fit.
pub const BAD_ELLIPSOID: EllipsoidFit = EllipsoidFit {
    center: [f64::NAN; 3],
    axes: [f64::NAN; 3],
    rotation: [[f64::NAN; 3]; 3],
    rms: f64::INFINITY,
    inlier_fraction: 0.0,
    n: 0,
    ok: false,
};

impl EllipsoidFit {
    /// Local coordinates of `p`.
    #[inline]
    fn local(&self, p: &Point) -> [f64; 3] {
        let d = [
            p[0] - self.center[0],
            p[1] - self.center[1],
            p[2] - self.center[2],
        ];
        let r = &self.rotation;
        [
            r[0][0] * d[0] + r[0][1] * d[1] + r[0][2] * d[2],
            r[1][0] * d[0] + r[1][1] * d[1] + r[1][2] * d[2],
            r[2][0] * d[0] + r[2][1] * d[1] + r[2][2] * d[2],
        ]
    }

    /// The scaled norm `s = |u / a|` of `p` (1 on the surface, < 1 inside) and its distance
    /// `|u|` from the centre.
    #[inline]
    pub fn scaled(&self, p: &Point) -> (f64, f64) {
        let u = self.local(p);
        let a = &self.axes;
        let q = [u[0] / a[0], u[1] / a[1], u[2] / a[2]];
        (
            (q[0] * q[0] + q[1] * q[1] + q[2] * q[2]).sqrt(),
            (u[0] * u[0] + u[1] * u[1] + u[2] * u[2]).sqrt(),
        )
    }

    /// Signed radial residual of `p` (metres, > 0 outside) and the surface's distance from
    /// the centre along `p`'s ray.
    #[inline]
    pub fn residual(&self, p: &Point) -> (f64, f64) {
        let (s, rho) = self.scaled(p);
        if s.is_nan() || s <= 1e-12 {
            let a = self.axes[0].min(self.axes[1]).min(self.axes[2]);
            return (-a, a);
        }
        let surf = rho / s;
        (rho - surf, surf)
    }

    /// Length (2 a0) and width (2 max(a1, a2), the largest equatorial diameter), metres.
    pub fn length_width(&self) -> (f64, f64) {
        (2.0 * self.axes[0], 2.0 * self.axes[1].max(self.axes[2]))
    }

    /// Volume, cubic metres.
    pub fn volume(&self) -> f64 {
        4.0 / 3.0 * std::f64::consts::PI * self.axes[0] * self.axes[1] * self.axes[2]
    }
}

/// Fit state: centre (in centred coordinates), orientation, log semi-axes.
#[derive(Clone, Copy)]
struct State {
    c: Vector3<f64>,
    rot: Rotation3<f64>,
    l: Vector3<f64>,
}

struct Problem<'a> {
    q: &'a [Vector3<f64>],
    prm: &'a EllipsoidParams,
    /// sqrt(weight * n) * axis_prior: the scale of every prior residual.
    w_size: f64,
    w_sym: f64,
    w_bound: f64,
}

impl Problem<'_> {
    /// Prior residuals and their Jacobians (rows over the 9 parameters).
    fn priors(&self, l: &Vector3<f64>, mut each: impl FnMut(f64, &Vec9)) {
        let prm = self.prm;
        let l0 = prm.axis_prior.ln();
        let (lmin, lmax, lasp) = (prm.min_axis.ln(), prm.max_axis.ln(), prm.max_aspect.ln());
        for k in 0..3 {
            let mut j = Vec9::zeros();
            j[6 + k] = self.w_size;
            each(self.w_size * (l[k] - l0), &j);
            if l[k] > lmax {
                j[6 + k] = self.w_bound;
                each(self.w_bound * (l[k] - lmax), &j);
            } else if l[k] < lmin {
                j[6 + k] = self.w_bound;
                each(self.w_bound * (l[k] - lmin), &j);
            }
        }
        let mut j = Vec9::zeros();
        j[7] = self.w_sym;
        j[8] = -self.w_sym;
        each(self.w_sym * (l[1] - l[2]), &j);
        // aspect of the main axis against the mean equatorial (log) axis
        let t = l[0] - 0.5 * (l[1] + l[2]);
        if t.abs() > lasp {
            let sg = t.signum();
            let mut j = Vec9::zeros();
            j[6] = self.w_bound * sg;
            j[7] = -0.5 * self.w_bound * sg;
            j[8] = -0.5 * self.w_bound * sg;
            each(self.w_bound * (t.abs() - lasp), &j);
        }
    }

    /// Total cost (Huber data term plus half the squared priors) at `st` and the
    /// Gauss-Newton normal equations there (IRLS Huber weights), in one pass over the points.
    fn normal(&self, st: &State) -> (f64, Mat9, Vec9) {
        let k = self.prm.huber;
        let r = *st.rot.matrix();
        let rt = r.transpose();
        let a = st.l.map(f64::exp);
        let inv_a2 = a.map(|x| 1.0 / (x * x));
        let mut h = Mat9::zeros();
        let mut g = Vec9::zeros();
        let mut cost = 0.0;
        for v in self.q {
            let u = rt * (v - st.c);
            let rho = u.norm();
            let qv = u.component_div(&a);
            let s = qv.norm();
            if !(rho > 1e-9 && s > 1e-9) {
                // at the centre: the residual is minus the smallest semi-axis, no gradient
                let e = a.min();
                cost += if e <= k {
                    0.5 * e * e
                } else {
                    k * e - 0.5 * k * k
                };
                continue;
            }
            let e = rho - rho / s;
            let ae = e.abs();
            cost += if ae <= k {
                0.5 * e * e
            } else {
                k * ae - 0.5 * k * k
            };
            let w = (k / ae.max(1e-12)).min(1.0);
            let s3 = s * s * s;
            // de/du
            let gu = u * ((1.0 - 1.0 / s) / rho) + u.component_mul(&inv_a2) * (rho / s3);
            let gc = -(r * gu);
            let gw = gu.cross(&u);
            let mut j = Vec9::zeros();
            for t in 0..3 {
                j[t] = gc[t];
                j[3 + t] = gw[t];
                j[6 + t] = -rho * qv[t] * qv[t] / s3;
            }
            h.syger(w, &j, &j, 1.0);
            g += j * (w * e);
        }
        self.priors(&st.l, |res, j| {
            cost += 0.5 * res * res;
            h.syger(1.0, j, j, 1.0);
            g += j * res;
        });
        h.fill_upper_triangle_with_lower_triangle();
        (cost, h, g)
    }

    fn step(&self, st: &State, d: &Vec9) -> State {
        let w = Vector3::new(d[3], d[4], d[5]);
        State {
            c: st.c + Vector3::new(d[0], d[1], d[2]),
            rot: st.rot * Rotation3::new(w),
            l: st.l + Vector3::new(d[6], d[7], d[8]),
        }
    }

    /// Levenberg-Marquardt from `st`; the final state and its cost.
    fn solve(&self, mut st: State, iterations: usize) -> Option<(State, f64)> {
        let (mut cost, mut h, mut g) = self.normal(&st);
        if !cost.is_finite() {
            return None;
        }
        let mut mu = 1e-3;
        for _ in 0..iterations {
            let mut improved = false;
            for _ in 0..8 {
                let mut m = h;
                for t in 0..9 {
                    m[(t, t)] += mu * h[(t, t)].max(1e-12) + 1e-15;
                }
                let Some(d) = m.cholesky().map(|c| c.solve(&(-g))) else {
                    mu *= 10.0;
                    continue;
                };
                let cand = self.step(&st, &d);
                let (c2, h2, g2) = self.normal(&cand);
                if c2.is_finite() && c2 <= cost {
                    let small = d.amax() < 1e-5;
                    let rel = (cost - c2) <= 1e-5 * cost.max(1e-30);
                    (st, cost, h, g) = (cand, c2, h2, g2);
                    mu = (mu / 3.0).max(1e-9);
                    improved = !(small || rel);
                    break;
                }
                mu *= 4.0;
            }
            if !improved {
                break;
            }
        }
        Some((st, cost))
    }
}

/// A right-handed rotation whose first column is `main` (unit) and second near `second`.
fn frame(main: Vector3<f64>, second: Vector3<f64>) -> Option<Rotation3<f64>> {
    let x = main.try_normalize(1e-12)?;
    let y = (second - x * x.dot(&second)).try_normalize(1e-12)?;
    let z = x.cross(&y);
    Some(Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[
        x, y, z,
    ])))
}

/// Fits an ellipsoid to `points` (metres); see the module docs.
pub fn fit_ellipsoid(points: &[Point], params: &EllipsoidParams) -> EllipsoidFit {
    let stride = if params.max_points > 0 && points.len() > params.max_points {
        points.len().div_ceil(params.max_points)
    } else {
        1
    };
    let sub: Vec<Point> = points.iter().step_by(stride).copied().collect();
    let n = sub.len();
    if n < 10 || !sub.iter().flatten().all(|x| x.is_finite()) {
        return BAD_ELLIPSOID;
    }
    let mean = sub
        .iter()
        .fold(Vector3::zeros(), |a, v| a + Vector3::new(v[0], v[1], v[2]))
        / n as f64;
    let q: Vec<Vector3<f64>> = sub
        .iter()
        .map(|v| Vector3::new(v[0], v[1], v[2]) - mean)
        .collect();
    let mut cov = Matrix3::<f64>::zeros();
    for v in &q {
        cov += v * v.transpose();
    }
    cov /= n as f64;
    let eig = cov.symmetric_eigen();
    if !eig.eigenvalues.iter().all(|x| x.is_finite()) || eig.eigenvalues.max() <= 0.0 {
        return BAD_ELLIPSOID;
    }
    let mut order = [0usize, 1, 2];
    order.sort_by(|&i, &j| eig.eigenvalues[j].total_cmp(&eig.eigenvalues[i]));
    let ev = |k: usize| eig.eigenvectors.column(order[k]).into_owned();
    let lam = |k: usize| eig.eigenvalues[order[k]].max(0.0);

    let sphere = fit_sphere(
        &sub,
        &SphereParams {
            radius_prior: params.axis_prior,
            prior_weight: params.prior_weight,
            tol: None,
            iterations: 12,
            huber: params.huber,
            init: None,
            max_points: 0,
        },
    );
    if !sphere.ok {
        return BAD_ELLIPSOID;
    }
    let c0 = Vector3::new(sphere.center[0], sphere.center[1], sphere.center[2]) - mean;
    let r0 = sphere
        .radius
        .clamp(params.min_axis, params.max_axis)
        .max(1e-6);
    let scale_of = |w: f64| (w * n as f64).max(0.0).sqrt() * params.axis_prior;
    let prob = Problem {
        q: &q,
        prm: params,
        w_size: scale_of(params.prior_weight),
        w_sym: scale_of(params.symmetry_weight),
        w_bound: scale_of(params.bound_weight),
    };
    let start = |rot| State {
        c: c0,
        rot,
        l: Vector3::repeat(r0.ln()),
    };
    let it = params.iterations;
    let first = frame(ev(0), ev(1));
    let best = if lam(0) < 1.5 * lam(1) {
        // A round patch: the main axis may also point along its normal (a fruit seen
        // end-on, or an oblate one). A few iterations from each start, then the better one
        // to the end.
        let second = frame(ev(2), ev(0));
        let short = it.div_ceil(4);
        let tries: Vec<(State, f64)> = [first, second]
            .into_iter()
            .flatten()
            .filter_map(|f| prob.solve(start(f), short))
            .collect();
        tries
            .into_iter()
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .and_then(|(s, _)| prob.solve(s, it - short))
    } else {
        first.and_then(|f| prob.solve(start(f), it))
    };
    let Some((st, _)) = best else {
        return BAD_ELLIPSOID;
    };
    let a = st.l.map(f64::exp);
    let m = st.rot.matrix();
    let centre = st.c + mean;
    let mut fit = EllipsoidFit {
        center: [centre.x, centre.y, centre.z],
        axes: [a[0], a[1], a[2]],
        rotation: [
            [m[(0, 0)], m[(1, 0)], m[(2, 0)]],
            [m[(0, 1)], m[(1, 1)], m[(2, 1)]],
            [m[(0, 2)], m[(1, 2)], m[(2, 2)]],
        ],
        rms: f64::INFINITY,
        inlier_fraction: 0.0,
        n,
        ok: false,
    };
    let cap = (3.0 * params.huber).powi(2);
    let mut sq = 0.0;
    let mut on = 0usize;
    for p in &sub {
        let (e, surf) = fit.residual(p);
        sq += (e * e).min(cap);
        if e.abs() <= params.tol.unwrap_or(0.25 * surf) {
            on += 1;
        }
    }
    fit.rms = (sq / n as f64).sqrt();
    fit.inlier_fraction = on as f64 / n as f64;
    fit.ok = fit.center.iter().all(|x| x.is_finite())
        && fit.axes.iter().all(|x| x.is_finite() && *x > 0.0)
        && fit.rms.is_finite();
    if !fit.ok {
        return BAD_ELLIPSOID;
    }
    fit
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Points on an ellipsoid (centre, semi-axes, main axis direction), on a spiral over the
    /// part of the surface with local main-axis coordinate cos(theta) >= `cap` (-1: all),
    /// viewed along `view` when given (only the half facing it), with deterministic noise.
    fn ellipsoid_points(
        c: Point,
        a: [f64; 3],
        main: [f64; 3],
        n: usize,
        noise: f64,
        view: Option<[f64; 3]>,
    ) -> Vec<Point> {
        let Some(rot) = frame(
            Vector3::new(main[0], main[1], main[2]),
            Vector3::new(0.3, 1.0, 0.1),
        ) else {
            return vec![];
        };
        let m = rot.matrix();
        let mut out = Vec::new();
        for i in 0..n {
            let z = 1.0 - 2.0 * (i as f64 + 0.5) / n as f64;
            let t = i as f64 * 2.399_963;
            let s = (1.0 - z * z).sqrt();
            let dir = Vector3::new(z, s * t.cos(), s * t.sin());
            let u = dir.component_mul(&Vector3::new(a[0], a[1], a[2]));
            // outward normal (for the visibility test)
            let nrm = dir.component_div(&Vector3::new(a[0], a[1], a[2]));
            let wn = m * nrm;
            if let Some(v) = view {
                if wn.dot(&Vector3::new(v[0], v[1], v[2])) >= 0.0 {
                    continue;
                }
            }
            let jitter = noise * (((i * 7919) % 13) as f64 / 6.0 - 1.0);
            let p = m * (u * (1.0 + jitter / a[1])) + Vector3::new(c[0], c[1], c[2]);
            out.push([p.x, p.y, p.z]);
        }
        out
    }

    fn angle(a: [f64; 3], b: [f64; 3]) -> f64 {
        let d = (a[0] * b[0] + a[1] * b[1] + a[2] * b[2]).abs();
        d.min(1.0).acos()
    }

    fn norm(v: [f64; 3]) -> [f64; 3] {
        let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
        [v[0] / n, v[1] / n, v[2] / n]
    }

    #[test]
    fn recovers_a_whole_prolate_fruit_exactly() {
        let (c, a) = ([0.4, -1.2, 7.5], [0.07, 0.035, 0.035]);
        let main = norm([0.3, 0.2, 1.0]);
        let pts = ellipsoid_points(c, a, main, 1500, 0.0, None);
        // without the size prior the fit is exact; with it, a small pull toward 4 cm
        let exact = EllipsoidParams {
            prior_weight: 0.0,
            ..EllipsoidParams::default()
        };
        let f = fit_ellipsoid(&pts, &EllipsoidParams::default());
        assert!(f.ok && (f.axes[0] - a[0]).abs() < 2e-3, "{f:?}");
        let f = fit_ellipsoid(&pts, &exact);
        assert!(f.ok);
        for k in 0..3 {
            assert!((f.center[k] - c[k]).abs() < 1e-6, "{:?}", f.center);
            assert!((f.axes[k] - a[k]).abs() < 1e-6, "{:?}", f.axes);
        }
        assert!(angle(f.rotation[0], main) < 1e-5, "{:?}", f.rotation);
        assert!(f.rms < 1e-6 && f.inlier_fraction == 1.0, "{}", f.rms);
        let (len, wid) = f.length_width();
        assert!((len - 0.14).abs() < 2e-3 && (wid - 0.07).abs() < 2e-3);
        let v = 4.0 / 3.0 * std::f64::consts::PI * 0.07 * 0.035 * 0.035;
        assert!((f.volume() - v).abs() < 0.05 * v);
    }

    #[test]
    fn recovers_a_sphere_and_a_blocky_bell() {
        let pts = ellipsoid_points(
            [0.0, 0.0, 0.0],
            [0.04, 0.04, 0.04],
            [0.0, 0.0, 1.0],
            800,
            0.0,
            None,
        );
        let f = fit_ellipsoid(&pts, &EllipsoidParams::default());
        assert!(f.ok && f.rms < 5e-4);
        for k in 0..3 {
            assert!((f.axes[k] - 0.04).abs() < 1e-3 && f.center[k].abs() < 5e-4);
        }
        // slightly oblate bell (wider than long)
        let pts = ellipsoid_points(
            [1.0, 2.0, 0.5],
            [0.04, 0.047, 0.047],
            norm([1.0, 0.0, 0.2]),
            1200,
            0.0,
            None,
        );
        let f = fit_ellipsoid(&pts, &EllipsoidParams::default());
        assert!(f.ok && f.rms < 8e-4, "{f:?}");
        let (len, wid) = f.length_width();
        assert!(
            (len - 0.08).abs() < 4e-3 && (wid - 0.094).abs() < 4e-3,
            "{f:?}"
        );
    }

    #[test]
    fn the_half_seen_by_a_camera_of_a_tilted_elongated_fruit() {
        // lamuyo-like 15 x 8 cm, 40 degrees off the view plane, seen from -z: only half
        let (c, a) = ([0.1, 0.2, 0.9], [0.075, 0.04, 0.04]);
        let main = norm([1.0, 0.3, 0.84]);
        let pts = ellipsoid_points(c, a, main, 3000, 0.001, Some([0.0, 0.0, 1.0]));
        assert!(pts.len() > 1000 && pts.len() < 2000);
        let f = fit_ellipsoid(&pts, &EllipsoidParams::default());
        assert!(f.ok, "{f:?}");
        let err = ((f.center[0] - c[0]).powi(2)
            + (f.center[1] - c[1]).powi(2)
            + (f.center[2] - c[2]).powi(2))
        .sqrt();
        assert!(err < 0.005, "centre error {err} {f:?}");
        let (len, wid) = f.length_width();
        assert!((len / 0.15 - 1.0).abs() < 0.1, "{len}");
        assert!((wid / 0.08 - 1.0).abs() < 0.1, "{wid}");
        assert!(angle(f.rotation[0], main) < 0.15);
    }

    #[test]
    fn a_small_cap_stays_well_posed() {
        // 15 % of a 4 cm fruit's surface: the priors keep it a fruit-sized body
        let pts: Vec<Point> = ellipsoid_points(
            [0.0, 0.0, 0.0],
            [0.05, 0.035, 0.035],
            [1.0, 0.0, 0.0],
            4000,
            0.0005,
            None,
        )
        .into_iter()
        .filter(|p| p[2] < -0.026)
        .collect();
        assert!(pts.len() > 200, "{}", pts.len());
        let f = fit_ellipsoid(&pts, &EllipsoidParams::default());
        assert!(f.ok, "{f:?}");
        let prm = EllipsoidParams::default();
        for k in 0..3 {
            assert!(f.axes[k] > 0.5 * prm.min_axis && f.axes[k] < 1.2 * prm.max_axis);
        }
        // the centre lies behind the cap, inside the fruit
        assert!(f.center[2] > -0.02 && f.center[2] < 0.03, "{f:?}");
        assert!(f.rms < 1e-3);
    }

    #[test]
    fn outliers_do_not_move_it() {
        let (c, a) = ([0.0, 0.0, 0.0], [0.06, 0.035, 0.033]);
        let mut pts = ellipsoid_points(c, a, [0.0, 1.0, 0.0], 1500, 0.0008, None);
        // 10 % gross outliers: a flying-pixel streak and scattered points
        for i in 0..150 {
            let t = i as f64 / 150.0;
            pts.push([0.03 + 0.05 * t, -0.01 + 0.002 * (i % 5) as f64, 0.05 * t]);
        }
        let f = fit_ellipsoid(&pts, &EllipsoidParams::default());
        assert!(f.ok);
        for k in 0..3 {
            assert!((f.center[k] - c[k]).abs() < 2e-3, "{f:?}");
            assert!((f.axes[k] - a[k]).abs() < 3e-3, "{f:?}");
        }
        assert!(angle(f.rotation[0], [0.0, 1.0, 0.0]) < 0.05);
    }

    #[test]
    fn degenerate_input_is_not_ok_and_does_not_panic() {
        let p = EllipsoidParams::default();
        assert!(!fit_ellipsoid(&[], &p).ok);
        assert!(!fit_ellipsoid(&[[0.0; 3]; 5], &p).ok);
        assert!(!fit_ellipsoid(&[[1.0, 2.0, 3.0]; 100], &p).ok);
        // a line and a plane: no panic; whatever comes out is finite or not ok
        let line: Vec<Point> = (0..100).map(|i| [i as f64 * 1e-3, 0.0, 0.0]).collect();
        let f = fit_ellipsoid(&line, &p);
        assert!(!f.ok || f.axes.iter().all(|a| a.is_finite()));
        let plane: Vec<Point> = (0..400)
            .map(|i| [(i % 20) as f64 * 2e-3, (i / 20) as f64 * 2e-3, 0.0])
            .collect();
        let f = fit_ellipsoid(&plane, &p);
        assert!(!f.ok || f.rms.is_finite());
        let mut nan = plane.clone();
        nan[3] = [f64::NAN, 0.0, 0.0];
        assert!(!fit_ellipsoid(&nan, &p).ok);
    }

    #[test]
    fn residual_is_the_radial_distance() {
        let f = EllipsoidFit {
            center: [1.0, 0.0, 0.0],
            axes: [0.1, 0.05, 0.05],
            rotation: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            rms: 0.0,
            inlier_fraction: 1.0,
            n: 10,
            ok: true,
        };
        let (e, surf) = f.residual(&[1.12, 0.0, 0.0]);
        assert!((e - 0.02).abs() < 1e-12 && (surf - 0.1).abs() < 1e-12);
        let (e, _) = f.residual(&[1.0, 0.0, 0.03]);
        assert!((e + 0.02).abs() < 1e-12);
        assert!((f.scaled(&[1.0, 0.05, 0.0]).0 - 1.0).abs() < 1e-12);
    }
}
