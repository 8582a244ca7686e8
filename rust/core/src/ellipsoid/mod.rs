//! Robust fit of the fruit body: an ellipsoid with a linear taper along its main axis and a
//! parabolic bend of that axis (the global deformations of Barr 1984, as Solina & Bajcsy,
//! PAMI 12(2) 1990, fit them to range data), the fruit model of the refinement. A pepper is
//! an elongated, roughly axisymmetric body, often narrowing toward the blossom end (the
//! "triangular" / "narrowly triangular" / "horn-shaped" longitudinal sections of UPOV
//! TG/76/8) and often curved; one sphere of bounded radius cannot explain it, and an
//! ellipsoid cannot follow a bent or tapered one (it splits it in two and gets its axes
//! wrong).
//!
//! The residual the fit minimises is the offset to the surface point on the point's ray from
//! the centre; what the fit reports and the refinement tests read ([`EllipsoidFit::residual`])
//! is that offset projected on the body's normal, to first order the distance.
//!
//! Model: centre `c`, orientation `R` (columns: the fruit's main axis, then two equatorial
//! axes), semi-axes `a = (a0, a1, a2)` (a0 along the main axis), taper `t` and bend
//! `k = (k1, k2)`; the geometry and the residual are in [`model`]. The centre is the bent
//! axis' midpoint (inside the fruit, half way along it); with `t = 0, k = 0` the body is the
//! plain ellipsoid and the residual its radial one, `|u| (1 - 1/|u / a|)`.
//!
//! The fit minimises the Huber loss of the residuals (iteratively reweighted) plus shape
//! priors, by Levenberg-Marquardt ([`solve`]):
//! - a weak pull of every semi-axis toward a typical fruit radius (as the sphere fit's radius
//!   prior; a tenth of the weight on the main one, whose length a cap's side shows), which
//!   keeps small caps well posed; or ([`SizePrior::Mean`]) of the body's scale only, the
//!   geometric mean of its semi-axes (with the main one's tenth): it does not widen a narrow
//!   fruit's unseen depth toward the typical radius (the refinement's reported body);
//! - axial symmetry: the two equatorial semi-axes pulled together (a pepper's cross-section is
//!   near round), so a cap seen from one side still has a depth;
//! - hinges (zero inside the plausible range, steep outside) on each semi-axis' range, on
//!   the main axis' aspect ratio to the equatorial ones, on the taper (`|t| <= max_taper`)
//!   and on the bend (end slope `|k| <= max_bend`);
//! - weak pulls of the taper and the bend toward 0, so that a cap that does not show them
//!   stays an ellipsoid.
//!
//! The start is the cheapest of closed-form estimates ([`start`]: the robust sphere fit, a
//! quadric of the cap's height field, the points' principal spread), with the main axis
//! along the points' principal direction; for nearly round patches (a fruit seen end-on) a
//! second start with the main axis along the patch normal is tried and the lower cost kept.
//! Speed: the iterations that move far run on an evenly strided subset of at most 100
//! points, three more polish the result on all of them; the turn about the main axis is not a
//! parameter (for a near-round cross-section it is one flat direction with a turn of the
//! bend, along which steps ran back and forth), candidate steps are judged on the cost alone
//! and the damping follows Nielsen's rule. The reported frame is turned so that the main
//! axis points to the wider end (`taper >= 0`: the stalk end of a tapered pepper).

mod lanes;
mod model;
mod solve;
mod start;
#[cfg(test)]
mod tests;

use crate::isa::{self, Kernel};
use crate::point::Point;
use crate::sphere::{fit_sphere, SphereParams};
use model::Shape;
use nalgebra::{Matrix3, Rotation3, Vector3};
use solve::{Problem, State};
use start::Starts;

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
    /// Weight of the range, aspect, taper and bend hinges.
    pub bound_weight: f64,
    /// Largest plausible taper `|t|` (cross-section `1 - t` to `1 + t` of the centre's from
    /// end to end); 0: no taper (the parameter is fixed at 0).
    pub max_taper: f64,
    /// Largest plausible bend: the slope of the bent axis at the fruit's ends against the
    /// axis at its centre (`tan` of the angle); 0: no bend.
    pub max_bend: f64,
    /// Weight of the pull of the taper toward 0 (the default 0.004 is a compromise: a
    /// sphere's cap keeps its centre within 5 mm, a strong taper of 0.75 is fitted as about
    /// 0.6).
    pub taper_weight: f64,
    /// Weight of the pull of the bend toward 0.
    pub bend_weight: f64,
    /// Huber threshold on the residuals.
    pub huber: f64,
    /// Levenberg-Marquardt iterations at most.
    pub iterations: usize,
    /// Residual up to which a point counts as on the surface; `None`: a quarter of the
    /// surface's distance from the centre along the point's ray.
    pub tol: Option<f64>,
    /// Fit an evenly strided subset of at most this many points (0: all).
    pub max_points: usize,
    /// What the size prior pulls toward `axis_prior`.
    pub size_prior: SizePrior,
}

/// What the size prior of [`fit_ellipsoid`] pulls toward the typical fruit semi-axis.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SizePrior {
    /// Each semi-axis (a tenth of the weight on the main one): keeps small caps round.
    Axes,
    /// The body's scale, the mean log semi-axis (the geometric mean radius
    /// `(a0 a1 a2)^(1/3)`), instead of each equatorial semi-axis (the main one keeps its
    /// tenth-weight pull: a cap seen end-on does not show its depth along the axis): a
    /// pointed 20 x 4.5 cm fruit (3.7 cm), a 9 cm bell (4.5 cm) and a 15 x 8 cm lamuyo
    /// (4.9 cm) are all near 4 cm, while the per-axis pull widens the narrow fruit's unseen
    /// depth toward 4 cm.
    Mean,
}

impl Default for EllipsoidParams {
    /// The taper and bend bounds: the cultivar shapes of docs/ACCURACY.md (after UPOV TG/76/8
    /// and seed catalogues): pointed (Palermo / Ramiro-like) fruit keep 8-30 % of their
    /// width at the blossom end, which a linear taper `t = (1 - tau) / (1 + tau)` meets for
    /// `t` up to 0.85 (0.9 allowed); curved fruit end with slopes up to 0.45 (24 deg; 0.5,
    /// 27 deg allowed).
    fn default() -> Self {
        EllipsoidParams {
            axis_prior: 0.04,
            prior_weight: 0.005,
            symmetry_weight: 0.5,
            min_axis: 0.012,
            max_axis: 0.16,
            max_aspect: 5.0,
            bound_weight: 10.0,
            max_taper: 0.9,
            max_bend: 0.5,
            taper_weight: 0.004,
            bend_weight: 0.003,
            huber: 0.003,
            iterations: 40,
            tol: None,
            max_points: 0,
            size_prior: SizePrior::Axes,
        }
    }
}

/// A fitted fruit body (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EllipsoidFit {
    /// Centre (the bent axis' midpoint, inside the fruit), metres.
    pub center: Point,
    /// Semi-axes, metres: `axes[0]` along the main axis, then the two equatorial ones (at
    /// the centre; the taper widens one end and narrows the other).
    pub axes: [f64; 3],
    /// Orientation: `rotation[k]` is the unit direction of semi-axis k; `rotation[0]` (the
    /// main axis at the centre) points to the wider end.
    pub rotation: [[f64; 3]; 3],
    /// Taper `t` in [0, 1): the cross-section grows as `1 + t z / a0` along the main axis.
    pub taper: f64,
    /// Bend: the slope of the bent axis at its ends along `rotation[1]` and `rotation[2]`
    /// (the ends lie toward `bend`, the centreline offset is `bend z^2 / (2 a0)`).
    pub bend: [f64; 2],
    /// Robust RMS of the residuals (each capped at 3 huber), metres.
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
    taper: f64::NAN,
    bend: [f64::NAN; 2],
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

    #[inline]
    fn shape(&self) -> Shape {
        Shape {
            a: self.axes,
            t: self.taper,
            k: self.bend,
        }
    }

    /// The scaled norm `s` of `p` (1 on the surface, < 1 inside: `|w / a|` of the point
    /// mapped back to the undeformed ellipsoid) and its distance `|u|` from the centre.
    #[inline]
    pub fn scaled(&self, p: &Point) -> (f64, f64) {
        let u = self.local(p);
        let rho = (u[0] * u[0] + u[1] * u[1] + u[2] * u[2]).sqrt();
        match model::residual(&u, &self.shape()) {
            Some((_, _, s)) => (s, rho),
            None => (0.0, rho),
        }
    }

    /// Signed residual of `p` (metres, > 0 outside: its distance to the surface point on its
    /// undeformed ray, the radial distance for the plain ellipsoid) and that surface point's
    /// distance from the centre.
    #[inline]
    pub fn residual(&self, p: &Point) -> (f64, f64) {
        match model::distance(&self.local(p), &self.shape()) {
            Some((e, surf, _)) => (e, surf),
            None => {
                let a = self.axes[0].min(self.axes[1]).min(self.axes[2]);
                (-a, a)
            }
        }
    }

    /// [`EllipsoidFit::residual`] of each point of `pts`, in their order: four points side by
    /// side (at the widest instruction-set level, [`crate::isa`]), the same bits.
    pub fn residuals<'a>(&self, pts: impl Iterator<Item = &'a Point>) -> Vec<(f64, f64)> {
        self.residuals_at(isa::detected(), pts)
    }

    /// [`EllipsoidFit::residuals`] at `level` (tests run every level).
    fn residuals_at<'a>(
        &self,
        level: isa::Isa,
        pts: impl Iterator<Item = &'a Point>,
    ) -> Vec<(f64, f64)> {
        isa::run(level, Residuals { fit: self, pts })
    }

    /// Coordinate of `p` along the main axis (metres from the centre, > 0 toward the wider
    /// end): the fruit's extent along its axis is that of its points' coordinates.
    #[inline]
    pub fn axial(&self, p: &Point) -> f64 {
        self.local(p)[0]
    }

    /// The mean equatorial semi-axis `(a1 + a2) / 2`, metres (the body's radius across its
    /// main axis).
    #[inline]
    pub fn mean_equatorial(&self) -> f64 {
        0.5 * (self.axes[1] + self.axes[2])
    }

    /// Length (2 a0, the extent along the main axis) and width (the widest cross-section's
    /// largest diameter, `2 max(a1, a2)` times the taper's widest profile), metres.
    pub fn length_width(&self) -> (f64, f64) {
        let (g, _) = model::widest(self.taper);
        (2.0 * self.axes[0], 2.0 * self.axes[1].max(self.axes[2]) * g)
    }

    /// The fruit's extent along its main axis from its points `pts`: on each side of the
    /// centre the farthest point on that side, but no farther than `clip` times the main
    /// semi-axis (a pointed tip reaches a little beyond the body, a neighbour's or a stalk's
    /// stray points do not count), and the body's end where the points stop short of
    /// `seen` times the semi-axis (that end is hidden: a fruit seen end-on, an occluded
    /// tip). Between the two a blocky fruit ends before the body that fits its sides.
    /// Returns that length and the point of the bent axis half way between the two ends
    /// (metres): the fruit's centre along its length, where the body's own centre can sit
    /// a centimetre toward the wide end of a pointed fruit (docs/ACCURACY.md).
    pub fn observed_extent<'a>(
        &self,
        pts: impl Iterator<Item = &'a Point>,
        clip: f64,
        seen: f64,
    ) -> (f64, Point) {
        let (mut lo, mut hi) = (0.0f64, 0.0f64);
        for p in pts {
            let t = self.axial(p);
            lo = lo.min(t);
            hi = hi.max(t);
        }
        let a0 = self.axes[0];
        let end = |reach: f64| {
            if reach < seen * a0 {
                a0
            } else {
                reach.min(clip * a0)
            }
        };
        let (top, bottom) = (end(hi), -end(-lo));
        let z = 0.5 * (top + bottom);
        let off = 0.5 * z * z / a0;
        let r = &self.rotation;
        let c = std::array::from_fn(|i| {
            self.center[i] + z * r[0][i] + off * (self.bend[0] * r[1][i] + self.bend[1] * r[2][i])
        });
        (top - bottom, c)
    }

    /// Length along the bent main axis (arc length of the centreline), metres.
    pub fn arc_length(&self) -> f64 {
        model::arc_length(self.axes[0], self.bend[0].hypot(self.bend[1]))
    }

    /// The bend as a world vector: the end slope along the direction the ends lie in.
    pub fn bend_vector(&self) -> [f64; 3] {
        let (r, k) = (&self.rotation, &self.bend);
        std::array::from_fn(|i| k[0] * r[1][i] + k[1] * r[2][i])
    }

    /// Volume, cubic metres.
    pub fn volume(&self) -> f64 {
        model::volume(&self.axes, self.taper)
    }

    /// The largest distance of the body's surface from its centre (the radius of the
    /// smallest sphere about the centre that holds it, to within 1 %), metres.
    pub fn extent(&self) -> f64 {
        model::extent(&self.shape())
    }
}

/// Points per chunk of [`EllipsoidFit::residuals`].
const CHUNK: usize = 8;

/// The kernel of [`EllipsoidFit::residuals`].
struct Residuals<'f, I> {
    fit: &'f EllipsoidFit,
    pts: I,
}

impl<'a, I: Iterator<Item = &'a Point>> Kernel for Residuals<'_, I> {
    type Output = Vec<(f64, f64)>;
    #[inline(always)]
    fn run<const FMA: bool>(self) -> Vec<(f64, f64)> {
        let fit = self.fit;
        let sh = fit.shape();
        let at_centre = {
            let a = fit.axes[0].min(fit.axes[1]).min(fit.axes[2]);
            (-a, a)
        };
        let (c, r) = (&fit.center, &fit.rotation);
        let mut out = Vec::with_capacity(self.pts.size_hint().0);
        let mut pts = self.pts.peekable();
        while pts.peek().is_some() {
            // a chunk of up to CHUNK points (the rest of the last one at the centre: computed,
            // not kept), computed point by point in a loop the compiler vectorises
            let mut d = [[0.0f64; CHUNK]; 3];
            let mut len = 0;
            for (l, p) in pts.by_ref().take(CHUNK).enumerate() {
                for a in 0..3 {
                    d[a][l] = p[a] - c[a];
                }
                len = l + 1;
            }
            let (mut e, mut surf, mut ok) = ([0.0f64; CHUNK], [0.0f64; CHUNK], [false; CHUNK]);
            for l in 0..CHUNK {
                let d = [d[0][l], d[1][l], d[2][l]];
                // as EllipsoidFit::local sums them
                let u: [f64; 3] =
                    std::array::from_fn(|i| r[i][0] * d[0] + r[i][1] * d[1] + r[i][2] * d[2]);
                (e[l], surf[l], ok[l]) = model::distance_l::<f64>(u, &sh);
            }
            for l in 0..len {
                out.push(if ok[l] { (e[l], surf[l]) } else { at_centre });
            }
        }
        out
    }
}

impl EllipsoidParams {
    /// The largest distanceimpl EllipsoidParams {
    /// The largest distance from its centre at which the surface of a body with main
    /// semi-axis <= `main`, equatorial ones <= `equatorial` and deformations within these
    /// parameters' bounds can lie, metres.
    pub fn extent_bound(&self, main: f64, equatorial: f64) -> f64 {
        model::extent(&Shape {
            a: [main, equatorial, equatorial],
            t: self.max_taper.max(0.0),
            k: [self.max_bend.max(0.0), 0.0],
        })
    }
}

/// Points of the coarse stage of a fit, at most (a fit of fewer than 1.5 times as many has
/// none).
const COARSE: usize = 100;
/// Levenberg-Marquardt iterations on all the points after the coarse stage, at most.
const POLISH: usize = 3;
/// Relative decrease of the cost that ends the coarse stage, and the fit.
const REL_COARSE: f64 = 1e-3;
const REL: f64 = 1e-4;
/// The first damping (relative to the normal equations' diagonal).
const MU0: f64 = 1e-3;

/// A right-handed rotation whose first column is `main` (unit) and second near `second`.
fn frame(main: Vector3<f64>, second: Vector3<f64>) -> Option<Rotation3<f64>> {
    let x = main.try_normalize(1e-12)?;
    let y = (second - x * x.dot(&second)).try_normalize(1e-12)?;
    let z = x.cross(&y);
    Some(Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[
        x, y, z,
    ])))
}

/// Fits the deformed ellipsoid to `points` (metres); see the module docs.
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

    // Coarse to fine: the iterations that move far run on an evenly strided third (at most
    // COARSE points), a few polish the result on all of them.
    let stride = if 2 * n >= 3 * COARSE {
        n.div_ceil(COARSE)
    } else {
        1
    };
    let qc: Vec<Vector3<f64>> = q.iter().step_by(stride).copied().collect();
    let sphere = fit_sphere(
        &sub.iter().step_by(stride).copied().collect::<Vec<Point>>(),
        &SphereParams {
            radius_prior: params.axis_prior,
            prior_weight: params.prior_weight,
            tol: None,
            iterations: 8,
            huber: params.huber,
            init: None,
            max_points: 0,
        },
    );
    if !sphere.ok {
        return BAD_ELLIPSOID;
    }
    let coarse = Problem::new(&qc, params);
    let it = params.iterations;
    let e = [ev(0), ev(1), ev(2)];
    let starts = Starts::new(&qc, &e, [lam(0), lam(1), lam(2)], &sphere, mean, params);
    let first = frame(e[0], e[1]);
    let rel = if stride > 1 { REL_COARSE } else { REL };
    let best = if lam(0) < 1.5 * lam(1) {
        // A round patch: the main axis may also point along its normal (a fruit seen
        // end-on, or an oblate one). A few iterations from each start, then the better one
        // to the end.
        let second = frame(e[2], e[0]);
        let short = it.div_ceil(4);
        let tries: Vec<(State, f64, f64)> = [first, second]
            .into_iter()
            .flatten()
            .filter_map(|f| coarse.solve(starts.best(&coarse, f), short, rel, MU0))
            .collect();
        tries
            .into_iter()
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .and_then(|(s, _, mu)| coarse.solve(s, it - short, rel, mu))
    } else {
        first.and_then(|f| coarse.solve(starts.best(&coarse, f), it, rel, MU0))
    };
    let Some((mut st, _, mu)) = best else {
        return BAD_ELLIPSOID;
    };
    if stride > 1 {
        match Problem::new(&q, params).solve(st, POLISH.min(it), REL, mu.min(MU0)) {
            Some((s, _, _)) => st = s,
            None => return BAD_ELLIPSOID,
        }
    }
    finish(&st, mean, &sub, params)
}

/// The fit from the final state: world frame, the main axis turned toward the wider end,
/// RMS and inlier share on `sub`.
fn finish(st: &State, mean: Vector3<f64>, sub: &[Point], params: &EllipsoidParams) -> EllipsoidFit {
    let a = st.l.map(f64::exp);
    let m = st.rot.matrix();
    let col = |k: usize| [m[(0, k)], m[(1, k)], m[(2, k)]];
    let (mut r0, mut r1, r2) = (col(0), col(1), col(2));
    let (mut t, mut k) = (st.t, st.k);
    if t < 0.0 {
        // half a turn about the second equatorial axis: z -> -z, x -> -x
        r0 = r0.map(|x| -x);
        r1 = r1.map(|x| -x);
        t = -t;
        k[0] = -k[0];
    }
    let centre = st.c + mean;
    let mut fit = EllipsoidFit {
        center: [centre.x, centre.y, centre.z],
        axes: a,
        rotation: [r0, r1, r2],
        taper: t,
        bend: k,
        rms: f64::INFINITY,
        inlier_fraction: 0.0,
        n: sub.len(),
        ok: false,
    };
    let cap = (3.0 * params.huber).powi(2);
    let mut sq = 0.0;
    let mut on = 0usize;
    for (e, surf) in fit.residuals(sub.iter()) {
        sq += (e * e).min(cap);
        if e.abs() <= params.tol.unwrap_or(0.25 * surf) {
            on += 1;
        }
    }
    let n = sub.len() as f64;
    fit.rms = (sq / n).sqrt();
    fit.inlier_fraction = on as f64 / n;
    fit.ok = fit.center.iter().all(|x| x.is_finite())
        && fit.axes.iter().all(|x| x.is_finite() && *x > 0.0)
        && fit.taper.is_finite()
        && fit.bend.iter().all(|x| x.is_finite())
        && fit.rms.is_finite();
    if !fit.ok {
        return BAD_ELLIPSOID;
    }
    fit
}
