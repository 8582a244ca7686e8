"""Issue 6, concurrency: calls from several Python threads at once are correct (the GIL
is released while Rust computes, no shared mutable state)."""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

import fruitcluster as fc
from conftest import blob_cloud

N_THREADS = 8


def job(seed: int) -> dict[str, np.ndarray]:
    """A mix of every kernel on a cloud of its own (different sizes and options)."""
    xyz = blob_cloud(100 + seed, 3000 + 500 * seed, n_blobs=3 + seed % 4)
    if seed % 2:
        xyz = np.asfortranarray(xyz.astype(np.float32))
    ra = 0.02 if seed % 3 else (0.02, 0.03, 0.015)
    c = fc.subtractive_clustering(xyz, ra=ra, cutoff=1.0 + seed % 2)
    g = fc.voxel_downsample(xyz, 0.005)
    return {
        "knn": fc.knn_mean_distance(xyz, k=4 + seed),
        "mask": fc.remove_outliers(xyz, two_sided=bool(seed % 2)),
        "density": fc.density(xyz, ra=ra, cutoff=2.5),
        "exact": fc.density(xyz[:1500], ra=ra, cutoff=None),
        "idx": c.center_indices, "pot": c.potentials, "labels": c.labels,
        "voxel": g.xyz, "inverse": g.inverse,
    }


@pytest.mark.timeout(300)
def test_eight_threads_match_serial_results():
    serial = {s: job(s) for s in range(N_THREADS)}
    barrier = threading.Barrier(N_THREADS)

    def run(seed):
        barrier.wait()
        return [job(seed) for _ in range(2)]

    with ThreadPoolExecutor(N_THREADS) as ex:
        parallel = dict(zip(range(N_THREADS), ex.map(run, range(N_THREADS))))
    for s in range(N_THREADS):
        for rep in parallel[s]:
            for key, want in serial[s].items():
                np.testing.assert_array_equal(rep[key], want, err_msg=f"thread {s} {key}")


@pytest.mark.timeout(120)
def test_gil_is_released_during_long_calls():
    """While an exact density runs in a worker thread, the main thread keeps running
    Python code (if the GIL were held, it would be frozen for the whole call)."""
    xyz = blob_cloud(7, 20000, n_blobs=8)
    t0 = time.perf_counter()
    fc.density(xyz, cutoff=None)
    alone = time.perf_counter() - t0
    done = threading.Event()
    ticks = []

    def work():
        fc.density(xyz, cutoff=None)
        done.set()

    th = threading.Thread(target=work)
    start = time.perf_counter()
    th.start()
    while not done.is_set():
        ticks.append(time.perf_counter() - start)
        time.sleep(0.005)
    th.join()
    total = time.perf_counter() - start
    print(f"\nexact density N=20000: {alone:.3f} s alone, {total:.3f} s beside the main thread, "
          f"{len(ticks)} main-thread ticks")
    assert alone > 0.05, "call too short to tell"
    # the main thread must have woken up regularly, not just at the start and the end
    gaps = np.diff([0.0] + ticks + [total])
    assert gaps.max() < max(0.5 * total, 0.1), f"main thread was blocked for {gaps.max():.3f} s"
