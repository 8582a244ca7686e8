//! Stages 2 and 5: greedy merging of touching segments that one fruit body explains (best
//! common fit first, a heap of candidates re-tested only around a merge), and merging of
//! bodies whose centres nearly coincide.

use super::shape::Fit;
use super::{dist, Ctx, Group, Stop};
use crate::error::Result;
use crate::point::Point;
use rayon::prelude::*;
use std::cmp::{Ordering, Reverse};
use std::collections::{BTreeMap, BTreeSet, BinaryHeap};

/// A merge candidate in the heap: smallest common-fit RMS first, then the NumPy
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

impl Ctx<'_> {
    /// Share of the points `idx` on the surface of `f`.
    pub(super) fn share_on_surface(&self, idx: &[usize], f: &Fit) -> f64 {
        let on = idx
            .iter()
            .filter(|&&i| self.on_surface(&self.p[i], f))
            .count();
        on as f64 / idx.len() as f64
    }

    /// The common body of groups a and b if they should merge: plausible, holding at least
    /// merge_fraction of each on its surface, its RMS not much worse than either part's own
    /// and at most merge_max_rms.
    fn try_merge(&self, a: &Group, b: &Group) -> Option<Fit> {
        let union: Vec<usize> = a.idx.iter().chain(&b.idx).copied().collect();
        let fit = self.fit(&union, None, self.merge_points);
        if !self.plausible(&fit) {
            return None;
        }
        if self
            .share_on_surface(&a.idx, &fit)
            .min(self.share_on_surface(&b.idx, &fit))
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

/// Stage 2: touching groups (keys, `touching`: pairs whose points come within
/// adjacency_distance) merge while one body explains both, best common fit first; after a merge only the new group's pairs are
/// re-tested (older candidates of the two groups go stale by version).
pub(super) fn merge_touching(
    ctx: &Ctx,
    touching: &BTreeSet<(usize, usize)>,
    n_c: usize,
    groups: &mut BTreeMap<usize, Group>,
    stop: &mut Stop,
) -> Result<()> {
    let mut adjacency: Vec<BTreeSet<usize>> = vec![BTreeSet::new(); n_c];
    for &(a, b) in touching {
        if a != b && groups.contains_key(&a) && groups.contains_key(&b) {
            adjacency[a].insert(b);
            adjacency[b].insert(a);
        }
    }
    let mut version = vec![0u64; n_c];
    let mut heap: BinaryHeap<Reverse<Candidate>> = BinaryHeap::new();
    let mut merge_fits: Vec<Fit> = Vec::new();
    // Tests the pairs (in order, in parallel) and pushes the mergeable ones (in order).
    let push_all = |pairs: Vec<(usize, usize)>,
                    groups: &BTreeMap<usize, Group>,
                    version: &[u64],
                    heap: &mut BinaryHeap<Reverse<Candidate>>,
                    merge_fits: &mut Vec<Fit>| {
        let found: Vec<Option<Fit>> = pairs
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
    push_all(initial, groups, &version, &mut heap, &mut merge_fits);
    while let Some(Reverse(c)) = heap.pop() {
        stop.tick()?;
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
        push_all(pairs, groups, &version, &mut heap, &mut merge_fits);
    }
    Ok(())
}

/// Stage 5: plausible bodies whose centres are closer than duplicate_distance times the
/// smaller one's size are one fruit (closest pair first, ties by index), until none is left.
pub(super) fn merge_duplicates(
    ctx: &Ctx,
    groups: &mut BTreeMap<usize, Group>,
    stop: &mut Stop,
) -> Result<()> {
    let dd = ctx.prm.duplicate_distance;
    loop {
        stop.tick()?;
        let valid: Vec<usize> = groups
            .iter()
            .filter(|(_, g)| ctx.plausible(&g.fit))
            .map(|(&k, _)| k)
            .collect();
        if valid.len() < 2 {
            break;
        }
        let cen: Vec<Point> = valid.iter().map(|k| groups[k].fit.center).collect();
        let rad: Vec<f64> = valid
            .iter()
            .map(|k| ctx.duplicate_radius(&groups[k].fit))
            .collect();
        // sweep along x: pairs closer than duplicate_distance * the smaller radius
        let reach = dd * rad.iter().cloned().fold(0.0, f64::max);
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
                if d <= dd * rad[lo].min(rad[hi])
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
        ga.fit = ctx.fit(&ga.idx, None, ctx.fit_points);
    }
    Ok(())
}
