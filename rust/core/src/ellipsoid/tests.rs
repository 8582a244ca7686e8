//! The fit against known bodies: plain ellipsoids (whole, half seen by a camera, small caps,
//! with outliers), bent and tapered fruit, degenerate input; the model's residual and
//! gradient against their definitions.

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
        taper: 0.0,
        bend: [0.0; 2],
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

/// The body's point for the undeformed direction `dir` (unit sphere, local frame):
/// `D(dir * a)`.
fn deformed(dir: &Vector3<f64>, sh: &Shape) -> Vector3<f64> {
    let w = dir.component_mul(&Vector3::new(sh.a[0], sh.a[1], sh.a[2]));
    let zeta = w.x / sh.a[0];
    let f = 1.0 + sh.t * zeta;
    let off = 0.5 * w.x * zeta;
    Vector3::new(w.x, sh.k[0] * off + f * w.y, sh.k[1] * off + f * w.z)
}

/// Points on a tapered, bent ellipsoid (local shape `sh`, main axis `main`, centre `c`) on a
/// spiral, moved by deterministic noise along the surface normal; only those whose normal
/// faces `view` when given (the half a camera looking along `view` sees).
fn body_points(
    c: Point,
    sh: &Shape,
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
        let p = deformed(&dir, sh);
        // the surface normal: the cross product of two tangents (by differences on the sphere)
        let e1 = dir.cross(&Vector3::new(0.37, 0.61, 0.7)).normalize();
        let e2 = dir.cross(&e1);
        let h = 1e-6;
        let t1 = deformed(&(dir + e1 * h).normalize(), sh) - p;
        let t2 = deformed(&(dir + e2 * h).normalize(), sh) - p;
        let mut nrm = t1.cross(&t2).normalize();
        if nrm.dot(&(p - deformed(&Vector3::zeros(), sh))) < 0.0 {
            nrm = -nrm;
        }
        let wn = m * nrm;
        if let Some(v) = view {
            if wn.dot(&Vector3::new(v[0], v[1], v[2])) >= 0.0 {
                continue;
            }
        }
        let jitter = noise * (((i * 7919) % 13) as f64 / 6.0 - 1.0);
        let q = m * (p + nrm * jitter) + Vector3::new(c[0], c[1], c[2]);
        out.push([q.x, q.y, q.z]);
    }
    out
}

fn dist3(a: Point, b: Point) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// The world bend vector of the generated body (end slope along the frame's columns).
fn bend_world(sh: &Shape, main: [f64; 3]) -> [f64; 3] {
    let rot = frame(
        Vector3::new(main[0], main[1], main[2]),
        Vector3::new(0.3, 1.0, 0.1),
    )
    .expect("a frame");
    let v = rot.matrix() * Vector3::new(0.0, sh.k[0], sh.k[1]);
    [v.x, v.y, v.z]
}

#[test]
fn model_residual_is_zero_on_the_surface_and_signed() {
    let sh = Shape {
        a: [0.09, 0.025, 0.027],
        t: 0.7,
        k: [0.35, -0.2],
    };
    for i in 0..200 {
        let z = 1.0 - 2.0 * (i as f64 + 0.5) / 200.0;
        let t = i as f64 * 2.399_963;
        let s = (1.0 - z * z).sqrt();
        let dir = Vector3::new(z, s * t.cos(), s * t.sin());
        let p = deformed(&dir, &sh);
        let (e, surf, sc) = model::residual(&[p.x, p.y, p.z], &sh).expect("a residual");
        assert!(e.abs() < 1e-12 && (sc - 1.0).abs() < 1e-12, "{e} {sc}");
        assert!((surf - p.norm()).abs() < 1e-12);
        // the centreline point at the same section is inside, a point pushed outward along
        // the section's radius is outside
        let c = deformed(&Vector3::new(z, 0.0, 0.0), &sh) * 0.0
            + Vector3::new(
                p.x,
                sh.k[0] * 0.5 * p.x * p.x / sh.a[0],
                sh.k[1] * 0.5 * p.x * p.x / sh.a[0],
            );
        let out = p + (p - c) * 0.1;
        let inn = p - (p - c) * 0.1;
        assert!(model::residual(&[out.x, out.y, out.z], &sh).expect("r").0 > 0.0);
        let (ei, _, si) = model::residual(&[inn.x, inn.y, inn.z], &sh).expect("r");
        assert!(ei < 0.0 && si < 1.0);
    }
    // the plain ellipsoid: the radial residual |u| (1 - 1/s)
    let pl = Shape {
        a: [0.1, 0.05, 0.04],
        t: 0.0,
        k: [0.0; 2],
    };
    let u = [0.03, -0.02, 0.05];
    let s = ((0.03f64 / 0.1).powi(2) + (0.02f64 / 0.05).powi(2) + (0.05f64 / 0.04).powi(2)).sqrt();
    let rho = (0.03f64 * 0.03 + 0.02 * 0.02 + 0.05 * 0.05).sqrt();
    let (e, surf, sc) = model::residual(&u, &pl).expect("r");
    assert!((e - rho * (1.0 - 1.0 / s)).abs() < 1e-15 && (surf - rho / s).abs() < 1e-15);
    assert!((sc - s).abs() < 1e-15);
    // ... and its distance: that offset projected on the normal, (s - 1) / |grad s| (Sampson's
    // first-order distance) with grad s = (u / a^2) / s
    let (d, dsurf, ds) = model::distance(&u, &pl).expect("d");
    let gn = ((0.03f64 / 0.01).powi(2) + (0.02f64 / 0.0025).powi(2) + (0.05f64 / 0.0016).powi(2))
        .sqrt()
        / s;
    assert!((d - (s - 1.0) / gn).abs() < 1e-14, "{d} {}", (s - 1.0) / gn);
    assert!(d < e && dsurf == surf && ds == sc);
}

#[test]
fn distance_is_near_the_geometric_one_on_a_long_bent_tapered_body() {
    // points 1 mm off the surface along its normal (finite differences of the scaled norm):
    // on a 4:1 spheroid the radial residual overstates the offset by up to 2.1x on the
    // sides, the distance stays within 5 % of it (first order: 10 % on a tapered, bent body)
    let bodies = [
        Shape {
            a: [0.1, 0.025, 0.025],
            t: 0.0,
            k: [0.0; 2],
        },
        Shape {
            a: [0.1, 0.025, 0.027],
            t: 0.7,
            k: [0.35, -0.1],
        },
    ];
    let scaled = |q: &Vector3<f64>, sh: &Shape| model::residual(&[q.x, q.y, q.z], sh).expect("s").2;
    for (b, sh) in bodies.iter().enumerate() {
        let mut worst_radial = 0.0f64;
        for i in 0..300 {
            let z = 1.0 - 2.0 * (i as f64 + 0.5) / 300.0;
            if z.abs() > 0.8 {
                continue; // the tips: curvature radii of a few mm
            }
            let t = i as f64 * 2.399_963;
            let s = (1.0 - z * z).sqrt();
            let p = deformed(&Vector3::new(z, s * t.cos(), s * t.sin()), sh);
            let h = 1e-7;
            let g = Vector3::new(
                scaled(&(p + Vector3::x() * h), sh) - scaled(&(p - Vector3::x() * h), sh),
                scaled(&(p + Vector3::y() * h), sh) - scaled(&(p - Vector3::y() * h), sh),
                scaled(&(p + Vector3::z() * h), sh) - scaled(&(p - Vector3::z() * h), sh),
            )
            .normalize();
            for off in [0.001, -0.001] {
                let q = p + g * off;
                let (d, _, _) = model::distance(&[q.x, q.y, q.z], sh).expect("d");
                let tol = if b == 0 { 0.05 } else { 0.1 };
                assert!(
                    (d / off - 1.0).abs() < tol,
                    "body {b} at {z}: {d} for {off}"
                );
                let (e, _, _) = model::residual(&[q.x, q.y, q.z], sh).expect("r");
                worst_radial = worst_radial.max(e / off);
            }
        }
        assert!(worst_radial > 1.8, "body {b}: {worst_radial}");
    }
}

#[test]
fn model_gradient_matches_central_differences() {
    let shapes = [
        Shape {
            a: [0.09, 0.025, 0.027],
            t: 0.6,
            k: [0.3, -0.15],
        },
        Shape {
            a: [0.04, 0.045, 0.043],
            t: 0.0,
            k: [0.0, 0.0],
        },
        Shape {
            a: [0.07, 0.03, 0.03],
            t: -0.4,
            k: [0.0, 0.45],
        },
    ];
    let pts = [
        [0.05, 0.01, -0.02],
        [-0.08, 0.02, 0.015],
        [0.001, -0.03, 0.002],
        [0.02, 0.0, 0.0],
        [-0.03, -0.05, 0.04],
    ];
    for sh in &shapes {
        for u in &pts {
            let mut g = [0.0; 9];
            let (e, s) = model::residual_grad(u, sh, &mut g).expect("a gradient");
            let (e2, _, s2) = model::residual(u, sh).expect("a residual");
            assert!((e - e2).abs() < 1e-15 && (s - s2).abs() < 1e-15);
            let val = |x: &[f64; 9]| {
                let sh2 = Shape {
                    a: [x[3].exp(), x[4].exp(), x[5].exp()],
                    t: x[6],
                    k: [x[7], x[8]],
                };
                model::residual(&[x[0], x[1], x[2]], &sh2).expect("r").0
            };
            let x0 = [
                u[0],
                u[1],
                u[2],
                sh.a[0].ln(),
                sh.a[1].ln(),
                sh.a[2].ln(),
                sh.t,
                sh.k[0],
                sh.k[1],
            ];
            for j in 0..9 {
                let h = if j < 3 { 1e-7 } else { 1e-6 };
                let (mut xp, mut xm) = (x0, x0);
                xp[j] += h;
                xm[j] -= h;
                let fd = (val(&xp) - val(&xm)) / (2.0 * h);
                assert!(
                    (fd - g[j]).abs() < 1e-6 * (1.0 + fd.abs()),
                    "d{j}: {fd} vs {} at {u:?} {sh:?}",
                    g[j]
                );
            }
        }
    }
}

#[test]
fn size_of_the_deformed_body() {
    let sh = Shape {
        a: [0.1, 0.03, 0.03],
        t: 0.6,
        k: [0.4, 0.0],
    };
    // width: the widest section, by brute force over the sections
    let (g, zeta) = model::widest(sh.t);
    let brute = (0..=10000)
        .map(|i| {
            let z = -1.0 + i as f64 / 5000.0;
            (1.0f64 - z * z).sqrt() * (1.0 + sh.t * z)
        })
        .fold(0.0f64, f64::max);
    assert!((g - brute).abs() < 1e-6 && zeta > 0.0);
    // arc length of x = k z^2 / (2 a0) by the trapezoid rule
    let nseg = 20000;
    let mut len = 0.0;
    for i in 0..nseg {
        let za = -sh.a[0] + 2.0 * sh.a[0] * i as f64 / nseg as f64;
        let zb = za + 2.0 * sh.a[0] / nseg as f64;
        let xa = sh.k[0] * za * za / (2.0 * sh.a[0]);
        let xb = sh.k[0] * zb * zb / (2.0 * sh.a[0]);
        len += ((zb - za).powi(2) + (xb - xa).powi(2)).sqrt();
    }
    assert!((model::arc_length(sh.a[0], 0.4) - len).abs() < 1e-7);
    // volume: the sections' areas integrated
    let mut vol = 0.0;
    for i in 0..nseg {
        let z = -1.0 + (i as f64 + 0.5) * 2.0 / nseg as f64;
        let f = 1.0 + sh.t * z;
        vol += std::f64::consts::PI * sh.a[1] * sh.a[2] * f * f * (1.0 - z * z) * 2.0 * sh.a[0]
            / nseg as f64;
    }
    assert!((model::volume(&sh.a, sh.t) - vol).abs() < 1e-6 * vol);
    // extent: no surface point lies farther
    let ext = model::extent(&sh);
    let mut far = 0.0f64;
    for i in 0..4000 {
        let z = 1.0 - 2.0 * (i as f64 + 0.5) / 4000.0;
        let t = i as f64 * 2.399_963;
        let s = (1.0 - z * z).sqrt();
        far = far.max(deformed(&Vector3::new(z, s * t.cos(), s * t.sin()), &sh).norm());
    }
    assert!(far <= ext && far > 0.98 * ext, "{far} {ext}");
}

#[test]
fn recovers_a_whole_bent_tapered_fruit_exactly() {
    // a pointed pepper: 18 cm long, 5 cm wide at the centre, tapered and curved
    let sh = Shape {
        a: [0.09, 0.025, 0.025],
        t: 0.7,
        k: [0.35, 0.1],
    };
    let (c, main) = ([0.3, -0.7, 1.4], norm([0.2, -0.4, 1.0]));
    let pts = body_points(c, &sh, main, 2500, 0.0, None);
    let exact = EllipsoidParams {
        prior_weight: 0.0,
        taper_weight: 0.0,
        bend_weight: 0.0,
        symmetry_weight: 0.0,
        iterations: 80,
        ..EllipsoidParams::default()
    };
    let f = fit_ellipsoid(&pts, &exact);
    assert!(f.ok, "{f:?}");
    assert!(dist3(f.center, c) < 1e-5, "{f:?}");
    for k in 0..3 {
        assert!((f.axes[k] - sh.a[k]).abs() < 1e-5, "{f:?}");
    }
    assert!((f.taper - sh.t).abs() < 1e-4, "{f:?}");
    // the main axis points to the wider end (t > 0 as generated: +main)
    let ax = f.rotation[0];
    assert!(
        ax[0] * main[0] + ax[1] * main[1] + ax[2] * main[2] > 0.9999,
        "{f:?}"
    );
    let bw = bend_world(&sh, main);
    let fb = f.bend_vector();
    assert!(dist3(fb, bw) < 1e-4, "{fb:?} {bw:?}");
    assert!(f.rms < 1e-5 && f.inlier_fraction == 1.0);
    // with the default priors the fit stays close
    let f = fit_ellipsoid(&pts, &EllipsoidParams::default());
    assert!(f.ok && dist3(f.center, c) < 2.5e-3, "{f:?}");
    assert!(
        (f.taper - sh.t).abs() < 0.1 && dist3(f.bend_vector(), bw) < 0.05,
        "{f:?}"
    );
}

/// Centre error, relative length and width errors and axis angle of a fit of `sh`.
fn errors(f: &EllipsoidFit, c: Point, sh: &Shape, main: [f64; 3]) -> (f64, f64, f64, f64) {
    let (len, wid) = f.length_width();
    let truth = EllipsoidFit {
        center: c,
        axes: sh.a,
        rotation: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        taper: sh.t,
        bend: sh.k,
        rms: 0.0,
        inlier_fraction: 1.0,
        n: 0,
        ok: true,
    };
    let (tl, tw) = truth.length_width();
    (
        dist3(f.center, c),
        (len / tl - 1.0).abs(),
        (wid / tw - 1.0).abs(),
        angle(f.rotation[0], main),
    )
}

#[test]
fn half_of_a_tilted_curved_pointed_fruit_noisy_with_outliers() {
    // pointed 20 x 5.4 cm, tapered to a narrow blossom end, bent 20 deg at the ends, hanging
    // 35 deg off the view plane, seen from one side (-z), 1 mm noise, 8 % outliers
    let sh = Shape {
        a: [0.1, 0.027, 0.027],
        t: 0.75,
        k: [0.36, 0.0],
    };
    for (case, main) in [norm([0.3, 1.0, 0.7]), norm([1.0, 0.2, -0.6])]
        .into_iter()
        .enumerate()
    {
        let c = [0.1, 0.2, 0.9];
        let mut pts = body_points(c, &sh, main, 5000, 0.001, Some([0.0, 0.0, 1.0]));
        let m = pts.len();
        assert!(m > 1500 && m < 3500, "{m}");
        for i in 0..m / 12 {
            let t = i as f64 / (m / 12) as f64;
            pts.push([
                c[0] + 0.08 * (t - 0.5),
                c[1] - 0.05 + 0.003 * (i % 7) as f64,
                c[2] - 0.06 + 0.04 * t,
            ]);
        }
        let f = fit_ellipsoid(&pts, &EllipsoidParams::default());
        assert!(f.ok, "{f:?}");
        let (ce, le, we, ang) = errors(&f, c, &sh, main);
        assert!(ce < 0.007, "case {case}: centre error {ce} {f:?}");
        assert!(le < 0.1 && we < 0.1, "case {case}: {le} {we} {f:?}");
        assert!(ang < 0.1, "case {case}: {ang}");
        // (the outliers and the taper prior pull a strong taper down: 0.75 -> 0.5-0.65)
        assert!((f.taper - sh.t).abs() < 0.3, "case {case}: {f:?}");
        let bw = bend_world(&sh, main);
        assert!(dist3(f.bend_vector(), bw) < 0.15, "case {case}: {f:?}");
        // the plain ellipsoid explains it worse
        let plain = EllipsoidParams {
            max_taper: 0.0,
            max_bend: 0.0,
            ..EllipsoidParams::default()
        };
        let g = fit_ellipsoid(&pts, &plain);
        assert!(g.ok && g.taper == 0.0 && g.bend == [0.0; 2]);
        assert!(g.rms > 1.3 * f.rms, "case {case}: {} vs {}", g.rms, f.rms);
    }
}

#[test]
fn the_subsampled_fit_of_a_conical_fruit() {
    // conical 13 x 7 cm, tau ~ 0.35 (t ~ 0.48), half seen, 1.5 mm noise, 300 of 2000 points
    let sh = Shape {
        a: [0.065, 0.032, 0.031],
        t: 0.48,
        k: [0.0, 0.12],
    };
    let (c, main) = ([2.0, 30.0, 1.2], norm([0.1, 0.3, 1.0]));
    let pts = body_points(c, &sh, main, 4000, 0.0015, Some([1.0, 0.0, 0.0]));
    let f = fit_ellipsoid(
        &pts,
        &EllipsoidParams {
            max_points: 300,
            iterations: 15,
            ..EllipsoidParams::default()
        },
    );
    assert!(f.ok && f.n <= 300, "{f:?}");
    let (ce, le, we, ang) = errors(&f, c, &sh, main);
    assert!(
        ce < 0.005 && le < 0.1 && we < 0.1 && ang < 0.1,
        "{ce} {le} {we} {ang} {f:?}"
    );
}

#[test]
fn round_and_plain_bodies_stay_undeformed() {
    // a sphere, an oblate bell and a prolate ellipsoid, whole and half: the priors keep the
    // deformations near 0 and the fit as good as without them
    let cases: [([f64; 3], [f64; 3]); 3] = [
        ([0.04, 0.04, 0.04], [0.0, 0.0, 1.0]),
        ([0.04, 0.047, 0.047], norm([1.0, 0.0, 0.2])),
        ([0.07, 0.035, 0.035], norm([0.3, 0.2, 1.0])),
    ];
    let plain = EllipsoidParams {
        max_taper: 0.0,
        max_bend: 0.0,
        ..EllipsoidParams::default()
    };
    for (a, main) in cases {
        for view in [None, Some([0.0, 1.0, 0.0])] {
            let pts = ellipsoid_points([0.5, 0.5, 0.5], a, main, 2000, 0.0005, view);
            let f = fit_ellipsoid(&pts, &EllipsoidParams::default());
            let g = fit_ellipsoid(&pts, &plain);
            assert!(f.ok && g.ok);
            assert!(
                f.taper < 0.1 && f.bend[0].hypot(f.bend[1]) < 0.1,
                "{a:?} {f:?}"
            );
            // (the size prior may trade a little residual for a shorter body: 1.15)
            assert!(f.rms <= g.rms * 1.15 + 1e-5, "{a:?} {view:?} {f:?} {g:?}");
            assert!(
                dist3(f.center, [0.5; 3]) < 0.003 + dist3(g.center, [0.5; 3]),
                "{a:?} {view:?} {f:?} {g:?}"
            );
        }
    }
}

#[test]
fn deformed_degenerate_input_does_not_panic() {
    let p = EllipsoidParams::default();
    // a straight thin line of points, two far clusters, a tiny cloud
    let line: Vec<Point> = (0..200)
        .map(|i| [i as f64 * 1e-3, 0.0, 1e-9 * i as f64])
        .collect();
    let f = fit_ellipsoid(&line, &p);
    assert!(!f.ok || (f.taper.is_finite() && f.extent().is_finite()));
    let two: Vec<Point> = (0..200)
        .map(|i| {
            let d = if i % 2 == 0 { 0.0 } else { 10.0 };
            [
                d + (i % 7) as f64 * 1e-3,
                (i % 5) as f64 * 1e-3,
                (i % 3) as f64 * 1e-3,
            ]
        })
        .collect();
    let f = fit_ellipsoid(&two, &p);
    assert!(!f.ok || f.rms.is_finite());
    let tiny: Vec<Point> = (0..50)
        .map(|i| {
            [
                (i % 5) as f64 * 1e-7,
                (i / 5) as f64 * 1e-7,
                (i % 3) as f64 * 1e-7,
            ]
        })
        .collect();
    let f = fit_ellipsoid(&tiny, &p);
    assert!(!f.ok || f.axes.iter().all(|a| a.is_finite()));
    // residuals of a failed fit are not a panic either
    let _ = BAD_ELLIPSOID.residual(&[0.0; 3]);
    let _ = BAD_ELLIPSOID.scaled(&[0.0; 3]);
}

/// The report body's settings in the refinement (refine/shape.rs `report_fit`).
fn mean_prior() -> EllipsoidParams {
    EllipsoidParams {
        prior_weight: 0.02,
        taper_weight: 0.001,
        size_prior: SizePrior::Mean,
        min_axis: 0.015,
        max_points: 300,
        iterations: 15,
        ..EllipsoidParams::default()
    }
}

#[test]
fn the_scale_prior_recovers_a_narrow_pointed_body_whole_and_from_one_side() {
    // a pointed pepper 20 x 4.4 cm at its centre, strongly tapered (t = 0.8: the blossom end
    // keeps a ninth of the width), slightly bent, tilted, far from the origin, 1 mm noise;
    // whole and the half a camera looking across its axis sees
    let sh = Shape {
        a: [0.1, 0.022, 0.022],
        t: 0.8,
        k: [0.15, 0.0],
    };
    let main = norm([0.2, 1.0, 0.3]);
    let c = [12.0, -4.0, 30.0];
    let mut widths = Vec::new();
    for view in [None, Some([0.0, 0.0, 1.0])] {
        // (the scale prior's fit: the report body of the refinement)
        let pts = body_points(c, &sh, main, 3000, 0.001, view);
        let f = fit_ellipsoid(&pts, &mean_prior());
        assert!(f.ok, "{f:?}");
        let (ce, le, we, ang) = errors(&f, c, &sh, main);
        assert!(
            ce < 0.004 && le < 0.05 && we < 0.05 && ang < 0.03,
            "{view:?}: centre {ce} length {le} width {we} angle {ang} {f:?}"
        );
        assert!((f.taper - sh.t).abs() < 0.15, "{view:?}: {f:?}");
        // the per-axis prior (the decisions' body) pulls the unseen depth toward 4 cm and
        // the taper toward 0 on the one-sided view
        let g = fit_ellipsoid(
            &pts,
            &EllipsoidParams {
                max_points: 300,
                iterations: 15,
                min_axis: 0.015,
                ..EllipsoidParams::default()
            },
        );
        assert!(g.ok, "{g:?}");
        let (gce, _, gwe, _) = errors(&g, c, &sh, main);
        widths.push((ce, we, gce, gwe));
    }
    let (ce, we, gce, gwe) = widths[1];
    assert!(gwe > 0.1 && gwe > 5.0 * we && gce > 3.0 * ce, "{widths:?}");
}

#[test]
fn the_scale_prior_keeps_round_and_plain_bodies_untapered() {
    // a sphere, an oblate bell and a prolate ellipsoid, whole and half seen: taper near 0
    let cases: [([f64; 3], [f64; 3]); 3] = [
        ([0.04, 0.04, 0.04], [0.0, 0.0, 1.0]),
        ([0.04, 0.047, 0.047], norm([1.0, 0.0, 0.2])),
        ([0.07, 0.035, 0.035], norm([0.3, 0.2, 1.0])),
    ];
    for (a, main) in cases {
        for view in [None, Some([0.0, 1.0, 0.0])] {
            let c = [0.5, 0.5, 2.0];
            let pts = ellipsoid_points(c, a, main, 2000, 0.001, view);
            let f = fit_ellipsoid(&pts, &mean_prior());
            assert!(f.ok && f.taper < 0.03, "{a:?} {view:?}: {f:?}");
            // (the oblate bell's half: its short axis taken for the main one, 7 mm off)
            assert!(dist3(f.center, c) < 0.008, "{a:?} {view:?}: {f:?}");
        }
    }
}

#[test]
fn observed_extent_is_the_fruit_span_along_the_axis() {
    // a body of main semi-axis 10 cm along y, bent toward z; the points reach 11 cm toward
    // +y (a tip beyond the body) and 8 cm toward -y
    let f = EllipsoidFit {
        center: [1.0, 2.0, 3.0],
        axes: [0.1, 0.03, 0.03],
        rotation: [[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]],
        taper: 0.5,
        bend: [0.2, 0.0],
        rms: 0.0,
        inlier_fraction: 1.0,
        n: 3,
        ok: true,
    };
    let pts = [[1.0, 2.11, 3.0], [1.01, 1.92, 3.02], [1.0, 2.0, 3.03]];
    let (len, c) = f.observed_extent(pts.iter(), 1.2, 0.5);
    assert!((len - 0.19).abs() < 1e-12, "{len}");
    // half way: 1.5 cm toward +y, on the bent axis (offset 0.2 z^2 / (2 a0) toward +z)
    let off = 0.2 * 0.015 * 0.015 / 0.2;
    assert!(dist3(c, [1.0, 2.015, 3.0 + off]) < 1e-12, "{c:?}");
    // clipped at the body's end (clip 1): the tip beyond it does not count
    let (len, c) = f.observed_extent(pts.iter(), 1.0, 0.5);
    assert!(
        (len - 0.18).abs() < 1e-12 && (c[1] - 2.01).abs() < 1e-12,
        "{len} {c:?}"
    );
    // an end the points do not reach (below 0.9 a0 here): the body's end
    let (len, c) = f.observed_extent(pts.iter(), 1.2, 0.9);
    assert!(
        (len - 0.21).abs() < 1e-12 && (c[1] - 2.005).abs() < 1e-12,
        "{len} {c:?}"
    );
    // no points: both ends hidden, the body itself
    let (len, c) = f.observed_extent([].iter(), 1.2, 0.5);
    assert!((len - 0.2).abs() < 1e-12 && dist3(c, f.center) == 0.0);
}

#[test]
fn batched_residuals_are_the_per_point_ones_bit_for_bit() {
    // tapered (beyond +-1 the taper factor clamps at a tip), bent, turned bodies; points
    // near and far, inside and out, one at the centre; every batch length up to three chunks
    let mut u = crate::test_rng::uniform(0x0e11_1a5e);
    let mut cases = 0;
    for trial in 0..80 {
        let rot = nalgebra::Rotation3::new(nalgebra::Vector3::new(u(), u(), u()) * 6.0);
        let m = rot.matrix();
        let f = EllipsoidFit {
            center: [u() - 0.5, u() - 0.5, 1.0 + u()],
            axes: [0.02 + 0.1 * u(), 0.015 + 0.05 * u(), 0.015 + 0.05 * u()],
            rotation: std::array::from_fn(|k| [m[(0, k)], m[(1, k)], m[(2, k)]]),
            taper: if trial % 4 == 0 {
                0.0
            } else {
                2.5 * (u() - 0.5)
            },
            bend: if trial % 3 == 0 {
                [0.0; 2]
            } else {
                [u() - 0.5, u() - 0.5]
            },
            rms: 0.0,
            inlier_fraction: 1.0,
            n: 10,
            ok: true,
        };
        let n = trial % 25;
        let mut pts: Vec<Point> = (0..n)
            .map(|_| {
                let s = [0.02, 0.1, 0.3][(u() * 3.0) as usize % 3];
                std::array::from_fn(|a| f.center[a] + s * (u() - 0.5))
            })
            .collect();
        if n > 3 && trial % 5 == 0 {
            pts[n / 2] = f.center; // no residual: the smallest semi-axis
        }
        let want: Vec<(u64, u64)> = pts
            .iter()
            .map(|p| {
                let (e, s) = f.residual(p);
                (e.to_bits(), s.to_bits())
            })
            .collect();
        for level in crate::isa::supported_levels() {
            let got: Vec<(u64, u64)> = f
                .residuals_at(level, pts.iter())
                .into_iter()
                .map(|(e, s)| (e.to_bits(), s.to_bits()))
                .collect();
            assert_eq!(got, want, "trial {trial}, {level:?}");
            cases += n;
        }
    }
    assert!(cases > 800);
}
