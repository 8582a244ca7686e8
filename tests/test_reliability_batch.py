"""Issue 16, finding 5: one poisoned scan lost the whole Dask batch. With ``errors="record"``, an
input that kills its worker process made ``run_batch`` raise ``KilledWorker`` after four worker
deaths, all good results lost, the message naming a task key. Now the scan is recorded as an
error naming it (after the scheduler's retries) and every other result is returned."""

from __future__ import annotations

import sys

import pytest

from reliability_tools import python

BATCH = r"""
import numpy as np
from conftest import blob_cloud
from reliability_tools import Poison
import fruitcluster as fc

if __name__ == "__main__":
    good = []
    for seed in range(5):
        xyz = blob_cloud(seed, 1500)
        rgb = np.tile(np.array([[220, 30, 30]], np.uint8), (len(xyz), 1))
        good.append((xyz, rgb))
    inputs = good[:2] + [(Poison(), good[0][1])] + good[2:]
    res = fc.batch(inputs, errors="record", cluster_kwargs={"n_workers": 2, "threads_per_worker": 1})
    errors = list(res.scans["error"])
    print("ERRORS", errors)
    assert errors[2], "the poisoned scan has no error"
    assert "array[2]" in errors[2] and "worker" in errors[2], errors[2]
    assert all(e == "" for i, e in enumerate(errors) if i != 2), errors
    ref = [len(fc.detect(x, c).centers) for x, c in good]
    got = [int(v) for i, v in enumerate(res.scans["n_detections"]) if i != 2]
    assert got == ref, (got, ref)
    print("OK")
"""


@pytest.mark.timeout(240)
@pytest.mark.skipif(sys.platform == "win32", reason="os._exit in a worker process")
def test_batch_survives_a_scan_that_kills_its_worker():
    pytest.importorskip("distributed")
    # one retry instead of Dask's three keeps the test short; the handling is the same
    r = python(BATCH, timeout=200, env={"DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES": "1"})
    print(f"\nbatch with a worker-killing scan: {r.line()}\n{r.out[-600:]}")
    assert not r.killed
    assert r.status == 0 and r.out.strip().endswith("OK"), r.err[-3000:]
