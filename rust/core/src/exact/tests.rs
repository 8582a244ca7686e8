use super::*;
use crate::interrupt::never;
use crate::isa::supported_levels;
use crate::point::Point;

#[test]
fn every_kernel_agrees() {
    let pts: Vec<Point> = (0..517)
        .map(|i| {
            let f = i as f64;
            [
                (f * 0.731).sin() * 0.1,
                (f * 1.37).cos() * 0.1,
                (f * 0.291).sin() * 0.03,
            ]
        })
        .collect();
    let ra = [0.02, 0.03, 0.025];
    let cloud = SortedCloud::new(&pts, ra.map(|r| 1.0 / r)).unwrap();
    let base = density_exact_with(&cloud, ra, Isa::Baseline, Precision::Double, &never).unwrap();
    for level in supported_levels() {
        let got = density_exact_with(&cloud, ra, level, Precision::Double, &never).unwrap();
        for (g, b) in got.iter().zip(&base) {
            assert!((g - b).abs() <= 1e-13 * b);
        }
        let single = density_exact_with(&cloud, ra, level, Precision::Single, &never).unwrap();
        for (g, b) in single.iter().zip(&base) {
            assert!((g - b).abs() <= 2e-5 * b, "{level:?}: {g} vs {b}");
        }
    }
}

/// Eq. 5 by brute force (std's exp), in the caller's order.
fn brute(pts: &[Point], ra: [f64; 3]) -> Vec<f64> {
    pts.iter()
        .map(|p| {
            pts.iter()
                .map(|q| {
                    (-(0..3)
                        .map(|a| ((p[a] - q[a]) / (0.5 * ra[a])).powi(2))
                        .sum::<f64>())
                    .exp()
                })
                .sum()
        })
        .collect()
}

/// `n` points from a small generator: a few dense blobs spread along x over `length`
/// (so that some tile pairs are skipped when it is long), every seventh point repeated
/// (weights above 1).
fn cloud(n: usize, length: f64) -> Vec<Point> {
    let mut u = crate::test_rng::uniform(0x9e37_79b9_7f4a_7c15);
    let mut pts: Vec<Point> = Vec::with_capacity(n);
    while pts.len() < n {
        if pts.len() % 7 == 6 {
            let p = pts[pts.len() / 2];
            pts.push(p);
            continue;
        }
        let blob = (u() * 5.0).floor();
        pts.push([blob / 5.0 * length + 0.03 * u(), 0.05 * u(), 0.02 * u()]);
    }
    pts
}

#[test]
fn symmetric_sums_match_brute_force() {
    let ra = [0.02, 0.03, 0.025];
    // one point, less than / exactly / just over one tile, many near tiles, skipped tiles
    for (n, length) in [
        (1, 0.0),
        (50, 0.0),
        (64, 0.0),
        (65, 0.0),
        (700, 0.1),
        (1500, 2.0),
    ] {
        let pts = cloud(n, length);
        let want = brute(&pts, ra);
        let cloud = SortedCloud::new(&pts, ra.map(|r| 1.0 / r)).unwrap();
        for level in supported_levels() {
            let got = density_exact_with(&cloud, ra, level, Precision::Double, &never).unwrap();
            for (g, w) in got.iter().zip(&want) {
                assert!((g - w).abs() <= 1e-13 * w, "n={n} {level:?}: {g} vs {w}");
            }
            let single = density_exact_with(&cloud, ra, level, Precision::Single, &never).unwrap();
            for (g, w) in single.iter().zip(&want) {
                assert!((g - w).abs() <= 2e-5 * w, "n={n} {level:?} f32: {g} vs {w}");
            }
        }
    }
}

#[test]
fn same_bits_for_any_thread_count_and_rounds() {
    let pts = cloud(3000, 0.6);
    let ra = [0.02; 3];
    let cloud = SortedCloud::new(&pts, ra.map(|r| 1.0 / r)).unwrap();
    for precision in [Precision::Double, Precision::Single] {
        let bits = |threads: usize, round_pairs: u64| -> Vec<u64> {
            let d = crate::test_pool::with_threads(threads, || {
                sorted_sums(&cloud, ra, isa::detected(), precision, round_pairs, &never)
            })
            .unwrap();
            d.iter().map(|v| v.to_bits()).collect()
        };
        let reference = bits(1, ROUND_PAIRS);
        for (threads, round_pairs) in [(2, ROUND_PAIRS), (3, 1), (8, 7), (2, 100)] {
            assert!(
                bits(threads, round_pairs) == reference,
                "{precision:?}, {threads} threads, rounds of {round_pairs}"
            );
        }
    }
}

#[test]
fn bands_cover_the_rows_in_order() {
    for costs in [
        vec![(1, 0)],
        (0..300).map(|t| (300 - t as u64, 299)).collect::<Vec<_>>(),
    ] {
        let b = bands(&costs);
        assert_eq!(b.len(), CHUNKS);
        assert_eq!(b[0].rows.start, 0);
        assert_eq!(b[CHUNKS - 1].rows.end, costs.len());
        for k in 1..CHUNKS {
            assert_eq!(b[k].rows.start, b[k - 1].rows.end);
        }
        assert_eq!(
            b.iter().map(|b| b.total).sum::<u64>(),
            costs.iter().map(|c| c.0).sum::<u64>()
        );
    }
}

#[test]
fn interrupt_is_checked_between_rounds() {
    let pts = cloud(2000, 0.0);
    let cloud = SortedCloud::new(&pts, [50.0; 3]).unwrap();
    let calls = std::sync::atomic::AtomicUsize::new(0);
    let third = || calls.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1 == 3;
    let got = sorted_sums(
        &cloud,
        [0.02; 3],
        isa::detected(),
        Precision::Double,
        10,
        &third,
    );
    assert_eq!(got, Err(Error::Interrupted));
    assert_eq!(calls.load(std::sync::atomic::Ordering::Relaxed), 3);
}

#[test]
fn interrupt_stops() {
    let pts: Vec<Point> = (0..10_000).map(|i| [i as f64 * 1e-4, 0.0, 0.0]).collect();
    let cloud = SortedCloud::new(&pts, [50.0; 3]).unwrap();
    assert_eq!(
        density_exact(&cloud, [0.02; 3], Precision::Double, &|| true),
        Err(Error::Interrupted)
    );
}
