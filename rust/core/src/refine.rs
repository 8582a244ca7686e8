//! Fruit-level refinement of subtractive-clustering centres: one detection per fruit.
//!
//! On voxel-down-sampled scans subtractive clustering puts several centres on one fruit and
//! some on scattered fruit-coloured points. This turns the centres into fruits (the user-facing
//! description, with every parameter, is `fruitcluster.refine.refine_detections`):
//! 1. segments: each point goes to its nearest centre (up to `assign_radius`);
//! 2. greedy merging, best common sphere first, of touching segments that one sphere explains;
//! 3. re-assignment of points to the sphere they fit best, and re-fitting;
//! 4. absorption of fragments lying mostly inside bigger spheres, smallest first;
//! 5. merging of spheres whose centres nearly coincide;
//! 6. acceptance tests (size, radius, residual, share on the sphere, flatness, redness).
//!
//! Every step follows the NumPy implementation it replaced (kept as the test reference,
//! tests/reference_refine.py) decision for decision, including orders and tie-breaks, but
//! works on neighbourhoods instead of rescanning everything: a grid for nearest-centre
//! queries, a heap for merges, and cached fragment tests invalidated only near a change.
//! Independent sphere fits run in parallel (rayon); the result does not depend on the
//! thread count.

use crate::check::{check_finite, check_positive};
use crate::error::{invalid, Error, Result};
use crate::interrupt::Interrupt;
use crate::point::Point;
use crate::sphere::{fit_sphere, SphereFit, SphereParams};
use rayon::prelude::*;
use std::cmp::{Ordering, Reverse};
use std::collections::{BTreeMap, BTreeSet, BinaryHeap, HashMap};
use std::hash::BuildHasherDefault;

use crate::grid::CellHasher;

type Cells<V> = HashMap<[i64; 3], V, BuildHasherDefault<CellHasher>>;

/// The parameters of [`refine`] (lengths in metres); see `refine_detections` in Python.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RefineParams {
    pub r_min: f64,
    pub r_max: f64,
    pub radius_prior: f64,
    pub prior_weight: f64,
    pub assign_radius: f64,
    pub inlier_tol: f64,
    pub merge_fraction: f64,
    pub accept_fraction: f64,
    pub min_points: usize,
    pub reassign: usize,
    pub adjacency_distance: f64,
    pub duplicate_distance: f64,
    pub merge_rms_ratio: f64,
    pub absorb_fraction: f64,
    pub accept_rms: f64,
    pub min_redness: f64,
    pub flat_ratio: f64,
    pub merge_max_rms: f64,
}

impl Default for RefineParams {
    fn default() -> Self {
        RefineParams {
            r_min: 0.015,
            r_max: 0.075,
            radius_prior: 0.04,
            prior_weight: 0.02,
            assign_radius: 0.06,
            inlier_tol: 0.25,
            merge_fraction: 0.8,
            accept_fraction: 0.6,
            min_points: 12,
            reassign: 2,
            adjacency_distance: 0.012,
            duplicate_distance: 0.5,
            merge_rms_ratio: 1.6,
            absorb_fraction: 0.6,
            accept_rms: 0.006,
            min_redness: 0.0,
            flat_ratio: 0.8,
            merge_max_rms: 0.0045,
        }
    }
}

/// One entry per detected fruit (K), strongest first, plus the mapping of clusters and points.
#[derive(Debug, Clone, PartialEq)]
pub struct Refined {
    /// (K) sphere centres, metres.
    pub centers: Vec<Point>,
    /// (K) fitted radii, metres.
    pub radii: Vec<f64>,
    /// (K) the highest-potential cluster centre of each merged group.
    pub paper_centers: Vec<Point>,
    /// (K) its potential.
    pub potentials: Vec<f64>,
    /// (K) points of each fruit.
    pub n_points: Vec<usize>,
    /// (K) sphere-fit residual RMS, metres.
    pub rms: Vec<f64>,
    /// (K) share of the fruit's points on its sphere.
    pub inlier_fraction: Vec<f64>,
    /// (C) the detection each input cluster went to, -1 for none.
    pub group: Vec<i64>,
    /// (M) the detection of each input point, -1 for none.
    pub labels: Vec<i64>,
    /// (K) mean R - G of each fruit's points, when redness was given.
    pub redness: Option<Vec<f64>>,
}

const FAILED: SphereFit = SphereFit {
    center: [f64::NAN; 3],
    radius: f64::NAN,
    rms: f64::INFINITY,
    inlier_fraction: 0.0,
    n: 0,
    ok: false,
};

/// A group of merged clusters: the cluster ids, its points and its sphere.
#[derive(Debug, Clone)]
struct Group {
    ids: Vec<usize>,
    idx: Vec<usize>,
    fit: SphereFit,
}

struct Ctx<'a> {
    p: &'a [Point],
    prm: RefineParams,
}

impl Ctx<'_> {
    /// The sphere fit of the points `idx` (in that order), FAILED unless ok.
    fn fit(&self, idx: &[usize], init: Option<&SphereFit>, max_points: usize) -> SphereFit {
        let pts: Vec<Point> = idx.iter().map(|&i| self.p[i]).collect();
        let params = SphereParams {
            radius_prior: self.prm.radius_prior,
            prior_weight: self.prm.prior_weight,
            tol: None,
            iterations: 12,
            huber: 0.003,
            init: init.filter(|f| f.ok).map(|f| (f.center, f.radius)),
            max_points,
        };
        let f = fit_sphere(&pts, &params);
        if f.ok {
            f
        } else {
            FAILED
        }
    }

    /// A fit with a radius in [r_min, r_max].
    fn plausible(&self, f: &SphereFit) -> bool {
        f.ok && self.prm.r_min <= f.radius && f.radius <= self.prm.r_max
    }

    /// Share of the points `idx` within inlier_tol * radius of the sphere.
    fn on_sphere(&self, idx: &[usize], f: &SphereFit) -> f64 {
        let tol = self.prm.inlier_tol * f.radius;
        let on = idx
            .iter()
            .filter(|&&i| (dist(&self.p[i], &f.center) - f.radius).abs() <= tol)
            .count();
        on as f64 / idx.len() as f64
    }

    /// The common sphere of groups a and b if they should merge, with its RMS.
    fn try_merge(&self, a: &Group, b: &Group) -> Option<SphereFit> {
        let union: Vec<usize> = a.idx.iter().chain(&b.idx).copied().collect();
        let fit = self.fit(&union, None, 400);
        if !self.plausible(&fit) {
            return None;
        }
        if self
            .on_sphere(&a.idx, &fit)
            .min(self.on_sphere(&b.idx, &fit))
            < self.prm.merge_fraction
        {
            return None;
        }
        let own = [a.fit, b.fit]
            .iter()
            .filter(|f| f.ok)
            .map(|f| f.rms)
            .fold(None, |m: Option<f64>, r| Some(m.map_or(r, |m| m.max(r))));
        if let Some(own) = own {
            if fit.rms > self.prm.merge_rms_ratio * own.max(0.0015) {
                return None;
            }
        }
        if fit.rms > self.prm.merge_max_rms {
            return None; // never merge into a group that would then be rejected
        }
        Some(fit)
    }
}

/// Euclidean distance, summed x, y, z in that order (as the NumPy reference does).
#[inline]
fn dist(a: &Point, b: &Point) -> f64 {
    let (dx, dy, dz) = (a[0] - b[0], a[1] - b[1], a[2] - b[2]);
    (dx * dx + dy * dy + dz * dz).sqrt()
}

fn cell_of(p: &Point, h: f64) -> [i64; 3] {
    [
        (p[0] / h).floor() as i64,
        (p[1] / h).floor() as i64,
        (p[2] / h).floor() as i64,
    ]
}

/// For each point, the site with the smallest `metric(point, site)` among the sites within
/// `reach` whose metric is at most `max_dist` (ties: the lowest site index); -1 for none.
fn nearest_site(
    points: &[Point],
    sites: &[Point],
    reach: f64,
    max_dist: f64,
    metric: impl Fn(&Point, usize) -> f64 + Sync,
) -> Vec<i64> {
    let mut cells: Cells<Vec<usize>> = Cells::default();
    for (s, c) in sites.iter().enumerate() {
        cells.entry(cell_of(c, reach)).or_default().push(s);
    }
    points
        .par_iter()
        .map(|q| {
            let c = cell_of(q, reach);
            let mut best: Option<(f64, usize)> = None;
            for dx in -1..=1 {
                for dy in -1..=1 {
                    for dz in -1..=1 {
                        let Some(list) = cells.get(&[c[0] + dx, c[1] + dy, c[2] + dz]) else {
                            continue;
                        };
                        for &s in list {
                            let d = metric(q, s);
                            if d <= max_dist
                                && best.is_none_or(|(bd, bs)| d < bd || (d == bd && s < bs))
                            {
                                best = Some((d, s));
                            }
                        }
                    }
                }
            }
            best.map_or(-1, |(_, s)| s as i64)
        })
        .collect()
}

/// Pairs (a, b), a < b, of labels >= 0 with points in the same or touching cells of size h.
fn adjacent_pairs(points: &[Point], labels: &[i64], h: f64) -> BTreeSet<(usize, usize)> {
    let mut cells: Cells<Vec<usize>> = Cells::default();
    for (p, &l) in points.iter().zip(labels) {
        if l >= 0 {
            cells.entry(cell_of(p, h)).or_default().push(l as usize);
        }
    }
    for v in cells.values_mut() {
        v.sort_unstable();
        v.dedup();
    }
    let mut pairs = BTreeSet::new();
    for (c, la) in &cells {
        for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    let Some(lb) = cells.get(&[c[0] + dx, c[1] + dy, c[2] + dz]) else {
                        continue;
                    };
                    for &a in la {
                        for &b in lb {
                            if a < b {
                                pairs.insert((a, b));
                            }
                        }
                    }
                }
            }
        }
    }
    pairs
}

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

/// Bounding box of the points `idx`.
fn bbox(p: &[Point], idx: &[usize]) -> ([f64; 3], [f64; 3]) {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for &i in idx {
        for a in 0..3 {
            lo[a] = lo[a].min(p[i][a]);
            hi[a] = hi[a].max(p[i][a]);
        }
    }
    (lo, hi)
}

/// Whether some point of the box can be within `reach` of `c` (with a hair of slack for
/// rounding: a false yes only costs a re-test).
fn reaches(c: &Point, reach: f64, (lo, hi): &([f64; 3], [f64; 3])) -> bool {
    let mut s = 0.0;
    for a in 0..3 {
        let g = (lo[a] - c[a]).max(c[a] - hi[a]).max(0.0);
        s += g * g;
    }
    s.sqrt() <= reach * (1.0 + 1e-9) + 1e-12
}

/// A merge candidate in the heap: smallest common-sphere RMS first, then the NumPy
/// reference's tuple order (a, b, versions, push count).
#[derive(Debug, Clone, Copy, PartialEq)]
struct Candidate {
    rms: f64,
    a: usize,
    b: usize,
    va: u64,
    vb: u64,
    pushed: usize,
}

impl Eq for Candidate {}
impl PartialOrd for Candidate {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}
impl Ord for Candidate {
    fn cmp(&self, o: &Self) -> Ordering {
        self.rms
            .total_cmp(&o.rms)
            .then(self.a.cmp(&o.a))
            .then(self.b.cmp(&o.b))
            .then(self.va.cmp(&o.va))
            .then(self.vb.cmp(&o.vb))
            .then(self.pushed.cmp(&o.pushed))
    }
}

/// Refines cluster `centers` (C) with `potentials` (C) over the points `xyz` (M) they came
/// from; `redness` (M), when given, is each point's R - G (0..255 scale). `interrupt` is
/// checked between steps and every few dozen merges or absorptions.
pub fn refine(
    xyz: &[Point],
    centers: &[Point],
    potentials: &[f64],
    redness: Option<&[f64]>,
    prm: &RefineParams,
    interrupt: Interrupt,
) -> Result<Refined> {
    check_finite(xyz, "xyz")?;
    check_finite(centers, "centers")?;
    if potentials.len() != centers.len() {
        return Err(invalid(
            "potentials",
            format!(
                "must have one value per centre ({}), got {}",
                centers.len(),
                potentials.len()
            ),
        ));
    }
    if let Some(r) = redness {
        if r.len() != xyz.len() {
            return Err(invalid(
                "rgb",
                format!(
                    "must have one row per point ({}), got {}",
                    xyz.len(),
                    r.len()
                ),
            ));
        }
    }
    for (name, v) in [
        ("r_min", prm.r_min),
        ("r_max", prm.r_max),
        ("assign_radius", prm.assign_radius),
        ("adjacency_distance", prm.adjacency_distance),
        ("radius_prior", prm.radius_prior),
    ] {
        check_positive(v, name)?;
    }
    for (name, v) in [
        ("inlier_tol", prm.inlier_tol),
        ("duplicate_distance", prm.duplicate_distance),
        ("prior_weight", prm.prior_weight),
    ] {
        if !(v.is_finite() && v >= 0.0) {
            return Err(invalid(name, format!("must be finite and >= 0, got {v}")));
        }
    }
    let (n_c, m) = (centers.len(), xyz.len());
    let empty = || Refined {
        centers: vec![],
        radii: vec![],
        paper_centers: vec![],
        potentials: vec![],
        n_points: vec![],
        rms: vec![],
        inlier_fraction: vec![],
        group: vec![-1; n_c],
        labels: vec![-1; m],
        redness: redness.map(|_| vec![]),
    };
    if n_c == 0 || m == 0 {
        return Ok(empty());
    }
    let ctx = Ctx { p: xyz, prm: *prm };

    // 1. segments
    let ar = prm.assign_radius;
    let seg = nearest_site(xyz, centers, ar, ar, |q, s| dist(q, &centers[s]));
    let mut members: Vec<Vec<usize>> = vec![Vec::new(); n_c];
    for (i, &s) in seg.iter().enumerate() {
        if s >= 0 {
            members[s as usize].push(i);
        }
    }
    let fits: Vec<SphereFit> = members
        .par_iter()
        .map(|idx| {
            if idx.is_empty() {
                FAILED
            } else {
                ctx.fit(idx, None, 0)
            }
        })
        .collect();
    let mut groups: BTreeMap<usize, Group> = BTreeMap::new();
    for (cid, (idx, fit)) in members.into_iter().zip(fits).enumerate() {
        if !idx.is_empty() {
            groups.insert(
                cid,
                Group {
                    ids: vec![cid],
                    idx,
                    fit,
                },
            );
        }
    }

    // 2. greedy merging of touching segments, best common sphere first
    let mut adjacency: Vec<BTreeSet<usize>> = vec![BTreeSet::new(); n_c];
    for (a, b) in adjacent_pairs(xyz, &seg, prm.adjacency_distance) {
        if groups.contains_key(&a) && groups.contains_key(&b) {
            adjacency[a].insert(b);
            adjacency[b].insert(a);
        }
    }
    let mut version = vec![0u64; n_c];
    let mut heap: BinaryHeap<Reverse<Candidate>> = BinaryHeap::new();
    let mut merge_fits: Vec<SphereFit> = Vec::new();
    // Tests the pairs (in order, in parallel) and pushes the mergeable ones (in order).
    let push_all = |pairs: Vec<(usize, usize)>,
                    groups: &BTreeMap<usize, Group>,
                    version: &[u64],
                    heap: &mut BinaryHeap<Reverse<Candidate>>,
                    merge_fits: &mut Vec<SphereFit>| {
        let found: Vec<Option<SphereFit>> = pairs
            .par_iter()
            .map(|&(a, b)| match (groups.get(&a), groups.get(&b)) {
                (Some(ga), Some(gb)) => ctx.try_merge(ga, gb),
                _ => None,
            })
            .collect();
        for ((a, b), f) in pairs.into_iter().zip(found) {
            if let Some(f) = f {
                let pushed = merge_fits.len();
                merge_fits.push(f);
                heap.push(Reverse(Candidate {
                    rms: f.rms,
                    a,
                    b,
                    va: version[a],
                    vb: version[b],
                    pushed,
                }));
            }
        }
    };
    let initial: Vec<(usize, usize)> = groups
        .keys()
        .flat_map(|&i| {
            adjacency[i]
                .iter()
                .filter(move |&&j| i < j)
                .map(move |&j| (i, j))
        })
        .collect();
    push_all(initial, &groups, &version, &mut heap, &mut merge_fits);
    let stop = |step: &mut usize| -> Result<()> {
        *step += 1;
        if step.is_multiple_of(64) && interrupt() {
            return Err(Error::Interrupted);
        }
        Ok(())
    };
    let mut step = 0;
    while let Some(Reverse(c)) = heap.pop() {
        stop(&mut step)?;
        let (i, j) = (c.a, c.b);
        if !groups.contains_key(&i)
            || !groups.contains_key(&j)
            || version[i] != c.va
            || version[j] != c.vb
        {
            continue; // stale: a group changed since the test
        }
        let Some(gj) = groups.remove(&j) else {
            continue;
        };
        let Some(gi) = groups.get_mut(&i) else {
            continue;
        };
        gi.ids.extend(gj.ids);
        gi.idx.extend(gj.idx);
        gi.fit = merge_fits[c.pushed];
        version[i] += 1;
        let from_j = std::mem::take(&mut adjacency[j]);
        let mut adj_i = std::mem::take(&mut adjacency[i]);
        adj_i.extend(from_j);
        adj_i.remove(&i);
        adj_i.remove(&j);
        for &nb in &adj_i {
            adjacency[nb].remove(&j);
            adjacency[nb].insert(i);
        }
        let pairs: Vec<(usize, usize)> = adj_i.iter().map(|&nb| (i.min(nb), i.max(nb))).collect();
        adjacency[i] = adj_i;
        push_all(pairs, &groups, &version, &mut heap, &mut merge_fits);
    }

    // 3. re-assignment: each point to the plausible sphere it fits best, then re-fitting
    let tol = prm.inlier_tol;
    for _ in 0..prm.reassign {
        if interrupt() {
            return Err(Error::Interrupted);
        }
        let keys: Vec<usize> = groups.keys().copied().collect();
        let good: Vec<usize> = (0..keys.len())
            .filter(|&g| ctx.plausible(&groups[&keys[g]].fit))
            .collect();
        if good.is_empty() {
            break;
        }
        let cen: Vec<Point> = good.iter().map(|&g| groups[&keys[g]].fit.center).collect();
        let rad: Vec<f64> = good.iter().map(|&g| groups[&keys[g]].fit.radius).collect();
        let near = nearest_site(
            xyz,
            &cen,
            (1.0 + tol) * prm.r_max,
            tol * prm.r_max,
            |q, s| (dist(q, &cen[s]) - rad[s]).abs(),
        );
        let mut own: Vec<Vec<usize>> = vec![Vec::new(); good.len()];
        for (i, &s) in near.iter().enumerate() {
            if s >= 0 {
                own[s as usize].push(i);
            }
        }
        let mut slot_of = vec![usize::MAX; keys.len()];
        for (s, &g) in good.iter().enumerate() {
            slot_of[g] = s;
        }
        let old: Vec<(usize, Group)> = std::mem::take(&mut groups).into_iter().collect();
        let updated: Vec<(usize, Group)> = old
            .into_par_iter()
            .enumerate()
            .map(|(gi, (k, g))| {
                let s = slot_of[gi];
                if s != usize::MAX && own[s].len() >= 4 {
                    let fit = ctx.fit(&own[s], None, 0);
                    return (
                        k,
                        Group {
                            ids: g.ids,
                            idx: own[s].clone(),
                            fit,
                        },
                    );
                }
                // not a valid sphere: keep its points that no sphere claimed
                let rest: Vec<usize> = g.idx.iter().copied().filter(|&i| near[i] < 0).collect();
                let fit = if rest.len() >= 4 {
                    ctx.fit(&rest, None, 0)
                } else {
                    FAILED
                };
                (
                    k,
                    Group {
                        ids: g.ids,
                        idx: rest,
                        fit,
                    },
                )
            })
            .collect();
        groups = updated
            .into_iter()
            .filter(|(_, g)| !g.idx.is_empty())
            .collect();
    }

    // 4. fragments: a smaller group lying mostly inside / on bigger plausible spheres joins
    //    them, smallest first (ties: lowest key), one absorption at a time
    absorb_fragments(&ctx, &mut groups, &mut || stop(&mut step))?;

    // 5. duplicates: plausible spheres whose centres nearly coincide are one fruit
    loop {
        stop(&mut step)?;
        let valid: Vec<usize> = groups
            .iter()
            .filter(|(_, g)| ctx.plausible(&g.fit))
            .map(|(&k, _)| k)
            .collect();
        if valid.len() < 2 {
            break;
        }
        let cen: Vec<Point> = valid.iter().map(|k| groups[k].fit.center).collect();
        let rad: Vec<f64> = valid.iter().map(|k| groups[k].fit.radius).collect();
        // sweep along x: pairs closer than duplicate_distance * the smaller radius
        let reach = prm.duplicate_distance * rad.iter().cloned().fold(0.0, f64::max);
        let mut by_x: Vec<usize> = (0..valid.len()).collect();
        by_x.sort_by(|&a, &b| cen[a][0].total_cmp(&cen[b][0]).then(a.cmp(&b)));
        let mut best: Option<(f64, usize, usize)> = None;
        for (s, &a) in by_x.iter().enumerate() {
            for &b in &by_x[s + 1..] {
                if cen[b][0] - cen[a][0] > reach {
                    break;
                }
                let (lo, hi) = (a.min(b), a.max(b));
                let d = dist(&cen[lo], &cen[hi]);
                if d <= prm.duplicate_distance * rad[lo].min(rad[hi])
                    && best.is_none_or(|(bd, ba, bb)| {
                        (d, lo, hi).partial_cmp(&(bd, ba, bb)) == Some(Ordering::Less)
                    })
                {
                    best = Some((d, lo, hi));
                }
            }
        }
        let Some((_, a, b)) = best else { break };
        let (ka, kb) = (valid[a], valid[b]);
        let Some(gb) = groups.remove(&kb) else { break };
        let Some(ga) = groups.get_mut(&ka) else { break };
        ga.ids.extend(gb.ids);
        ga.idx.extend(gb.idx);
        ga.fit = ctx.fit(&ga.idx, None, 0);
    }

    // 6. acceptance
    struct Det {
        center: Point,
        radius: f64,
        paper: Point,
        potential: f64,
        n: usize,
        rms: f64,
        frac: f64,
        red: f64,
        key: usize,
    }
    let final_groups: Vec<(usize, &Group)> = groups.iter().map(|(&k, g)| (k, g)).collect();
    let checked: Vec<Option<Det>> = final_groups
        .par_iter()
        .map(|&(key, g)| {
            let fit = &g.fit;
            if g.idx.len() < prm.min_points || !ctx.plausible(fit) {
                return None;
            }
            let frac = ctx.on_sphere(&g.idx, fit);
            if frac < prm.accept_fraction || fit.rms > prm.accept_rms {
                return None;
            }
            if prm.flat_ratio > 0.0 && plane_rms(xyz, &g.idx) < prm.flat_ratio * fit.rms {
                return None; // a plane explains the points better than the sphere: not a fruit
            }
            let red = match redness {
                Some(r) => g.idx.iter().map(|&i| r[i]).sum::<f64>() / g.idx.len() as f64,
                None => f64::NAN,
            };
            if redness.is_some() && red < prm.min_redness {
                return None;
            }
            let mut lead = g.ids[0];
            for &id in &g.ids {
                if potentials[id] > potentials[lead] {
                    lead = id;
                }
            }
            Some(Det {
                center: fit.center,
                radius: fit.radius,
                paper: centers[lead],
                potential: potentials[lead],
                n: g.idx.len(),
                rms: fit.rms,
                frac,
                red,
                key,
            })
        })
        .collect();
    let mut dets: Vec<Det> = checked.into_iter().flatten().collect();
    if dets.is_empty() {
        return Ok(empty());
    }
    // strongest first, like the clustering (stable: ties keep the key order)
    dets.sort_by(|a, b| b.potential.total_cmp(&a.potential));
    let mut out = empty();
    for (det, d) in dets.iter().enumerate() {
        let g = &groups[&d.key];
        for &id in &g.ids {
            out.group[id] = det as i64;
        }
        for &i in &g.idx {
            out.labels[i] = det as i64;
        }
        out.centers.push(d.center);
        out.radii.push(d.radius);
        out.paper_centers.push(d.paper);
        out.potentials.push(d.potential);
        out.n_points.push(d.n);
        out.rms.push(d.rms);
        out.inlier_fraction.push(d.frac);
        if let Some(r) = out.redness.as_mut() {
            r.push(d.red);
        }
    }
    Ok(out)
}

/// Step 4. The first group, in ascending (size, key) order, that lies mostly
/// (>= absorb_fraction of its points) within (1 + inlier_tol) radii of bigger plausible
/// spheres is split among the nearest of them (relative to their radii); repeat until none
/// is left. A group's verdict depends only on the spheres that can reach its points, so it
/// is cached and re-tested only when a sphere near it changes.
fn absorb_fragments(
    ctx: &Ctx,
    groups: &mut BTreeMap<usize, Group>,
    stop: &mut dyn FnMut() -> Result<()>,
) -> Result<()> {
    let prm = &ctx.prm;
    let reach_factor = 1.0 + prm.inlier_tol;
    let mut boxes: HashMap<usize, ([f64; 3], [f64; 3])> = groups
        .iter()
        .map(|(&k, g)| (k, bbox(ctx.p, &g.idx)))
        .collect();
    // Groups whose verdict is unknown; all others are known not to be fragments.
    let mut pending: BTreeSet<(usize, usize)> =
        groups.iter().map(|(&k, g)| (g.idx.len(), k)).collect();
    while let Some((size_b, kb)) = pending.pop_first() {
        stop()?;
        let Some(gb) = groups.get(&kb) else { continue };
        if size_b == 0 {
            continue;
        }
        let bb = &boxes[&kb];
        // bigger plausible spheres that can reach kb's points, in key order
        let bigger: Vec<usize> = groups
            .iter()
            .filter(|(&k, g)| {
                k != kb
                    && g.idx.len() > size_b
                    && ctx.plausible(&g.fit)
                    && reaches(&g.fit.center, reach_factor * g.fit.radius, bb)
            })
            .map(|(&k, _)| k)
            .collect();
        if bigger.is_empty() {
            continue;
        }
        let spheres: Vec<(Point, f64)> = bigger
            .iter()
            .map(|k| (groups[k].fit.center, groups[k].fit.radius))
            .collect();
        let mut owner = vec![usize::MAX; gb.idx.len()];
        let mut covered = 0usize;
        for (o, &i) in owner.iter_mut().zip(&gb.idx) {
            let mut best = (f64::INFINITY, usize::MAX);
            for (s, (c, r)) in spheres.iter().enumerate() {
                let rel = dist(&ctx.p[i], c) / r;
                if rel < best.0 {
                    best = (rel, s);
                }
            }
            if best.0 <= reach_factor {
                *o = best.1;
                covered += 1;
            }
        }
        if (covered as f64 / gb.idx.len() as f64) < prm.absorb_fraction {
            continue;
        }
        // absorb: each covered point to its sphere; the cluster ids go with the first one
        let Some(gb) = groups.remove(&kb) else {
            continue;
        };
        let first = owner.iter().copied().find(|&o| o != usize::MAX);
        let mut changed: Vec<(Point, f64, bool)> =
            vec![(gb.fit.center, gb.fit.radius, ctx.plausible(&gb.fit))];
        let mut absorbers: Vec<usize> =
            owner.iter().copied().filter(|&o| o != usize::MAX).collect();
        absorbers.sort_unstable();
        absorbers.dedup();
        let mut ids_b = Some(gb.ids);
        for o in absorbers {
            let ka = bigger[o];
            let take: Vec<usize> = gb
                .idx
                .iter()
                .zip(&owner)
                .filter(|(_, &w)| w == o)
                .map(|(&i, _)| i)
                .collect();
            let Some(ga) = groups.get_mut(&ka) else {
                continue;
            };
            pending.remove(&(ga.idx.len(), ka));
            changed.push((ga.fit.center, ga.fit.radius, ctx.plausible(&ga.fit)));
            if Some(o) == first {
                if let Some(ids) = ids_b.take() {
                    ga.ids.extend(ids);
                }
            }
            ga.idx.extend(take);
            ga.fit = ctx.fit(&ga.idx, Some(&ga.fit), 0);
            changed.push((ga.fit.center, ga.fit.radius, ctx.plausible(&ga.fit)));
            boxes.insert(ka, bbox(ctx.p, &ga.idx));
            pending.insert((ga.idx.len(), ka));
        }
        boxes.remove(&kb);
        // re-test the groups a changed sphere (before or after) can reach
        for (&k, g) in groups.iter() {
            let b = &boxes[&k];
            if changed
                .iter()
                .any(|(c, r, ok)| *ok && reaches(c, reach_factor * r, b))
            {
                pending.insert((g.idx.len(), k));
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::interrupt::never;

    /// Points on spheres (centre, radius), `n` per sphere, on a spiral.
    fn spheres(list: &[(Point, f64)], n: usize) -> Vec<Point> {
        let mut pts = Vec::new();
        for (c, r) in list {
            for i in 0..n {
                let z = 1.0 - 2.0 * (i as f64 + 0.5) / n as f64;
                let t = i as f64 * 2.399_963;
                let s = (1.0 - z * z).sqrt();
                pts.push([c[0] + r * s * t.cos(), c[1] + r * s * t.sin(), c[2] + r * z]);
            }
        }
        pts
    }

    #[test]
    fn several_centres_on_one_fruit_merge_into_one() {
        let pts = spheres(&[([0.0, 0.0, 0.0], 0.04), ([0.3, 0.0, 0.0], 0.03)], 800);
        // three centres on the first fruit, two on the second (points of the surfaces)
        let centres = vec![pts[10], pts[400], pts[790], pts[805], pts[1500]];
        let pot = vec![5.0, 4.0, 3.0, 2.0, 6.0];
        let r = refine(&pts, &centres, &pot, None, &RefineParams::default(), &never).unwrap();
        assert_eq!(r.centers.len(), 2);
        // strongest first: the second fruit holds potential 6
        assert!(
            (r.radii[0] - 0.03).abs() < 1e-3 && (r.radii[1] - 0.04).abs() < 1e-3,
            "{:?}",
            r.radii
        );
        assert_eq!(r.group, vec![1, 1, 1, 0, 0]);
        assert_eq!(r.paper_centers[1], pts[10]);
        assert!(r.labels.iter().all(|&l| l >= 0));
    }

    #[test]
    fn flat_patches_and_pale_fruit_are_rejected() {
        let flat: Vec<Point> = (0..900)
            .map(|i| [(i % 30) as f64 * 0.002, (i / 30) as f64 * 0.002, 0.0])
            .collect();
        let r = refine(
            &flat,
            &[flat[450]],
            &[1.0],
            None,
            &RefineParams::default(),
            &never,
        )
        .unwrap();
        assert!(r.centers.is_empty() && r.group == vec![-1]);
        let pts = spheres(&[([0.0, 0.0, 0.0], 0.04)], 500);
        let pale = vec![10.0; pts.len()];
        let prm = RefineParams {
            min_redness: 60.0,
            ..RefineParams::default()
        };
        assert!(refine(&pts, &[pts[3]], &[1.0], Some(&pale), &prm, &never)
            .unwrap()
            .centers
            .is_empty());
        let red = vec![90.0; pts.len()];
        let r = refine(&pts, &[pts[3]], &[1.0], Some(&red), &prm, &never).unwrap();
        assert_eq!(r.redness, Some(vec![90.0]));
    }

    #[test]
    fn empty_and_bad_inputs() {
        let r = refine(&[], &[], &[], None, &RefineParams::default(), &never).unwrap();
        assert!(r.centers.is_empty());
        assert!(refine(
            &[[0.0; 3]],
            &[[0.0; 3]],
            &[],
            None,
            &RefineParams::default(),
            &never
        )
        .is_err());
        assert!(refine(
            &[[f64::NAN; 3]],
            &[[0.0; 3]],
            &[1.0],
            None,
            &RefineParams::default(),
            &never
        )
        .is_err());
        let bad = RefineParams {
            r_max: -1.0,
            ..RefineParams::default()
        };
        assert!(refine(&[[0.0; 3]], &[[0.0; 3]], &[1.0], None, &bad, &never).is_err());
    }

    #[test]
    fn nearest_site_breaks_ties_by_index() {
        let sites = [[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 5.0, 0.0]];
        let got = nearest_site(
            &[[0.0; 3], [0.0, 4.5, 0.0], [9.0, 9.0, 9.0]],
            &sites,
            2.0,
            2.0,
            |q, s| dist(q, &sites[s]),
        );
        assert_eq!(got, vec![0, 2, -1]);
    }
}
