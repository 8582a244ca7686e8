"""Issue 16, finding 6: a process forked after a kernel call (multiprocessing's 'fork', the
default start method on Linux before Python 3.14) hung forever in its first kernel call, since
rayon's pool threads do not survive a fork. The child now runs its kernels on a pool of its own.
"""

from __future__ import annotations

import sys

import pytest

from reliability_tools import python

CHILD = r"""
import multiprocessing as mp, numpy as np, fruitcluster as fc

def work(q):
    xyz = np.random.default_rng(1).random((100, 3)) * 0.1
    d = fc.knn_mean_distance(xyz, k=8)
    dens = fc.density(xyz, ra=0.05)
    gc = None
    try:
        ctx = mp.get_context("fork")            # a grandchild, forked after the child's calls
        q2 = ctx.Queue()
        p2 = ctx.Process(target=lambda: q2.put(float(fc.knn_mean_distance(xyz, k=4).sum())))
        p2.start(); gc = q2.get(timeout=60); p2.join(60)
    finally:
        q.put((d.tolist(), dens.tolist(), gc))

if __name__ == "__main__":
    xyz = np.random.default_rng(1).random((100, 3)) * 0.1
    parent = fc.knn_mean_distance(xyz, k=8)          # the parent's pool is up now
    parent_density = fc.density(xyz, ra=0.05)
    ctx = mp.get_context("fork")
    q = ctx.Queue()
    p = ctx.Process(target=work, args=(q,))
    p.start()
    d, dens, gc = q.get(timeout=60)
    p.join(60)
    assert p.exitcode == 0, p.exitcode
    assert d == parent.tolist(), "the child's k-NN differs from the parent's"
    assert dens == parent_density.tolist()
    assert gc == float(fc.knn_mean_distance(xyz, k=4).sum())
    assert float(fc.knn_mean_distance(xyz, k=8).sum()) == float(parent.sum())  # parent still fine
    print("OK")
"""


@pytest.mark.timeout(150)
@pytest.mark.skipif(sys.platform != "linux", reason="fork is the default start method on Linux")
def test_child_forked_after_a_kernel_call_works():
    r = python(CHILD, timeout=90)
    print(f"\nfork after a kernel call: {r.line()}")
    assert not r.killed, "the forked child hung in its first kernel call"
    assert r.status == 0 and r.out.strip() == "OK", r.err[-3000:]
