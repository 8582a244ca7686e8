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

use super::lanes::Real;

/// The deformed body's shape (not its pose).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct Shape {
    pub a: [f64; 3],
    pub t: f64,
    pub k: [f64; 2],
}

/// Smallest factor of [`normal_cosine`] (a ray at most about 78 degrees off the normal).
const COS_MIN: f64 = 0.2;

/// The forward pass of [`radial`] that the fit's cost needs (also on lanes of points): the
/// residual `e`, whether it is defined (`s` and `|m|` nonzero and finite, `e` finite), and the
/// intermediates the rest of [`radial`] reads.
struct Forward<R: Real> {
    e: R,
    valid: R::Mask,
    zeta: R,
    f: R,
    clamped: R::Mask,
    r: [R; 2],
    m: [R; 3],
    mm: R,
    s: R,
    sig: R,
}

#[inline(always)]
fn forward<R: Real>(u: [R; 3], sh: &Shape) -> Forward<R> {
    let [a0, a1, a2] = sh.a.map(R::splat);
    let (t, k0, k1) = (R::splat(sh.t), R::splat(sh.k[0]), R::splat(sh.k[1]));
    let one = R::splat(1.0);
    let z = u[0];
    let zeta = z / a0;
    let f_raw = one + t * zeta;
    let clamped = f_raw.le(R::splat(F_MIN));
    let f = R::select(clamped, R::splat(F_MIN), f_raw);
    let cz = R::splat(0.5) * z * zeta;
    let w1 = (u[1] - k0 * cz) / f;
    let w2 = (u[2] - k1 * cz) / f;
    let (r1, r2) = (w1 / a1, w2 / a2);
    let s = (zeta * zeta + r1 * r1 + r2 * r2).sqrt();
    let bad_s = R::or(s.is_nan(), s.le(R::splat(1e-12)));
    let sig = one / s;
    let g = one + sig;
    let kk = one + t * zeta * g;
    let m1 = k0 * cz * g + w1 * kk;
    let m2 = k1 * cz * g + w2 * kk;
    let mm = (z * z + m1 * m1 + m2 * m2).sqrt();
    let bad_m = R::or(mm.is_nan(), mm.le(R::splat(1e-15)));
    let e = (one - sig) * mm;
    let valid = R::and(R::not(R::or(bad_s, bad_m)), e.is_finite());
    Forward {
        e,
        valid,
        zeta,
        f,
        clamped,
        r: [r1, r2],
        m: [z, m1, m2],
        mm,
        s,
        sig,
    }
}

/// The fit's radial residual ([`residual`]'s `e`) of [`LANES`](super::lanes::LANES) points
/// (or one), and whether it is defined (else [`residual`] is `None`), bit for bit
/// [`residual`]'s.
#[inline(always)]
pub(super) fn residual_e<R: Real>(u: [R; 3], sh: &Shape) -> (R, R::Mask) {
    let fw = forward(u, sh);
    (fw.e, fw.valid)
}

/// The radial residual (the distance to the surface point on the point's undeformed ray),
/// the surface point's distance from the centre, the scaled norm `s`, and with `COS` the
/// normal cosine (else 1: the fit's cost loop does not pay for it).
#[inline]
fn radial<const COS: bool>(u: &[f64; 3], sh: &Shape) -> Option<(f64, f64, f64, f64)> {
    let fw = forward::<f64>(*u, sh);
    if !fw.valid {
        return None;
    }
    let c = if COS { normal_cosine(sh, &fw) } else { 1.0 };
    Some((fw.e, surface_norm(*u, &fw), fw.s, c))
}

/// The distance of the point's surface point from the centre, `|D(w / s)|` with
/// `D(w / s) = u - (1 - 1/s) m` (local coordinates; lanes or one point).
#[inline(always)]
fn surface_norm<R: Real>(u: [R; 3], fw: &Forward<R>) -> R {
    let [z, m1, m2] = fw.m;
    let fac = R::splat(1.0) - fw.sig;
    let (p0, p1, p2) = (z - fac * z, u[1] - fac * m1, u[2] - fac * m2);
    (p0 * p0 + p1 * p1 + p2 * p2).sqrt()
}

/// The cosine between the offset `m` (the point's offset from its surface point, up to the
/// factor `1 - 1/s`) and the body's normal there, `|m . g| / (|m| |g|)` with `g` the gradient
/// of the scaled norm `s` at the point (local coordinates), at least [`COS_MIN`]; 1 for the
/// sphere. Inputs: the intermediates of [`forward`]; on
/// [`LANES`](super::lanes::LANES) points or one (`R = f64`).
#[inline(always)]
fn normal_cosine<R: Real>(sh: &Shape, fw: &Forward<R>) -> R {
    let Forward {
        zeta,
        f,
        clamped,
        r,
        m,
        mm,
        ..
    } = *fw;
    let sp = R::splat;
    let [a0, a1, a2] = sh.a.map(sp);
    let fp = R::select(clamped, sp(0.0), sp(sh.t) / (a0 * f));
    let dr1 = -(sp(sh.k[0]) * zeta / f + r[0] * a1 * fp) / a1;
    let dr2 = -(sp(sh.k[1]) * zeta / f + r[1] * a2 * fp) / a2;
    let gz = zeta / a0 + r[0] * dr1 + r[1] * dr2;
    let g1 = r[0] / (f * a1);
    let g2 = r[1] / (f * a2);
    let gn = (gz * gz + g1 * g1 + g2 * g2).sqrt();
    let c = (m[0] * gz + m[1] * g1 + m[2] * g2).abs() / (mm * gn);
    // c clamped to [COS_MIN, 1] (f64::clamp; c is finite where it is kept), else 1
    let lo = R::select(sp(COS_MIN).le(c), c, sp(COS_MIN));
    let cl = R::select(lo.le(sp(1.0)), lo, sp(1.0));
    R::select(c.is_finite(), cl, sp(1.0))
}

/// [`distance`] of [`LANES`](super::lanes::LANES) points (or one): `e`, the surface point's
/// distance from the centre, and whether they are defined (else [`distance`] is `None` and
/// the values are anything), bit for bit [`distance`]'s.
#[inline(always)]
pub(super) fn distance_l<R: Real>(u: [R; 3], sh: &Shape) -> (R, R, R::Mask) {
    let fw = forward(u, sh);
    (
        fw.e * normal_cosine(sh, &fw),
        surface_norm(u, &fw),
        fw.valid,
    )
}

/// Distance `e` of the point `u` (local coordinates) from the surface (metres, > 0 outside),
/// distance `|D(w / s)|` of its surface point from the centre, and its scaled norm `s`.
/// `None` at the centre (`s` or `|m|` zero) or for non-finite values.
///
/// `e` is the offset to the surface point on the undeformed ray (the fit's radial residual,
/// [`residual`]) projected on the body's normal (times [`normal_cosine`]): to first order
/// the point's distance to the surface, exact for the sphere. The radial residual overstates
/// the distance where the ray meets the surface obliquely, by up to `(1 + q^2) / (2 q)` on
/// the sides of an ellipsoid of aspect `q` (2.1x at 4:1): a long fruit's noise read two times
/// larger than a round one's, and the tests that compare a body's RMS with spheres' (the
/// merges) or with a fixed limit failed long fruit that one body explains. The fit keeps
/// minimising the radial residual: on one-sided caps it fixes the unseen depth better
/// (the oblique sides pull the centre in; with the distance, a half-seen pointed fruit was
/// fitted 30 % too wide in the unit tests).
#[inline]
pub(super) fn distance(u: &[f64; 3], sh: &Shape) -> Option<(f64, f64, f64)> {
    radial::<true>(u, sh).map(|(e, surf, s, c)| (e * c, surf, s))
}

/// The radial residual (the fit's residual), the surface point's distance from the centre
/// and the scaled norm `s` of the point `u` (local coordinates); `None` as [`distance`].
#[inline]
pub(super) fn residual(u: &[f64; 3], sh: &Shape) -> Option<(f64, f64, f64)> {
    radial::<false>(u, sh).map(|(e, surf, s, _)| (e, surf, s))
}

/// [`residual`]'s `e` and `s`, and the gradient of `e` with respect to
/// `(z, x, y, ln a0, ln a1, ln a2, t, kx, ky)` into `grad`: the forward pass of
/// [`residual`], then its adjoints in reverse order (one scalar output: a reverse sweep costs
/// about as much as the forward one, against nine tangents for forward differentiation).
#[cfg(test)]
pub(super) fn residual_grad(u: &[f64; 3], sh: &Shape, grad: &mut [f64; 9]) -> Option<(f64, f64)> {
    let (e, s, valid, g) = residual_grad_l::<f64>(*u, sh);
    if !valid {
        return None;
    }
    *grad = g;
    Some((e, s))
}

/// [`residual_grad`] of [`LANES`](super::lanes::LANES) points (or one): `e`, `s`, whether
/// they are defined (else [`residual_grad`] is `None`, and the other values are anything),
/// and the gradient, bit for bit [`residual_grad`]'s.
#[inline(always)]
pub(super) fn residual_grad_l<R: Real>(u: [R; 3], sh: &Shape) -> (R, R, R::Mask, [R; 9]) {
    let sp = R::splat;
    let [a0, a1, a2] = sh.a.map(sp);
    let [k1, k2] = sh.k.map(sp);
    let t = sp(sh.t);
    let one = sp(1.0);
    let half = sp(0.5);
    // forward
    let z = u[0];
    let inv_a0 = one / a0;
    let zeta = z * inv_a0;
    let cz = half * z * zeta;
    let f_raw = one + t * zeta;
    let clamped = f_raw.le(sp(F_MIN));
    let f = R::select(clamped, sp(F_MIN), f_raw);
    let inv_f = one / f;
    let h1 = u[1] - k1 * cz;
    let h2 = u[2] - k2 * cz;
    let w1 = h1 * inv_f;
    let w2 = h2 * inv_f;
    let (r1, r2) = (w1 / a1, w2 / a2);
    let s = (zeta * zeta + r1 * r1 + r2 * r2).sqrt();
    let bad_s = R::or(s.is_nan(), s.le(sp(1e-12)));
    let sig = one / s;
    let g = one + sig;
    let kk = one + t * zeta * g;
    let m1 = k1 * cz * g + w1 * kk;
    let m2 = k2 * cz * g + w2 * kk;
    let mm = (z * z + m1 * m1 + m2 * m2).sqrt();
    let bad_m = R::or(mm.is_nan(), mm.le(sp(1e-15)));
    let e = (one - sig) * mm;
    let valid = R::and(R::not(R::or(bad_s, bad_m)), e.is_finite());
    // reverse: e = (1 - sig) mm
    let mm_b = one - sig;
    let mut sig_b = -mm;
    let q = mm_b / mm;
    let mut z_b = q * z;
    let (m1_b, m2_b) = (q * m1, q * m2);
    // m_i = k_i cz g + w_i kk
    let mut k1_b = m1_b * cz * g;
    let mut k2_b = m2_b * cz * g;
    let mut cz_b = (m1_b * k1 + m2_b * k2) * g;
    let mut g_b = (m1_b * k1 + m2_b * k2) * cz;
    let mut w1_b = m1_b * kk;
    let mut w2_b = m2_b * kk;
    let kk_b = m1_b * w1 + m2_b * w2;
    // kk = 1 + t zeta g
    let mut t_b = kk_b * zeta * g;
    let mut zeta_b = kk_b * t * g;
    g_b = g_b + kk_b * t * zeta;
    // g = 1 + sig, sig = 1 / s
    sig_b = sig_b + g_b;
    let s_b = -sig_b * sig * sig;
    // s = |(zeta, r1, r2)|
    let ss = s_b * sig;
    zeta_b = zeta_b + ss * zeta;
    let (r1_b, r2_b) = (ss * r1, ss * r2);
    // r_i = w_i / a_i
    w1_b = w1_b + r1_b / a1;
    w2_b = w2_b + r2_b / a2;
    let l1_b = -r1_b * r1;
    let l2_b = -r2_b * r2;
    // w_i = h_i / f
    let h1_b = w1_b * inv_f;
    let h2_b = w2_b * inv_f;
    let f_b = -(w1_b * w1 + w2_b * w2) * inv_f;
    // h_i = x_i - k_i cz
    let x1_b = h1_b;
    let x2_b = h2_b;
    k1_b = k1_b - h1_b * cz;
    k2_b = k2_b - h2_b * cz;
    cz_b = cz_b - (h1_b * k1 + h2_b * k2);
    // f = 1 + t zeta (a constant where clamped)
    t_b = R::select(clamped, t_b, t_b + f_b * zeta);
    zeta_b = R::select(clamped, zeta_b, zeta_b + f_b * t);
    // cz = z zeta / 2
    z_b = z_b + half * cz_b * zeta;
    zeta_b = zeta_b + half * cz_b * z;
    // zeta = z / a0
    z_b = z_b + zeta_b * inv_a0;
    let l0_b = -zeta_b * zeta;
    (
        e,
        s,
        valid,
        [z_b, x1_b, x2_b, l0_b, l1_b, l2_b, t_b, k1_b, k2_b],
    )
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
