//! The one rule every path of the k-NN follows ([`canonical_mean`]), and the two fallbacks
//! for the points the grid gives up on: the k-d tree ([`tree_knn`]) and a scan of the whole
//! cloud ([`brute_knn`]).

use super::levels::slack;
use crate::spatial::{euclidean_sq, SortedCloud};
use kiddo::SquaredEuclidean;
use std::num::NonZero;

/// A candidate neighbour: its sorted position, squared distance and copies (weight).
pub(super) type Cand = (usize, f64, f64);

/// The k-NN mean of a point from `cands`, `need` copies wanted (k less the point's own other
/// copies), with the squared distance of the farthest neighbour used; `None` if the
/// candidates hold fewer copies. `cands` (reordered here) must hold every other point
/// within that distance.
///
/// The canonical rule every path follows, so that results are bit-identical whatever
/// answered a point: the neighbours are the points nearer than the `need`-th copy's
/// distance t, then copies at exactly t by ascending sorted position; their square roots
/// (times the copies taken) are summed in ascending sorted position. Neither the order in
/// which candidates were met nor how many equidistant ones a search kept can change a bit.
// (Out of line: the grid kernel takes it only for copies and ties, and its two sorts would
// otherwise be inlined into the kernel's hot loop.)
#[inline(never)]
pub(super) fn canonical_mean(cands: &mut [Cand], need: f64, k: usize) -> Option<(f64, f64)> {
    cands.sort_unstable_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
    let mut remaining = need;
    let mut taken = 0;
    let mut farthest = 0.0;
    for c in cands.iter_mut() {
        if remaining <= 0.0 {
            break;
        }
        c.2 = c.2.min(remaining);
        remaining -= c.2;
        farthest = c.1;
        taken += 1;
    }
    if remaining > 0.0 {
        return None;
    }
    let chosen = &mut cands[..taken];
    chosen.sort_unstable_by_key(|c| c.0);
    let sum = chosen.iter().fold(0.0, |sum, c| sum + c.2 * c.1.sqrt());
    Some((sum / k as f64, farthest))
}

/// The squared distance within which the first of `best` (ascending squared distance, with
/// their copies) hold `need` copies, and how many of them lie within it (ties included).
pub(super) fn enough_within(
    best: &[(f64, usize)],
    weight: &[f64],
    need: f64,
) -> Option<(f64, usize)> {
    let mut copies = 0.0;
    for (i, &(d2, j)) in best.iter().enumerate() {
        copies += weight[j];
        if copies >= need {
            let end = i + 1 + best[i + 1..].iter().take_while(|b| b.0 == d2).count();
            return Some((d2, end));
        }
    }
    None
}

/// Copies of other points wanted: k less the point's own other copies (at distance 0).
#[inline]
pub(super) fn wanted(weight: f64, k: usize) -> f64 {
    k as f64 - (weight - 1.0)
}

/// The k-NN mean of sorted position `p` from the tree (exact; for what the grid gives up).
pub(super) fn tree_knn(cloud: &SortedCloud, p: usize, k: usize) -> f64 {
    let remaining = wanted(cloud.weights()[p], k);
    if remaining <= 0.0 {
        return 0.0;
    }
    // k + 1 distinct points, the query included, always hold enough copies.
    let want = NonZero::new((k + 1).min(cloud.len())).unwrap_or(NonZero::<usize>::MIN);
    let (query, q) = (&cloud.scaled()[p], &cloud.points()[p]);
    let mut nn: Vec<(f64, usize)> = cloud
        .tree()
        .nearest_n::<SquaredEuclidean>(query, want)
        .into_iter()
        .filter(|nn| nn.item as usize != p)
        .map(|nn| {
            (
                euclidean_sq(q, &cloud.points()[nn.item as usize]),
                nn.item as usize,
            )
        })
        .collect();
    nn.sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    let Some((kth2, _)) = enough_within(&nn, cloud.weights(), remaining) else {
        return 0.0;
    };
    // Every point as near as the farthest needed one (the tree's k + 1 may have left out
    // some at exactly that distance); the radius widened far above the rounding of tree
    // coordinates against the caller's and of the tree's distance formula, then cut by
    // the kernel's.
    let radius = kth2.sqrt() * (1.0 + 1e-9) + 2.0 * slack(cloud.morton());
    let mut cands: Vec<Cand> = cloud
        .within(query, radius)
        .filter(|&j| j != p)
        .map(|j| (j, euclidean_sq(q, &cloud.points()[j]), cloud.weights()[j]))
        .filter(|c| c.1 <= kth2)
        .collect();
    canonical_mean(&mut cands, remaining, k).map_or(0.0, |m| m.0)
}

/// The k-NN mean of sorted position `p` by streaming the whole cloud: for the few points the
/// grid gives up on, when that is cheaper than building the tree.
pub(super) fn brute_knn(cloud: &SortedCloud, p: usize, k: usize) -> f64 {
    let need = wanted(cloud.weights()[p], k);
    if need <= 0.0 {
        return 0.0;
    }
    // Every point holds at least one copy: the nearest `need` others suffice to find the
    // farthest needed distance (kept in ascending order; ties at it are collected below).
    let m = need as usize;
    let q = cloud.points()[p];
    let mut best: Vec<(f64, usize)> = Vec::with_capacity(m + 1);
    for (j, c) in cloud.points().iter().enumerate() {
        let d2 = euclidean_sq(&q, c);
        if j != p && (best.len() < m || best.last().is_some_and(|&(worst, _)| d2 < worst)) {
            let at = best.partition_point(|&(e, _)| e <= d2);
            best.insert(at, (d2, j));
            best.truncate(m);
        }
    }
    let Some((kth2, _)) = enough_within(&best, cloud.weights(), need) else {
        return 0.0;
    };
    // Every point as near as the farthest needed one (ties the list above left out).
    let mut cands: Vec<Cand> = (0..cloud.len())
        .filter(|&j| j != p)
        .map(|j| (j, euclidean_sq(&q, &cloud.points()[j]), cloud.weights()[j]))
        .filter(|c| c.1 <= kth2)
        .collect();
    canonical_mean(&mut cands, need, k).map_or(0.0, |m| m.0)
}
