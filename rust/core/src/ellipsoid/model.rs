//! The deformed body in its own frame: the residual of a point, its gradient, and the body's
//! size (width, length along the bent axis, volume).
//!
//! Local coordinates `u = (z, x, y)`: `z` along the main axis, `(x, y)` along the two
//! equatorial axes. The body is the ellipsoid `|w / a| = 1` (semi-axes `a = (a0, a1, a2)`)
//! mapped by (Barr 1984; Solina & Bajcsy 1990, in that order) a linear taper along the main
//! axis and a parabolic bend of it:
//!
//! ```text
//! u = D(w) = (w_z,  c(w_z) + f(w_z) (w_x, w_y)),   f(z) = 1 + t z / a0,
//!                                                  c(z) = (k_x, k_y) z^2 / (2 a0)
//! ```
//!
//! `t` (dimensionless, |t| < 1) scales the cross-section linearly from `1 - t` at `z = -a0` to
//! `1 + t` at `z = a0`; `k = (k_x, k_y)` is the bend: the centreline's offset in the
//! equatorial plane, whose slope at the ends `z = +-a0` is `|k|` (the bend direction is
//! found from the data, no angle parameter, no singularity at `k = 0`). Cross-sections stay
//! in the planes `z = const` (the parabolic bend), so `z` is the extent along the main axis,
//! the width is that of the straightened fruit, and the volume is the tapered ellipsoid's.
//!
//! The inverse map is closed-form: `w = (z, ((x, y) - c(z)) / f(z))`. With `s = |w / a|` (1 on
//! the surface, < 1 inside) the point's surface point is `D(w / s)` (the undeformed ray's
//! surface point, mapped), and the residual is the signed distance to it,
//!
//! ```text
//! e = (1 - 1/s) |m|,   m = (z,  k z^2 / (2 a0) (1 + 1/s) + w_eq (1 + t z / a0 (1 + 1/s)))
//! ```
//!
//! (`u - D(w / s) = (1 - 1/s) m`, exact algebra), which for `t = 0, k = 0` is the ellipsoid's
//! radial residual `|u| (1 - 1/s)` bit for bit in exact arithmetic, and near the surface a
//! close upper bound of the geometric distance for fruit-like deformations.

/// Smallest taper factor `f(z)` used in the inverse map (points beyond a sharp tip).
const F_MIN: f64 = 0.05;

/// Index of each variable in the gradient of [`residual_grad`].
pub(super) const DZ: usize = 0;
pub(super) const DL: usize = 3; // log semi-axes l0, l1, l2
pub(super) const DT: usize = 6; // taper
pub(super) const DK: usize = 7; // bend kx, ky

/// The deformed body's shape (not its pose).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct Shape {
    pub a: [f64; 3],
    pub t: f64,
    pub k: [f64; 2],
}

/// Residual `e` (metres, > 0 outside), distance `|D(w / s)|` of the surface point from the
/// centre, and the scaled norm `s` of the point `u` (local coordinates). `None` at the
/// centre (`s` or `|m|` zero) or for non-finite values.
#[inline]
pub(super) fn residual(u: &[f64; 3], sh: &Shape) -> Option<(f64, f64, f64)> {
    let [a0, a1, a2] = sh.a;
    let z = u[0];
    let zeta = z / a0;
    let f = (1.0 + sh.t * zeta).max(F_MIN);
    let cz = 0.5 * z * zeta;
    let w1 = (u[1] - sh.k[0] * cz) / f;
    let w2 = (u[2] - sh.k[1] * cz) / f;
    let (r1, r2) = (w1 / a1, w2 / a2);
    let s = (zeta * zeta + r1 * r1 + r2 * r2).sqrt();
    if s.is_nan() || s <= 1e-12 {
        return None;
    }
    let sig = 1.0 / s;
    let g = 1.0 + sig;
    let kk = 1.0 + sh.t * zeta * g;
    let m1 = sh.k[0] * cz * g + w1 * kk;
    let m2 = sh.k[1] * cz * g + w2 * kk;
    let mm = (z * z + m1 * m1 + m2 * m2).sqrt();
    if mm.is_nan() || mm <= 1e-15 {
        return None;
    }
    let e = (1.0 - sig) * mm;
    // the surface point D(w / s) = u - (1 - 1/s) m
    let fac = 1.0 - sig;
    let (p0, p1, p2) = (z - fac * z, u[1] - fac * m1, u[2] - fac * m2);
    let surf = (p0 * p0 + p1 * p1 + p2 * p2).sqrt();
    e.is_finite().then_some((e, surf, s))
}

/// [`residual`]'s `e` and `s`, and the gradient of `e` with respect to
/// `(z, x, y, ln a0, ln a1, ln a2, t, kx, ky)` into `grad`.
#[inline]
pub(super) fn residual_grad(u: &[f64; 3], sh: &Shape, grad: &mut [f64; 9]) -> Option<(f64, f64)> {
    type D = [f64; 9];
    #[inline(always)]
    fn lin(a: f64, x: &D, b: f64, y: &D) -> D {
        std::array::from_fn(|i| a * x[i] + b * y[i])
    }
    let [a0, a1, a2] = sh.a;
    let inv_a0 = 1.0 / a0;
    let z = u[0];
    let zeta = z * inv_a0;
    let mut dzeta = [0.0; 9];
    dzeta[DZ] = inv_a0;
    dzeta[DL] = -zeta;
    // the bend's offset k z^2 / (2 a0) = k cz
    let cz = 0.5 * z * zeta;
    let mut dcz = [0.0; 9];
    dcz[DZ] = zeta;
    dcz[DL] = -cz;
    let f_raw = 1.0 + sh.t * zeta;
    let (f, df) = if f_raw > F_MIN {
        let mut df = lin(sh.t, &dzeta, 0.0, &dzeta);
        df[DT] += zeta;
        (f_raw, df)
    } else {
        (F_MIN, [0.0; 9])
    };
    let inv_f = 1.0 / f;
    let mut w = [0.0; 2];
    let mut dw = [[0.0; 9]; 2];
    for i in 0..2 {
        // h = x_i - k_i cz, w = h / f
        let h = u[1 + i] - sh.k[i] * cz;
        let mut dh = lin(-sh.k[i], &dcz, 0.0, &dcz);
        dh[1 + i] += 1.0;
        dh[DK + i] -= cz;
        w[i] = h * inv_f;
        dw[i] = lin(inv_f, &dh, -w[i] * inv_f, &df);
    }
    let r = [w[0] / a1, w[1] / a2];
    let s2 = zeta * zeta + r[0] * r[0] + r[1] * r[1];
    let s = s2.sqrt();
    if s.is_nan() || s <= 1e-12 {
        return None;
    }
    // ds = (zeta dzeta + sum r_i dr_i) / s,  dr_i = dw_i / a_i - r_i dl_i
    let mut ds = lin(zeta / s, &dzeta, 0.0, &dzeta);
    for i in 0..2 {
        let ai = sh.a[1 + i];
        for (v, d) in ds.iter_mut().zip(dw[i].iter()) {
            *v += r[i] / (s * ai) * d;
        }
        ds[DL + 1 + i] -= r[i] * r[i] / s;
    }
    let sig = 1.0 / s;
    let dsig = lin(-sig * sig, &ds, 0.0, &ds);
    let g = 1.0 + sig;
    // kk = 1 + t zeta g
    let kk = 1.0 + sh.t * zeta * g;
    let mut dkk = lin(sh.t * g, &dzeta, sh.t * zeta, &dsig);
    dkk[DT] += zeta * g;
    let mut m = [z, 0.0, 0.0];
    let mut dm = [[0.0; 9]; 3];
    dm[0][DZ] = 1.0;
    for i in 0..2 {
        // m_i = k_i cz g + w_i kk
        m[1 + i] = sh.k[i] * cz * g + w[i] * kk;
        let mut d = lin(sh.k[i] * g, &dcz, sh.k[i] * cz, &dsig);
        d[DK + i] += cz * g;
        for j in 0..9 {
            d[j] += kk * dw[i][j] + w[i] * dkk[j];
        }
        dm[1 + i] = d;
    }
    let mm = (m[0] * m[0] + m[1] * m[1] + m[2] * m[2]).sqrt();
    if mm.is_nan() || mm <= 1e-15 {
        return None;
    }
    let e = (1.0 - sig) * mm;
    let fac = (1.0 - sig) / mm;
    for j in 0..9 {
        grad[j] = -mm * dsig[j] + fac * (m[0] * dm[0][j] + m[1] * dm[1][j] + m[2] * dm[2][j]);
    }
    e.is_finite().then_some((e, s))
}

/// Largest relative cross-section of the tapered profile, `max over |zeta| <= 1 of
/// sqrt(1 - zeta^2) (1 + t zeta)` (1 for `t = 0`), and where it is (`zeta`).
pub(super) fn widest(t: f64) -> (f64, f64) {
    if t.abs() < 1e-12 {
        return (1.0, 0.0);
    }
    // d/dzeta = 0: 2 t zeta^2 + zeta - t = 0
    let zeta = (-1.0 + (1.0 + 8.0 * t * t).sqrt()) / (4.0 * t);
    ((1.0 - zeta * zeta).max(0.0).sqrt() * (1.0 + t * zeta), zeta)
}

/// Arc length of the bent main axis from `z = -a0` to `a0` for an end slope `kappa`:
/// `a0 (sqrt(1 + kappa^2) + asinh(kappa) / kappa)` (2 a0 straight).
pub(super) fn arc_length(a0: f64, kappa: f64) -> f64 {
    let k = kappa.abs();
    if k < 1e-8 {
        return 2.0 * a0;
    }
    a0 * ((1.0 + k * k).sqrt() + k.asinh() / k)
}

/// Volume of the tapered ellipsoid (the bend shears cross-sections and keeps it):
/// `pi a0 a1 a2 (4/3 + 4 t^2 / 15)`.
pub(super) fn volume(a: &[f64; 3], t: f64) -> f64 {
    std::f64::consts::PI * a[0] * a[1] * a[2] * (4.0 / 3.0 + 4.0 * t * t / 15.0)
}

/// The largest distance of the body's surface from its centre, an upper bound within about
/// 1 %: the maximum over 129 sections `zeta` of `|(z, offset + radius)|`, plus 1 % (the
/// largest semi-axis, exactly, for the plain ellipsoid).
pub(super) fn extent(sh: &Shape) -> f64 {
    let [a0, a1, a2] = sh.a;
    let eq = a1.max(a2);
    let kn = sh.k[0].hypot(sh.k[1]);
    let mut best = a0.max(eq);
    for i in 0..=128 {
        let zeta = -1.0 + i as f64 / 64.0;
        let f = (1.0 + sh.t * zeta).max(0.0);
        let r = eq * f * (1.0 - zeta * zeta).max(0.0).sqrt() + 0.5 * kn * a0 * zeta * zeta;
        best = best.max((a0 * a0 * zeta * zeta + r * r).sqrt());
    }
    if sh.t == 0.0 && kn == 0.0 {
        // the ellipsoid: the maximum is at a section of the grid (an end or the centre)
        return best;
    }
    // the sections' grid misses the maximum by well under 1 %
    best * 1.01
}
