"""Issue 6, determinism: bit-identical results across RAYON_NUM_THREADS = 1 / 2 / 8 and
across repeated runs; float32 and float64 inputs give the same centres on well-separated data.

rayon's global pool is sized once per process, so each thread count runs in its own
interpreter; each prints a SHA-256 of the raw bytes of every result.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

import fruitcluster as fc
import reference as ref
from conftest import run_python

SCRIPT = r"""
import hashlib, json, sys
import numpy as np
import fruitcluster as fc
from conftest import blob_cloud

def h(*arrays):
    m = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        m.update(str(a.dtype).encode()); m.update(str(a.shape).encode()); m.update(a.tobytes())
    return m.hexdigest()[:16]

xyz = blob_cloud(42, 20000, n_blobs=12, clutter=0.05)
rng = np.random.default_rng(42)
rgb = np.zeros((len(xyz), 3), dtype=np.uint8)
rgb[:, 0] = rng.integers(120, 256, len(xyz)); rgb[:, 1] = rng.integers(0, 90, len(xyz))
small = xyz[:4000]
out = {}
for rep in range(int(sys.argv[1]) if len(sys.argv) > 1 else 2):
    r = {}
    r["knn"] = h(fc.knn_mean_distance(xyz, k=16))
    r["outliers2"] = h(fc.remove_outliers(xyz))
    r["outliers1"] = h(fc.remove_outliers(xyz, two_sided=False))
    r["density_c1"] = h(fc.density(xyz))
    r["density_c25_aniso"] = h(fc.density(xyz, ra=(0.02, 0.03, 0.015), cutoff=2.5))
    r["density_exact"] = h(fc.density(small, cutoff=None))
    c = fc.subtractive_clustering(xyz, t_min=0.15)
    r["clusters"] = h(c.centers, c.center_indices, c.potentials, c.labels)
    c = fc.subtractive_clustering(xyz.astype(np.float32), ra=(0.02, 0.025, 0.02), cutoff=2.5)
    r["clusters_f32"] = h(c.centers, c.center_indices, c.potentials, c.labels)
    g = fc.voxel_downsample(xyz, 0.004)
    r["voxel"] = h(g.xyz, g.inverse, g.counts)
    d = fc.detect(xyz, rgb)
    r["detect"] = h(d.centers, d.fruit_mask, d.inlier_mask, d.labels)
    out[rep] = r
print(json.dumps(out))
"""


def run(threads: int, reps: int = 2) -> dict:
    proc = run_python(SCRIPT.replace("sys.argv[1]", repr(str(reps))),
                      env={"RAYON_NUM_THREADS": str(threads)}, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


@pytest.mark.timeout(900)
def test_bit_identical_across_thread_counts_and_repeats():
    results = {t: run(t) for t in (1, 2, 8)}
    base = results[1]["0"]
    lines = []
    for t, reps in results.items():
        for rep, hashes in reps.items():
            lines.append(f"threads={t} run={rep}: " + " ".join(f"{k}={v}" for k, v in hashes.items()))
    print("\n" + "\n".join(lines))
    diffs = [(t, rep, k) for t, reps in results.items() for rep, hs in reps.items()
             for k, v in hs.items() if v != base[k]]
    assert not diffs, f"results differ from RAYON_NUM_THREADS=1 run 0: {diffs}"


def separated_blobs(n_blobs: int = 6, seed: int = 0) -> np.ndarray:
    """Blobs 10 cm apart, each with one unmistakable densest point: a core point with
    shells of points at 0.8-2.5 cm around it, so no decision is a near-tie."""
    rng = np.random.default_rng(seed)
    parts = []
    for b in range(n_blobs):
        c = np.array([0.05 + 0.1 * (b % 3), 0.05 + 0.1 * (b // 3), 0.1 + 0.01 * b])
        v = rng.normal(size=(60 + 7 * b, 3))
        v /= np.linalg.norm(v, axis=1, keepdims=True)
        parts.append(np.vstack([c, c + v * rng.uniform(0.008, 0.025, (len(v), 1))]))
    return np.concatenate(parts)


def test_float32_and_float64_give_the_same_centres_on_separated_data():
    v = separated_blobs().astype(np.float32)
    want = ref.subtractive_clustering(v, ra=0.02, t_min=0.25, r=0.04)
    margins = (want.min_argmax_gap, want.min_ratio_margin, want.min_r_margin)
    assert min(margins) > 1e-3, f"test data not well separated: {margins}"
    assert len(want.center_indices) == 6
    for cutoff in (1.0, 2.5, None):
        c32 = fc.subtractive_clustering(v, ra=0.02, t_min=0.25, r=0.04, cutoff=cutoff)
        c64 = fc.subtractive_clustering(v.astype(np.float64), ra=0.02, t_min=0.25, r=0.04, cutoff=cutoff)
        np.testing.assert_array_equal(c32.center_indices, c64.center_indices)
        np.testing.assert_array_equal(c32.centers, c64.centers)
        np.testing.assert_array_equal(c32.labels, c64.labels)
        np.testing.assert_allclose(c32.potentials, c64.potentials, rtol=1e-4)
        np.testing.assert_array_equal(c64.center_indices, want.center_indices)
