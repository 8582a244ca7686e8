//! Starting states of the fit, from closed-form estimates (one or two passes over the
//! points each); the one with the lowest cost is where Levenberg-Marquardt begins.
//!
//! In the principal frame `(e0, e1, e2)` of the points (`e0` the longest spread, `e2` the
//! shortest: the view direction of a cap):
//! - **sphere**: the robust sphere fit's centre, every semi-axis its radius, no deformation
//!   (the ellipsoid's start before the deformations);
//! - **cap**: the height field `h = (p - mean) . e2` fitted by the quadric `c0 + c1 x0 + c2 x1
//!   + c3 x0^2 + c4 x1^2 + c5 x0 x1` (linear least squares): the cross-section's curvature
//!   `2 c4` gives the equatorial radius `1 / (2 |c4|)` and the side the centre lies on (a
//!   bent, long cap can make the sphere fit choose the wrong one), the main semi-axis is
//!   `sqrt(3 lambda0)` (a surface's spread along its axis), the curvature along the axis
//!   left after the ellipsoid's own gives the bend along `e2`;
//! - **whole**: the centre at the points' mean, semi-axes `sqrt(3 lambda_k)`, the bend from
//!   the sections' centres drifting as `x0^2`.
//!
//! Both estimate the taper from the width's trend along the axis: the regression of `x1^2`
//! on `x0 / a0` has slope over intercept about `6 t / 5` on a tapered ellipsoid.

use super::solve::{Problem, State};
use super::EllipsoidParams;
use crate::sphere::SphereFit;
use nalgebra::{Rotation3, SMatrix, SVector, Vector3};

/// One candidate: centre (centred coordinates), log semi-axes (main first), taper along
/// `e0`, bend as a world vector.
#[derive(Clone, Copy)]
struct Cand {
    c: Vector3<f64>,
    l: [f64; 3],
    t: f64,
    k: Vector3<f64>,
}

pub(super) struct Starts {
    e0: Vector3<f64>,
    /// The sphere's log radius: the semi-axes of a start whose main axis is not `e0`.
    l_sphere: f64,
    cands: Vec<Cand>,
}

/// The taper estimate: `5/6` of the slope over the intercept of `x1^2` against `x0 / a0`.
fn taper_of(x: &[[f64; 3]], a0: f64, max: f64) -> f64 {
    let n = x.len() as f64;
    let (mut sz, mut sy, mut szz, mut szy) = (0.0, 0.0, 0.0, 0.0);
    for v in x {
        let z = v[0] / a0;
        let y = v[1] * v[1];
        sz += z;
        sy += y;
        szz += z * z;
        szy += z * y;
    }
    let var = szz / n - (sz / n).powi(2);
    let icpt = sy / n;
    if !(var > 1e-12 && icpt > 0.0) {
        return 0.0;
    }
    let slope = (szy / n - sz / n * sy / n) / var;
    let t = 5.0 / 6.0 * slope / icpt;
    if t.is_finite() {
        t.clamp(-0.8 * max, 0.8 * max)
    } else {
        0.0
    }
}

impl Starts {
    /// `q`: points minus their `mean`; `e`, `lam`: principal directions and variances,
    /// largest first.
    pub fn new(
        q: &[Vector3<f64>],
        e: &[Vector3<f64>; 3],
        lam: [f64; 3],
        sphere: &SphereFit,
        mean: Vector3<f64>,
        prm: &EllipsoidParams,
    ) -> Starts {
        let clamp = |a: f64| a.clamp(prm.min_axis, prm.max_axis).max(1e-6);
        let r0 = clamp(sphere.radius);
        let mut cands = vec![Cand {
            c: Vector3::new(sphere.center[0], sphere.center[1], sphere.center[2]) - mean,
            l: [r0.ln(); 3],
            t: 0.0,
            k: Vector3::zeros(),
        }];
        let x: Vec<[f64; 3]> = q
            .iter()
            .map(|v| [v.dot(&e[0]), v.dot(&e[1]), v.dot(&e[2])])
            .collect();
        let a0 = clamp((3.0 * lam[0]).sqrt());
        let taper = if prm.max_taper > 0.0 {
            taper_of(&x, a0, prm.max_taper)
        } else {
            0.0
        };
        let bend_ok = |k: f64| {
            if prm.max_bend > 0.0 && k.is_finite() {
                k.clamp(-prm.max_bend, prm.max_bend)
            } else {
                0.0
            }
        };
        // cap: the height field's quadric
        let mut ata = SMatrix::<f64, 6, 6>::zeros();
        let mut atb = SVector::<f64, 6>::zeros();
        for v in &x {
            let row =
                SVector::<f64, 6>::from([1.0, v[0], v[1], v[0] * v[0], v[1] * v[1], v[0] * v[1]]);
            ata.syger(1.0, &row, &row, 1.0);
            atb += row * v[2];
        }
        ata.fill_upper_triangle_with_lower_triangle();
        for i in 0..6 {
            ata[(i, i)] *= 1.0 + 1e-9;
        }
        if let Some(cq) = ata.cholesky().map(|c| c.solve(&atb)) {
            let c4 = cq[4];
            if c4.abs() > 1e-9 && cq.iter().all(|v| v.is_finite()) {
                let s = c4.signum();
                let r1 = clamp(0.5 / c4.abs());
                let k2 = bend_ok(2.0 * a0 * cq[3] - s * r1 / a0);
                cands.push(Cand {
                    c: e[2] * (cq[0] + s * r1),
                    l: [a0.max(r1).ln(), r1.ln(), r1.ln()],
                    t: taper,
                    k: e[2] * k2,
                });
            }
        }
        // whole: centre at the mean, the sections' drift
        let n = x.len() as f64;
        let m2 = x.iter().map(|v| v[0] * v[0]).sum::<f64>() / n;
        let (mut s22, mut s1, mut s2) = (0.0, 0.0, 0.0);
        for v in &x {
            let d = v[0] * v[0] - m2;
            s22 += d * d;
            s1 += d * v[1];
            s2 += d * v[2];
        }
        let (k1, k2) = if s22 > 1e-30 {
            (bend_ok(2.0 * a0 * s1 / s22), bend_ok(2.0 * a0 * s2 / s22))
        } else {
            (0.0, 0.0)
        };
        let aeq = clamp((1.5 * (lam[1] + lam[2])).sqrt());
        cands.push(Cand {
            c: Vector3::zeros(),
            l: [a0.ln(), aeq.ln(), aeq.ln()],
            t: taper,
            k: e[1] * k1 + e[2] * k2,
        });
        Starts {
            e0: e[0],
            l_sphere: r0.ln(),
            cands,
        }
    }

    /// The candidate with the lowest cost in the orientation `rot`: with the main axis along
    /// `e0` as estimated, otherwise (an end-on start) with the sphere's semi-axes and no
    /// deformation.
    pub fn best(&self, prob: &Problem, rot: Rotation3<f64>) -> State {
        let m = rot.matrix();
        let (c0, c1, c2) = (
            m.column(0).into_owned(),
            m.column(1).into_owned(),
            m.column(2).into_owned(),
        );
        let along = c0.dot(&self.e0);
        let mut best: Option<(State, f64)> = None;
        for cd in &self.cands {
            let st = if along.abs() > 0.99 {
                State {
                    c: cd.c,
                    rot,
                    l: cd.l,
                    t: cd.t * along.signum(),
                    k: [cd.k.dot(&c1), cd.k.dot(&c2)],
                }
            } else {
                State {
                    c: cd.c,
                    rot,
                    l: [self.l_sphere; 3],
                    t: 0.0,
                    k: [0.0; 2],
                }
            };
            let cost = prob.cost(&st);
            if best.as_ref().is_none_or(|b| cost < b.1 || b.1.is_nan()) {
                best = Some((st, cost));
            }
        }
        best.map(|b| b.0).unwrap_or(State {
            c: Vector3::zeros(),
            rot,
            l: [self.l_sphere; 3],
            t: 0.0,
            k: [0.0; 2],
        })
    }
}
