//! Stage 6: acceptance tests (size, shape, residual, share on the surface, flatness,
//! redness) and the per-fruit report, strongest first.

use super::{Ctx, Group, Refined};
use crate::point::Point;
use rayon::prelude::*;
use std::collections::BTreeMap;

/// RMS distance of the points `idx` to their least-squares plane.
fn plane_rms(p: &[Point], idx: &[usize]) -> f64 {
    let n = idx.len().max(1) as f64;
    let mut mean = [0.0; 3];
    for &i in idx {
        for a in 0..3 {
            mean[a] += p[i][a];
        }
    }
    let mean = mean.map(|s| s / n);
    let mut cov = nalgebra::Matrix3::<f64>::zeros();
    for &i in idx {
        let q = nalgebra::Vector3::new(p[i][0] - mean[0], p[i][1] - mean[1], p[i][2] - mean[2]);
        cov += q * q.transpose();
    }
    let low = (cov / n).symmetric_eigenvalues().min();
    low.max(0.0).sqrt()
}

/// The per-point colour the acceptance tests read: R - G (0..255 scale) and the red share
/// (R - G) / R, each of the M points, when given.
pub(super) struct Colour<'a> {
    pub(super) redness: Option<&'a [f64]>,
    pub(super) red_ratio: Option<&'a [f64]>,
}

/// Mean of `v` over the points `idx`.
fn mean_over(v: &[f64], idx: &[usize]) -> f64 {
    idx.iter().map(|&i| v[i]).sum::<f64>() / idx.len().max(1) as f64
}

/// One accepted fruit.
struct Det {
    key: usize,
    paper: Point,
    potential: f64,
    frac: f64,
    red: f64,
    /// The body reported.
    body: super::shape::Fit,
}

/// Keeps the groups that are fruit and reports them, strongest (highest potential) first.
/// `empty` is the result with no fruit.
pub(super) fn accept(
    ctx: &Ctx,
    groups: &BTreeMap<usize, Group>,
    centers: &[Point],
    potentials: &[f64],
    colour: Colour<'_>,
    empty: Refined,
) -> Refined {
    let prm = &ctx.prm;
    let redness = colour.redness;
    let final_groups: Vec<(usize, &Group)> = groups.iter().map(|(&k, g)| (k, g)).collect();
    let checked: Vec<Option<Det>> = final_groups
        .par_iter()
        .map(|&(key, g)| {
            let fit = &g.fit;
            if g.idx.len() < prm.min_points || !ctx.plausible(fit) {
                return None;
            }
            let frac = ctx.share_on_surface(&g.idx, fit);
            if frac < prm.accept_fraction || fit.rms > prm.accept_rms {
                return None;
            }
            if prm.flat_ratio > 0.0 && plane_rms(ctx.p, &g.idx) < prm.flat_ratio * fit.rms {
                return None; // a plane explains the points better than the body: not a fruit
            }
            let red = match redness {
                Some(r) => mean_over(r, &g.idx),
                None => f64::NAN,
            };
            if redness.is_some() && red < prm.min_redness {
                return None;
            }
            // the red share (R - G) / R: ripe red fruit 0.75-0.94 whether lit or shaded,
            // brownish / yellowish leaves passing the colour filter below 0.5
            if let Some(q) = colour.red_ratio {
                if prm.min_red_ratio > 0.0 && mean_over(q, &g.idx) < prm.min_red_ratio {
                    return None;
                }
            }
            let mut lead = g.ids[0];
            for &id in &g.ids {
                if potentials[id] > potentials[lead] {
                    lead = id;
                }
            }
            Some(Det {
                key,
                paper: centers[lead],
                potential: potentials[lead],
                frac,
                red,
                body: ctx.report_fit(&g.idx, fit),
            })
        })
        .collect();
    let mut dets: Vec<Det> = checked.into_iter().flatten().collect();
    // strongest first, like the clustering (stable: ties keep the key order)
    dets.sort_by(|a, b| b.potential.total_cmp(&a.potential));
    let mut out = empty;
    for (det, d) in dets.iter().enumerate() {
        let g = &groups[&d.key];
        for &id in &g.ids {
            out.group[id] = det as i64;
        }
        for &i in &g.idx {
            out.labels[i] = det as i64;
        }
        // the reported body and its extent along the fruit (shape.rs)
        let f = &d.body;
        let (length, centre) = ctx.observed(&g.idx, f);
        out.centers.push(centre);
        out.radii.push(f.radius);
        out.paper_centers.push(d.paper);
        out.potentials.push(d.potential);
        out.n_points.push(g.idx.len());
        out.rms.push(f.rms);
        out.inlier_fraction.push(d.frac);
        if let Some(r) = out.redness.as_mut() {
            r.push(d.red);
        }
        match &f.ell {
            None => {
                out.lengths.push(2.0 * f.radius);
                out.widths.push(2.0 * f.radius);
                out.axes.push([f64::NAN; 3]);
                out.semi_axes.push([f.radius; 3]);
                out.volumes
                    .push(4.0 / 3.0 * std::f64::consts::PI * f.radius.powi(3));
            }
            Some(e) => {
                let (_, wid) = e.length_width();
                out.lengths.push(length);
                out.widths.push(wid);
                out.axes.push(e.rotation[0]);
                out.semi_axes.push(e.axes);
                out.volumes.push(e.volume());
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::super::{refine, RefineParams};
    use crate::interrupt::never;
    use crate::point::Point;

    /// A 4 cm sphere sampled on a Fibonacci lattice (n points).
    fn ball(n: usize) -> Vec<Point> {
        let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
        (0..n)
            .map(|i| {
                let z = 1.0 - 2.0 * (i as f64 + 0.5) / n as f64;
                let s = (1.0 - z * z).sqrt();
                let t = golden * i as f64;
                [0.04 * s * t.cos(), 0.04 * s * t.sin(), 0.04 * z]
            })
            .collect()
    }

    #[test]
    fn the_red_share_decides_and_the_difference_is_not_needed() {
        let pts = ball(400);
        let prm = RefineParams {
            min_red_ratio: 0.6,
            ..RefineParams::default()
        };
        let run = |minus_green: f64, share: f64| {
            let d = vec![minus_green; pts.len()];
            let q = vec![share; pts.len()];
            refine(&pts, &[pts[7]], &[1.0], Some(&d), Some(&q), &prm, &never)
                .unwrap()
                .centers
                .len()
        };
        // a shaded ripe fruit (R 60, G 9): little R - G, a ripe share; a leaf: the reverse
        assert_eq!(run(51.0, 0.85), 1);
        assert_eq!(run(51.0, 0.45), 0);
        // without ratios, or with the test off, the share decides nothing
        let d = vec![51.0; pts.len()];
        let r = refine(&pts, &[pts[7]], &[1.0], Some(&d), None, &prm, &never).unwrap();
        assert_eq!(r.centers.len(), 1);
        let q = vec![0.1; pts.len()];
        let off = RefineParams::default();
        let r = refine(&pts, &[pts[7]], &[1.0], Some(&d), Some(&q), &off, &never);
        assert_eq!(r.unwrap().centers.len(), 1);
        // one ratio per point
        let short = vec![0.9; 3];
        assert!(refine(&pts, &[pts[7]], &[1.0], None, Some(&short), &prm, &never).is_err());
    }
}
