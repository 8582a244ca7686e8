"""Many scans at once (``fruitcluster.batch`` is :func:`run_batch`): it runs :func:`fruitcluster.detect` over a list of files or
arrays on Dask (needs the ``batch`` extra: ``dask[distributed]``).

A greenhouse survey is thousands of plant scans, each of them small: the natural unit of work is
one scan, so every input becomes one Dask task, and the tasks run on

* an embedded ``distributed.LocalCluster`` when ``scheduler`` is None (made for the call and shut
  down after it; ``cluster_kwargs`` are passed to it),
* the cluster at ``scheduler`` when it is an address such as ``"tcp://10.0.0.5:8786"``, or
* an existing ``distributed.Client``.

Files are read on the workers (only paths travel), so the inputs need to be visible to them.
The embedded cluster uses worker processes by default: call it from a script guarded by
``if __name__ == "__main__":``, or pass ``cluster_kwargs={"processes": False}`` for threads (the
Rust kernels release the GIL, so threads run in parallel too).

The result is a :class:`BatchResult`: one table of detections (a row per detected fruit over all
scans) and one table of scans (a row per input), each a ``dict`` of equal-length NumPy columns;
``to_pandas()`` turns them into DataFrames when pandas is installed.
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass, field
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np

from . import _cancel
from .params import DetectParams
from .scan import ScanError, scan_arrays, scan_file

__all__ = ["BatchResult", "run_batch", "DETECTION_COLUMNS", "SCAN_COLUMNS"]

Input = Union[str, "os.PathLike[str]", Tuple[Any, Any]]

DETECTION_COLUMNS = ("scan", "source", "x", "y", "z", "potential",
                     "refined_x", "refined_y", "refined_z", "radius")
"""Columns of :attr:`BatchResult.detections`: ``scan`` (int64, index of the input), ``source``
(str: the path, or ``array[i]``), the centre ``x, y, z`` (float64, metres), its ``potential``,
and ``refined_x/y/z`` and ``radius`` (metres; NaN when the detection gave no refinement)."""

SCAN_COLUMNS = ("scan", "source", "n_points", "n_fruit_points", "n_inliers", "n_detections",
                "seconds", "error")
"""Columns of :attr:`BatchResult.scans`: counts per stage (int64), wall time of ``detect`` in
seconds, and ``error`` (str, empty on success) when ``errors="record"``."""


@dataclass
class BatchResult:
    """Detections of a batch run.

    Attributes:
        detections: column name -> (D,) array, one row per detection, see DETECTION_COLUMNS.
        scans: column name -> (S,) array, one row per input in input order, see SCAN_COLUMNS.
        seconds: wall time of the whole run.
    """

    detections: Dict[str, np.ndarray]
    scans: Dict[str, np.ndarray]
    seconds: float = 0.0
    params: Dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.detections["scan"].shape[0])

    def to_pandas(self) -> Tuple[Any, Any]:
        """(detections DataFrame, scans DataFrame); needs pandas."""
        try:
            import pandas as pd
        except ImportError:
            raise ImportError("BatchResult.to_pandas needs pandas: pip install pandas") from None
        return pd.DataFrame(self.detections), pd.DataFrame(self.scans)


def _source(index: int, item: Input) -> str:
    return f"array[{index}]" if isinstance(item, tuple) else os.fspath(item)


def _empty_row(index: int, item: Input) -> Dict[str, Any]:
    return {"scan": index, "source": _source(index, item), "n_points": 0, "n_fruit_points": 0,
            "n_inliers": 0, "n_detections": 0, "seconds": 0.0, "error": "",
            "centers": np.zeros((0, 3)), "potentials": np.zeros(0),
            "refined": np.full((0, 3), np.nan), "radii": np.zeros(0)}


def _lost_scan(item: Input, index: int, exc: BaseException) -> str:
    """The one-line error of a scan whose task failed outside detect (its worker died)."""
    source = _source(index, item)
    if type(exc).__name__ == "KilledWorker":
        return (f"{source}: the scan killed every worker that ran it (a crash or running out of "
                "memory); no result")
    text = " ".join(str(exc).split())[:160]
    return f"{source}: the task failed on its worker ({type(exc).__name__}: {text})"


def _scan_one(index: int, item: Input, params: DetectParams, errors: str) -> Dict[str, Any]:
    """Scan one input (a path or an (xyz, rgb) pair) with :mod:`fruitcluster.scan`; return
    plain arrays (run on the workers through :func:`_cancel.dask_task`)."""
    source = f"array[{index}]" if isinstance(item, tuple) else os.fspath(item)
    row: Dict[str, Any] = {"scan": index, "source": source, "n_points": 0, "n_fruit_points": 0,
                           "n_inliers": 0, "n_detections": 0, "seconds": 0.0, "error": "",
                           "centers": np.zeros((0, 3)), "potentials": np.zeros(0),
                           "refined": np.full((0, 3), np.nan), "radii": np.zeros(0)}
    try:
        if isinstance(item, tuple):
            res = scan_arrays(item[0], item[1], params, source)
        else:
            res = scan_file(item, params)
    except ScanError as exc:
        if exc.missing_dependency:
            raise ImportError(str(exc)) from exc
        if errors == "raise":
            raise ValueError(str(exc)) from exc
        row["error"] = str(exc)
        return row
    k = len(res)
    refined, radii = res.refined_centers, res.radii
    row.update(n_points=res.n_points, n_fruit_points=res.n_fruit_points, n_inliers=res.n_inliers,
               n_detections=k, seconds=res.seconds, centers=res.centers, potentials=res.potentials,
               refined=(np.asarray(refined, dtype=np.float64) if refined is not None
                        else np.full((k, 3), np.nan)),
               radii=(np.asarray(radii, dtype=np.float64) if radii is not None else np.full(k, np.nan)))
    return row


def _tables(rows: Sequence[Dict[str, Any]]) -> Tuple[Dict[str, np.ndarray], Dict[str, np.ndarray]]:
    scans: Dict[str, np.ndarray] = {
        "scan": np.array([r["scan"] for r in rows], dtype=np.int64),
        "source": np.array([r["source"] for r in rows], dtype=str),
        "n_points": np.array([r["n_points"] for r in rows], dtype=np.int64),
        "n_fruit_points": np.array([r["n_fruit_points"] for r in rows], dtype=np.int64),
        "n_inliers": np.array([r["n_inliers"] for r in rows], dtype=np.int64),
        "n_detections": np.array([r["n_detections"] for r in rows], dtype=np.int64),
        "seconds": np.array([r["seconds"] for r in rows], dtype=np.float64),
        "error": np.array([r["error"] for r in rows], dtype=str),
    }
    if not rows:
        scans["source"] = np.zeros(0, dtype=str)
        scans["error"] = np.zeros(0, dtype=str)
    counts = [r["centers"].shape[0] for r in rows]

    def stack(key: str, width: int) -> np.ndarray:
        parts = [np.asarray(r[key], dtype=np.float64).reshape(-1, width) for r in rows]
        return np.vstack(parts) if parts else np.zeros((0, width))

    centers, refined = stack("centers", 3), stack("refined", 3)
    detections: Dict[str, np.ndarray] = {
        "scan": np.repeat(scans["scan"], counts).astype(np.int64),
        "source": np.repeat(scans["source"], counts),
        "x": centers[:, 0], "y": centers[:, 1], "z": centers[:, 2],
        "potential": stack("potentials", 1)[:, 0],
        "refined_x": refined[:, 0], "refined_y": refined[:, 1], "refined_z": refined[:, 2],
        "radius": stack("radii", 1)[:, 0],
    }
    return detections, scans


def run_batch(inputs: Sequence[Input], *, scheduler: Any = None,
              cluster_kwargs: Optional[Mapping[str, Any]] = None, errors: str = "raise",
              progress: bool = False, **detect_params: Any) -> BatchResult:
    """Run :func:`fruitcluster.detect` on every input, in parallel on Dask.

    Args:
        inputs: paths of point-cloud files (any format :func:`fruitcluster.io.read_cloud`
            reads) and/or ``(xyz, rgb)`` pairs of arrays ((N, 3) metres, (N, 3) colours).
        scheduler: None (an embedded ``distributed.LocalCluster``), a scheduler address
            (str), or a ``distributed.Client``.
        cluster_kwargs: keyword arguments of the embedded LocalCluster (default: up to 4
            worker processes of one thread each, no dashboard); ignored otherwise.
        errors: ``"raise"`` (default: the first failing input raises ValueError naming it) or
            ``"record"`` (the failure goes into the scans table's ``error`` column and the run
            goes on). A scan that kills the worker processes running it (a crash, running out
            of memory) is, after the scheduler's retries (``distributed.scheduler.allowed-failures``),
            recorded as an error naming it, every other result kept; with ``"raise"`` it raises
            RuntimeError naming it. Ctrl-C cancels the tasks, closes the cluster and raises
            KeyboardInterrupt; on the embedded cluster the kernels running in its workers
            stop too (and its worker processes leave Ctrl-C to this process), so this takes
            well under a second plus a kernel's interrupt check.
        progress: show a tqdm progress bar while tasks finish.
        **detect_params: passed to :func:`fruitcluster.detect` (``delta``, ``ra``, ``t_min``...);
            checked before any task starts (:class:`fruitcluster.params.DetectParams`).

    Returns:
        A :class:`BatchResult` with rows in input order.
    """
    try:
        from distributed import Client, LocalCluster, as_completed
    except ImportError:
        raise ImportError("fruitcluster.batch needs dask.distributed: "
                          "pip install 'fruitcluster[batch]'") from None
    if errors not in ("raise", "record"):
        raise ValueError(f"errors: expected 'raise' or 'record', got {errors!r}")
    items: List[Input] = []
    for i, item in enumerate(inputs):
        if isinstance(item, (list, tuple)):
            if len(item) != 2:
                raise ValueError(f"inputs[{i}]: expected a path or an (xyz, rgb) pair, got {len(item)} items")
            items.append((item[0], item[1]))
        elif isinstance(item, (str, os.PathLike)):
            items.append(os.fspath(item))
        else:
            raise TypeError(f"inputs[{i}]: expected a path or an (xyz, rgb) pair, "
                            f"got {type(item).__name__}")
    params = dict(detect_params)
    resolved = DetectParams.from_kwargs(**params)  # bad parameters fail here, before any task
    t0 = time.perf_counter()
    cluster = None
    own_client = False
    if scheduler is None:
        kwargs: Dict[str, Any] = {"n_workers": max(1, min(4, os.cpu_count() or 1)),
                                  "threads_per_worker": 1, "dashboard_address": None,
                                  "silence_logs": logging.ERROR}
        kwargs.update(cluster_kwargs or {})
        # its worker processes leave Ctrl-C to this one (see _cancel.dask_setup)
        preload = kwargs.get("preload") or []
        preload = [preload] if isinstance(preload, str) else list(preload)
        kwargs["preload"] = preload + [_cancel.WORKER_PRELOAD]
        cluster = LocalCluster(**kwargs)
        client = Client(cluster)
        own_client = True
    elif isinstance(scheduler, str):
        client = Client(scheduler)
        own_client = True
    elif isinstance(scheduler, Client):
        client = scheduler
    else:
        raise TypeError(f"scheduler: expected None, an address string or a distributed.Client, "
                        f"got {type(scheduler).__name__}")
    futures: List[Any] = []
    # Ctrl-C: the futures are cancelled, kernels running in this process (a threaded cluster)
    # stop at their next check, and the cluster is closed before KeyboardInterrupt goes on
    with _cancel.sigint_cancels():
        try:
            futures = [client.submit(_cancel.dask_task, _scan_one, i, item, resolved, errors,
                                     pure=False) for i, item in enumerate(items)]
            index = {fut.key: i for i, fut in enumerate(futures)}
            lost: List[int] = []
            rows: List[Dict[str, Any]] = [{} for _ in items]
            bar = None
            if progress:
                from tqdm.auto import tqdm

                bar = tqdm(total=len(futures), unit="scan", desc="detect")
            try:
                for fut in as_completed(futures):
                    i = index[fut.key]
                    try:
                        row = _cancel.task_result(fut.result())
                    except (ImportError, ValueError, TypeError, KeyboardInterrupt):
                        raise  # the scan's own error (errors="raise"), as detect gives it
                    except Exception:  # KilledWorker: the scan, or a neighbour, killed its worker
                        lost.append(i)
                        continue
                    rows[i] = row
                    if bar is not None:
                        bar.update(1)
            finally:
                if bar is not None:
                    bar.close()
            # A worker that dies takes the tasks queued on it along: each lost scan runs again
            # alone, so only a scan that kills its worker by itself is recorded as lost.
            for i in lost:
                fut = client.submit(_cancel.dask_task, _scan_one, i, items[i], resolved, errors,
                                    pure=False)
                futures.append(fut)
                try:
                    rows[i] = _cancel.task_result(fut.result())
                except (ImportError, ValueError, TypeError, KeyboardInterrupt):
                    raise
                except Exception as exc:
                    message = _lost_scan(items[i], i, exc)
                    if errors == "raise":
                        raise RuntimeError(message) from None
                    rows[i] = _empty_row(i, items[i])
                    rows[i]["error"] = message
        except BaseException:
            _cancel.cancel()
            # on the cluster made for this call, the kernels running in its worker processes
            # stop too, so that it closes at once (a busy worker holds its Nanny 4 s)
            _cancel.cancel_dask(client, futures, workers=cluster is not None)
            raise
        finally:
            if own_client:
                client.close()
            if cluster is not None:
                cluster.close()
    detections, scans = _tables(rows)
    return BatchResult(detections=detections, scans=scans, seconds=time.perf_counter() - t0,
                       params=params)
