//! Stage 4: fragments (edges between touching fruits, flying pixels, patches split off by a
//! leaf) that lie mostly inside bigger plausible fruit bodies join them.

use super::shape::Fit;
use super::{Ctx, Group, Stop};
use crate::error::Result;
use crate::point::Point;
use std::collections::{BTreeMap, BTreeSet, HashMap};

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

/// The first group, in ascending (size, key) order, that lies mostly (>= absorb_fraction of
/// its points) at depth <= 1 + inlier_tol in bigger plausible bodies is split among the
/// deepest-holding of them (the nearest relative to their size); repeat until none is left.
/// A group's verdict depends only on the bodies that can reach its points, so it is cached
/// and re-tested only when a body near it changes.
pub(super) fn absorb_fragments(
    ctx: &Ctx,
    groups: &mut BTreeMap<usize, Group>,
    stop: &mut Stop,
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
        stop.tick()?;
        let Some(gb) = groups.get(&kb) else { continue };
        if size_b == 0 {
            continue;
        }
        let bb = &boxes[&kb];
        // bigger plausible bodies that can reach kb's points, in key order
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
        let bodies: Vec<Fit> = bigger.iter().map(|k| groups[k].fit).collect();
        let mut owner = vec![usize::MAX; gb.idx.len()];
        let mut covered = 0usize;
        for (o, &i) in owner.iter_mut().zip(&gb.idx) {
            let mut best = (f64::INFINITY, usize::MAX);
            for (s, f) in bodies.iter().enumerate() {
                let rel = ctx.depth(&ctx.p[i], f);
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
        // absorb: each covered point to its body; the cluster ids go with the first one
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
            ga.fit = ctx.fit(&ga.idx, Some(&ga.fit), ctx.fit_points);
            changed.push((ga.fit.center, ga.fit.radius, ctx.plausible(&ga.fit)));
            boxes.insert(ka, bbox(ctx.p, &ga.idx));
            pending.insert((ga.idx.len(), ka));
        }
        boxes.remove(&kb);
        // re-test the groups a changed body (before or after) can reach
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
