//! One-sided scans: a fruit's body lies behind the surface the sensor saw.
//!
//! A single view sees only the front of each fruit, so every body's centre lies behind its
//! points, away from the sensor. A small cap, or an arc of a fruit's rim (a bicolour fruit's
//! red edge, a fruit half hidden), is explained about as well by a body on either side of it
//! (the mirror image across the points' plane), and the fit sometimes takes the one in front:
//! a centre off the fruit, a false positive where the fruit is missed (docs/ACCURACY.md,
//! "Single-view misses in the refinement"). detect() is given no sensor position; the scan's
//! well-supported fruit give it: their centres lie behind their points, so the lines from
//! their points' centroids back along their centre offsets meet near the sensor when the scan
//! is one-sided (the offsets agree), and not when the fruit were seen from all round. A body
//! whose centre lies in front of its points along the ray from that point is refitted (a
//! sphere with the refinement's size prior) from its mirror image behind them; the refit
//! replaces it if it lies behind and passes the acceptance tests. Nothing else changes: no
//! group is dropped or added, and the sphere model skips this step.

use super::accept::body_tests;
use super::shape::Fit;
use super::Ctx;
use crate::ellipsoid::EllipsoidFit;
use crate::point::Point;
use crate::sphere::{fit_sphere, SphereParams};
use nalgebra::{Matrix3, Vector3};

/// Fruit with at least this many points say where the view comes from.
pub(super) const VIEW_POINTS: usize = 40;
/// ... at least this many of them ...
const VIEW_FRUIT: usize = 3;
/// ... whose unit centre offsets (centre minus the points' centroid) have a mean at least this
/// long: a one-sided scan (a view cone of 60-80 degrees leaves about 0.85-0.95; fruit seen
/// from all round leave offsets in every direction).
const VIEW_AGREEMENT: f64 = 0.7;

fn vec(p: &Point) -> Vector3<f64> {
    Vector3::new(p[0], p[1], p[2])
}

/// The centroid of the points `idx`, and the unit normal of their least-squares plane.
pub(super) fn centroid_normal(p: &[Point], idx: &[usize]) -> (Vector3<f64>, Matrix3<f64>) {
    let n = idx.len().max(1) as f64;
    let mean = idx.iter().fold(Vector3::zeros(), |a, &i| a + vec(&p[i])) / n;
    let mut cov = Matrix3::<f64>::zeros();
    for &i in idx {
        let q = vec(&p[i]) - mean;
        cov += q * q.transpose();
    }
    let eig = (cov / n).symmetric_eigen();
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let (a, b) = (
        eig.eigenvectors.column(order[0]).into_owned(),
        eig.eigenvectors.column(order[1]).into_owned(),
    );
    // right-handed: the third column (the plane's normal) a x b
    let frame = Matrix3::from_columns(&[a, b, a.cross(&b)]);
    (mean, frame)
}

/// The scan's sensor position, if the accepted bodies say it: `items` are each group's
/// points' centroid and its body's centre (in a fixed order). The point nearest (least
/// squares) to the lines through each well-supported group's centroid along its centre offset
/// (`supported`: the groups with at least [`VIEW_POINTS`] points), when at least
/// [`VIEW_FRUIT`] of them agree on one side ([`VIEW_AGREEMENT`]) and at least 80 % of them
/// have their centre behind their points as seen from it; see the module docs.
pub(super) fn sensor_position(items: &[(Vector3<f64>, Point, bool)]) -> Option<Vector3<f64>> {
    let offsets: Vec<(Vector3<f64>, Vector3<f64>)> = items
        .iter()
        .filter(|it| it.2)
        .filter_map(|&(mean, c, _)| Some((mean, (vec(&c) - mean).try_normalize(1e-12)?)))
        .collect();
    let count = offsets.len();
    let sum: Vector3<f64> = offsets.iter().fold(Vector3::zeros(), |s, (_, w)| s + w);
    if count < VIEW_FRUIT || sum.norm() < VIEW_AGREEMENT * count as f64 {
        return None;
    }
    let mut a = Matrix3::<f64>::zeros();
    let mut b = Vector3::zeros();
    for (mean, w) in &offsets {
        let proj = Matrix3::identity() - w * w.transpose();
        a += proj;
        b += proj * mean;
    }
    let o = a.try_inverse()? * b;
    let near = offsets
        .iter()
        .filter(|(m, w)| w.dot(&(m - o)) > 0.0)
        .count();
    (5 * near >= 4 * count).then_some(o)
}

/// For a body `fit` of the points `idx` whose centre lies in front of them along the ray from
/// `sensor` to their centroid: the body refitted from its mirror image behind them, with the share of the points on
/// its surface, if it lies behind and passes the acceptance tests; None otherwise (also for
/// a body already behind).
pub(super) fn behind_fit(
    ctx: &Ctx,
    idx: &[usize],
    fit: &Fit,
    sensor: &Vector3<f64>,
) -> Option<(Fit, f64)> {
    let (mean, frame) = centroid_normal(ctx.p, idx);
    let u = &(mean - sensor).try_normalize(1e-12)?;
    let off = vec(&fit.center) - mean;
    if off.dot(u) >= 0.0 {
        return None;
    }
    let mut normal = frame.column(2).into_owned();
    if normal.dot(u) < 0.0 {
        normal = -normal;
    }
    // the mirror image across the points' plane, behind it
    let depth = off.dot(&normal).abs().max(ctx.prm.r_min);
    let start = mean + (off - off.dot(&normal) * normal) + depth * normal;
    let pts: Vec<Point> = idx.iter().map(|&i| ctx.p[i]).collect();
    let s = fit_sphere(
        &pts,
        &SphereParams {
            radius_prior: ctx.prm.radius_prior,
            prior_weight: ctx.prm.prior_weight,
            tol: None,
            iterations: 12,
            huber: 0.003,
            init: Some(([start.x, start.y, start.z], fit.radius.min(ctx.prm.r_max))),
            max_points: ctx.fit_points,
        },
    );
    if !s.ok || (vec(&s.center) - mean).dot(u) <= 0.0 {
        return None;
    }
    // the sphere as a round body of the fruit model (its axes along the points' spread)
    let body = match fit.ell {
        None => Fit {
            center: s.center,
            radius: s.radius,
            rms: s.rms,
            ok: true,
            ell: None,
        },
        Some(_) => {
            let col = |k: usize| {
                let c = frame.column(k);
                [c[0], c[1], c[2]]
            };
            let ell = EllipsoidFit {
                center: s.center,
                axes: [s.radius; 3],
                rotation: [col(0), col(1), col(2)],
                taper: 0.0,
                bend: [0.0, 0.0],
                rms: s.rms,
                inlier_fraction: s.inlier_fraction,
                n: s.n,
                ok: true,
            };
            Fit {
                center: s.center,
                radius: s.radius,
                rms: s.rms,
                ok: true,
                ell: Some(ell),
            }
        }
    };
    let frac = body_tests(ctx, idx, &body)?;
    Some((body, frac))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::refine::RefineParams;

    /// The part of a sphere (centre, radius) a sensor at the origin sees within `cone` of
    /// the ray to the centre, `n` points of a spiral over the whole sphere.
    fn front_cap(c: Point, r: f64, n: usize, cone: f64) -> Vec<Point> {
        let v = -vec(&c).normalize();
        (0..n)
            .filter_map(|i| {
                let z = 1.0 - 2.0 * (i as f64 + 0.5) / n as f64;
                let t = i as f64 * 2.399_963;
                let s = (1.0 - z * z).sqrt();
                let d = Vector3::new(s * t.cos(), s * t.sin(), z);
                (d.dot(&v) >= cone.cos()).then(|| [c[0] + r * d.x, c[1] + r * d.y, c[2] + r * d.z])
            })
            .collect()
    }

    #[test]
    fn the_sensor_is_where_the_fruits_centre_offsets_meet() {
        let centres = [
            [0.2, 0.1, 0.8],
            [-0.25, 0.05, 0.75],
            [0.0, -0.2, 0.9],
            [0.1, 0.25, 0.7],
        ];
        let items: Vec<(Vector3<f64>, Point, bool)> = centres
            .iter()
            .map(|&c| {
                let p = front_cap(c, 0.04, 2000, 0.9);
                let idx: Vec<usize> = (0..p.len()).collect();
                (centroid_normal(&p, &idx).0, c, true)
            })
            .collect();
        let o = sensor_position(&items).expect("a one-sided scan");
        assert!(o.norm() < 0.01, "{o:?}");
        // too few well-supported fruit, or fruit seen from all round: no sensor
        let few: Vec<_> = items.iter().map(|&(m, c, _)| (m, c, false)).collect();
        assert!(sensor_position(&few).is_none());
        let round: Vec<_> = items
            .iter()
            .enumerate()
            .map(|(k, &(m, c, s))| {
                let c = if k % 2 == 0 {
                    c
                } else {
                    (2.0 * m - vec(&c)).into()
                };
                (m, [c[0], c[1], c[2]], s)
            })
            .collect();
        assert!(sensor_position(&round).is_none());
    }

    #[test]
    fn a_body_in_front_of_its_cap_is_refitted_behind_it() {
        // a 4 cm fruit 0.8 m from the sensor, its front cap (45 degrees each way)
        let c = [0.05, -0.02, 0.8];
        let pts = front_cap(c, 0.04, 3000, 0.8);
        let ctx = Ctx {
            p: &pts,
            prm: RefineParams::default(),
            merge_points: 150,
            fit_points: 150,
            crease_reach: None,
        };
        let idx: Vec<usize> = (0..pts.len()).collect();
        let fit = ctx.fit(&idx, None, 150);
        assert!(fit.ok && super::super::dist(&fit.center, &c) < 0.003);
        let o = Vector3::zeros();
        // the fit itself is behind its points: kept
        assert!(behind_fit(&ctx, &idx, &fit, &o).is_none());
        // its mirror image across the cap's plane, in front of the points: refitted behind
        let (mean, frame) = centroid_normal(&pts, &idx);
        let n = frame.column(2).into_owned();
        let m = vec(&c) - 2.0 * (vec(&c) - mean).dot(&n) * n;
        let front = Fit {
            center: [m.x, m.y, m.z],
            ..fit
        };
        assert!((m - mean).dot(&(mean - o)) < 0.0);
        let (body, frac) = behind_fit(&ctx, &idx, &front, &o).expect("refitted");
        assert!(frac > 0.9, "{frac}");
        let e = vec(&body.center) - vec(&c);
        assert!(e.norm() < 0.003, "{body:?}");
        assert!(body.ell.is_some_and(|e| (e.axes[0] - 0.04).abs() < 0.002));
        // with the sensor on the other side, the same body is behind: kept
        assert!(behind_fit(&ctx, &idx, &front, &(2.0 * vec(&c))).is_none());
    }
}
