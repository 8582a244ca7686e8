"""Issue 16, finding 1 (and the interrupt half of 7): Ctrl-C stops the work on every path.

Before: ``fruitcluster detect`` printed "interrupted" at once but exited only when detect had
finished (21 s later on a 1e7-point PLY): the work ran in a ThreadPoolExecutor thread, and only
the main thread sees signals. The Dask path likewise. Now SIGINT cancels (fruitcluster._cancel):
the kernels in every thread stop at their next check, the command exits 130 with one line and
no output file.

Each test starts work that runs far longer than the bound it waits after SIGINT, so a child that
is still running at the bound (killed by us) is a failure; the measured latency is printed.
"""

from __future__ import annotations

import sys
import threading
import time

import numpy as np
import pytest

import fruitcluster as fc
from reliability_tools import cli, python

pytestmark = pytest.mark.skipif(sys.platform == "win32", reason="SIGINT to a child is POSIX")

BOUND = 15.0  # seconds we wait after SIGINT; the uninterrupted work takes minutes


def _slow_scan(path, n=240_000):
    """Red points in a 0.3 m box: with --cutoff none the exact density is ~n^2/2 pairs."""
    from fruitcluster.io import write_ply

    rng = np.random.default_rng(0)
    write_ply(path, rng.random((n, 3)) * 0.3, np.tile(np.array([[230, 20, 20]], np.uint8), (n, 1)))
    return path


def _interrupted(r, what: str) -> None:
    print(f"\n{what}: SIGINT -> {r.line()}; stderr: {r.err.strip()[-300:]!r}")
    assert not r.killed, f"still running {BOUND} s after SIGINT"
    assert r.status == 130, f"exit {r.status}: {r.err[-2000:]}"
    assert "Traceback" not in r.err, r.err[-2000:]
    lines = [ln for ln in r.err.strip().splitlines() if ln.strip()]
    assert lines and "interrupted" in lines[-1], r.err


@pytest.mark.timeout(180)
@pytest.mark.parametrize("jobs", ["1", "2"])
def test_ctrl_c_stops_cli_detect_in_worker_threads(tmp_path, jobs):
    scan = _slow_scan(tmp_path / "slow.ply")
    inputs = [str(scan)] if jobs == "1" else [str(scan), str(_slow_scan(tmp_path / "b.ply"))]
    out = tmp_path / "out.csv"
    r = cli("detect", *inputs, "--cutoff", "none", "--voxel-size", "none", "--no-refine",
            "--jobs", jobs, "--out", str(out), signal_after=4.0, timeout=BOUND)
    _interrupted(r, f"detect --jobs {jobs}")
    assert not out.exists(), "an output file was written"
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")], "temporary file left"


BATCH = r"""
import numpy as np, fruitcluster as fc, sys
rng = np.random.default_rng(0)
xyz = rng.random((240_000, 3)) * 0.3
rgb = np.tile(np.array([[230, 20, 20]], np.uint8), (len(xyz), 1))
print("STARTED", flush=True)
try:
    fc.batch([(xyz, rgb), (xyz, rgb)], cutoff=None, voxel_size=None, refine=False,
             cluster_kwargs={CLUSTER})
except KeyboardInterrupt:
    print("interrupted", file=sys.stderr)
    sys.exit(130)
print("FINISHED")
"""


@pytest.mark.timeout(240)
@pytest.mark.parametrize("processes,group", [(False, False), (True, False), (True, True)],
                         ids=["threads", "processes", "processes-terminal"])
def test_ctrl_c_stops_a_dask_batch(processes, group):
    """Before: 5.1 s from SIGINT to exit on worker processes (the Nanny waited 4 s for the
    worker busy in a kernel, then killed it). Now the workers' kernels are cancelled too and
    the cluster closes at once. ``processes-terminal`` is Ctrl-C as a terminal sends it, to the
    whole process group: the worker processes leave it to the batch (no traceback of theirs)."""
    pytest.importorskip("distributed")
    cluster = f'{{"n_workers": 1, "threads_per_worker": 2, "processes": {processes}}}'
    r = python(BATCH.replace("{CLUSTER}", cluster), signal_after=6.0, wait_for="STARTED",
               group=group, timeout=BOUND + 10)
    kind = ("processes" if processes else "threads") + (", process group" if group else "")
    print(f"\nbatch ({kind}): SIGINT -> {r.line()}")
    assert not r.killed, f"still running {BOUND + 10} s after SIGINT"
    assert "FINISHED" not in r.out
    assert r.status == 130, r.err[-3000:]
    assert "Traceback" not in r.err, r.err[-3000:]


# ------------------------------------------------------------------------ the _cancel API


def test_cancel_stops_a_kernel_running_in_another_thread():
    from fruitcluster import _cancel

    xyz = np.random.default_rng(0).random((200_000, 3)) * 0.3
    caught: list = []

    def work() -> None:
        try:
            fc.density(xyz, cutoff=None)
            caught.append("finished")
        except KeyboardInterrupt as exc:
            caught.append(exc)

    t = threading.Thread(target=work)
    try:
        t.start()
        time.sleep(1.0)
        _cancel.cancel()
        t.join(BOUND)
        assert not t.is_alive(), "the kernel in the thread did not stop"
        assert caught and isinstance(caught[0], KeyboardInterrupt), caught
        with pytest.raises(KeyboardInterrupt):  # a kernel started while cancelled refuses
            fc.knn_mean_distance(xyz[:100])
        with pytest.raises(_cancel.Cancelled):
            _cancel.check()
    finally:
        _cancel.reset()
        t.join()
    assert not _cancel.cancelled()
    assert fc.knn_mean_distance(xyz[:100]).shape == (100,)  # works again after reset


def test_sigint_cancels_scope_restores_the_handler():
    import signal

    from fruitcluster import _cancel

    before = signal.getsignal(signal.SIGINT)
    with _cancel.sigint_cancels():
        assert signal.getsignal(signal.SIGINT) is not before
        with _cancel.sigint_cancels():
            pass
        assert not _cancel.cancelled()
    assert signal.getsignal(signal.SIGINT) is before
    assert not _cancel.cancelled()


def test_a_repeated_ctrl_c_does_not_break_off_the_cleanup():
    """A second SIGINT (pressed twice, or one reaching the process group and a forwarding
    parent) while the first one's cleanup runs only cancels again: the cleanup completes."""
    import os
    import signal

    from fruitcluster import _cancel

    cleaned = []
    with pytest.raises(KeyboardInterrupt):
        with _cancel.sigint_cancels():
            try:
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(1.0)  # the handler runs here, at the latest
            finally:
                os.kill(os.getpid(), signal.SIGINT)  # inside the cleanup
                time.sleep(0.2)
                assert _cancel.cancelled()
                cleaned.append(True)
    assert cleaned == [True]
    assert not _cancel.cancelled()
    # a new scope raises on its first Ctrl-C again
    with pytest.raises(KeyboardInterrupt):
        with _cancel.sigint_cancels():
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(1.0)


@pytest.mark.timeout(240)
@pytest.mark.parametrize("group", [False, True], ids=["main", "process-group"])
def test_ctrl_c_stops_a_tiled_run_on_worker_processes(tmp_path, group):
    """Before: 4.7 s from SIGINT to exit with ``--workers 1`` (the tile kernel ran on in its
    worker, whose Nanny waited 4 s). Now the tiled runner cancels the workers' kernels of the
    cluster it made, and the workers leave a terminal's Ctrl-C to it (no traceback)."""
    pytest.importorskip("distributed")
    # four of _slow_scan's cubes 1 m apart, a tile each: 40 s uninterrupted on a quiet machine
    # (one cube took 9.8 s with the cluster's start), far past the signal
    from fruitcluster.io import write_ply

    rng = np.random.default_rng(0)
    cubes = [rng.random((240_000, 3)) * 0.3 + [1.0 * i, 0.0, 0.0] for i in range(4)]
    xyz = np.concatenate(cubes)
    scan = tmp_path / "slow.ply"
    write_ply(scan, xyz, np.tile(np.array([[230, 20, 20]], np.uint8), (len(xyz), 1)))
    out = tmp_path / "out.csv"
    r = cli("detect", str(scan), "--max-memory", "512M", "--workers", "1", "--cutoff", "none",
            "--voxel-size", "none", "--no-refine", "--out", str(out), signal_after=7.0,
            group=group, timeout=BOUND + 10)
    _interrupted(r, "tiled detect --workers 1" + (", process group" if group else ""))
    assert not out.exists(), "an output file was written"
