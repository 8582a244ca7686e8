//! Robust sphere fit for the refined fruit centre and radius (nalgebra for the small
//! normal equations).
//!
//! Algebraic (Kasa) least squares for the start, then Gauss-Newton on the geometric
//! residuals |p - c| - R with Huber weights and a soft prior pulling R toward a typical fruit
//! radius, which keeps small caps of occluded fruit well posed.

use crate::point::Point;
use nalgebra::{Matrix4, Vector3, Vector4};

/// The parameters of [`fit_sphere`] (metres).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SphereParams {
    /// Radius the soft prior pulls toward.
    pub radius_prior: f64,
    /// Weight of the prior relative to the data (times the number of points).
    pub prior_weight: f64,
    /// Residual up to which a point counts as on the sphere; `None`: a quarter of the radius.
    pub tol: Option<f64>,
    /// Gauss-Newton iterations at most.
    pub iterations: usize,
    /// Huber threshold on the residuals.
    pub huber: f64,
    /// A previous fit (centre, radius) replacing the algebraic start.
    pub init: Option<(Point, f64)>,
    /// Fit an evenly strided subset of at most this many points (0: all).
    pub max_points: usize,
}

/// A fitted sphere.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SphereFit {
    /// Centre, metres.
    pub center: Point,
    /// Radius, metres.
    pub radius: f64,
    /// Robust RMS of the geometric residuals (each capped at 3 huber), metres.
    pub rms: f64,
    /// Share of the points within `tol` of the surface.
    pub inlier_fraction: f64,
    /// Points used.
    pub n: usize,
    /// False for fewer than 4 points or a degenerate fit.
    pub ok: bool,
}

const BAD: SphereFit = SphereFit {
    center: [f64::NAN; 3],
    radius: f64::NAN,
    rms: f64::INFINITY,
    inlier_fraction: 0.0,
    n: 0,
    ok: false,
};

/// Fits a sphere to `points` (metres).
pub fn fit_sphere(points: &[Point], params: &SphereParams) -> SphereFit {
    let stride = if params.max_points > 0 && points.len() > params.max_points {
        points.len().div_ceil(params.max_points)
    } else {
        1
    };
    let p: Vec<Vector3<f64>> = points
        .iter()
        .step_by(stride)
        .map(|v| Vector3::new(v[0], v[1], v[2]))
        .collect();
    let n = p.len();
    if n < 4 {
        return BAD;
    }
    let mean = p.iter().fold(Vector3::zeros(), |a, v| a + v) / n as f64;
    let q: Vec<Vector3<f64>> = p.iter().map(|v| v - mean).collect();
    let scale = (q.iter().map(|v| v.norm_squared()).sum::<f64>() / n as f64).sqrt();
    if !(scale.is_finite() && scale > 0.0) {
        return BAD;
    }
    let (mut c, mut radius) = match params.init {
        Some((centre, r)) => (Vector3::new(centre[0], centre[1], centre[2]) - mean, r),
        None => {
            // Kasa: |q|^2 = 2 c.q + d, normal equations in centred coordinates.
            let mut ata = Matrix4::<f64>::zeros();
            let mut atb = Vector4::<f64>::zeros();
            for v in &q {
                let row = Vector4::new(2.0 * v.x, 2.0 * v.y, 2.0 * v.z, 1.0);
                ata += row * row.transpose();
                atb += row * v.norm_squared();
            }
            let Some(sol) = (ata + Matrix4::identity() * 1e-15).lu().solve(&atb) else {
                return BAD;
            };
            let c = Vector3::new(sol[0], sol[1], sol[2]);
            let r2 = sol[3] + c.norm_squared();
            if !(r2.is_finite() && r2 > 0.0) {
                return BAD;
            }
            (c, r2.sqrt())
        }
    };
    if radius > 50.0 * params.radius_prior.max(scale) {
        // Nearly flat: start at the prior radius behind the plane, on the side Kasa chose.
        c = c / c.norm() * params.radius_prior;
        radius = params.radius_prior;
    }
    let lam = params.prior_weight * n as f64;
    for _ in 0..params.iterations {
        let mut h = Matrix4::<f64>::zeros();
        let mut g = Vector4::<f64>::zeros();
        for v in &q {
            let d = v - c;
            let dist = d.norm().max(1e-9);
            let e = dist - radius;
            let w = (params.huber / e.abs().max(1e-12)).min(1.0);
            let jac = Vector4::new(-d.x / dist, -d.y / dist, -d.z / dist, -1.0);
            h += jac * (jac * w).transpose();
            g += jac * (w * e);
        }
        h[(3, 3)] += lam;
        g[3] += lam * (radius - params.radius_prior);
        let Some(step) = (h + Matrix4::identity() * 1e-12).lu().solve(&(-g)) else {
            return BAD;
        };
        c += Vector3::new(step[0], step[1], step[2]);
        radius += step[3];
        if radius.is_nan() || radius <= 0.0 {
            return BAD;
        }
        if step.amax() < 1e-5 {
            break;
        }
    }
    let tol = params.tol.unwrap_or(0.25 * radius);
    let cap = (3.0 * params.huber).powi(2);
    let mut sq = 0.0;
    let mut on = 0usize;
    for v in &q {
        let e = (v - c).norm() - radius;
        sq += (e * e).min(cap);
        if e.abs() <= tol {
            on += 1;
        }
    }
    let centre = c + mean;
    SphereFit {
        center: [centre.x, centre.y, centre.z],
        radius,
        rms: (sq / n as f64).sqrt(),
        inlier_fraction: on as f64 / n as f64,
        n,
        ok: radius.is_finite(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params() -> SphereParams {
        SphereParams {
            radius_prior: 0.04,
            prior_weight: 0.02,
            tol: None,
            iterations: 12,
            huber: 0.003,
            init: None,
            max_points: 0,
        }
    }

    #[test]
    fn recovers_a_cap() {
        // A 115-degree cap of a 4 cm sphere (the prior's radius, so the prior adds no bias),
        // with a little deterministic noise.
        let (c, r) = ([0.3, -0.2, 1.1], 0.04);
        let mut pts = Vec::new();
        for i in 0..40 {
            for j in 0..40 {
                let th = i as f64 / 40.0 * 1.0;
                let ph = j as f64 / 40.0 * std::f64::consts::TAU;
                let noise = 1e-4 * ((i * 7 + j * 13) % 5) as f64;
                let rr = r + noise;
                pts.push([
                    c[0] + rr * th.sin() * ph.cos(),
                    c[1] + rr * th.sin() * ph.sin(),
                    c[2] + rr * th.cos(),
                ]);
            }
        }
        let fit = fit_sphere(&pts, &params());
        assert!(fit.ok);
        assert!((fit.radius - r).abs() < 1e-3, "{}", fit.radius);
        for (got, want) in fit.center.iter().zip(&c) {
            assert!((got - want).abs() < 1e-3, "{:?}", fit.center);
        }
        assert!(fit.inlier_fraction > 0.99);
    }

    #[test]
    fn degenerate_inputs_are_not_ok() {
        assert!(!fit_sphere(&[[0.0; 3]; 3], &params()).ok);
        assert!(!fit_sphere(&[[1.0, 2.0, 3.0]; 50], &params()).ok);
    }
}
