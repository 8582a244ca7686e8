"""Where the tasks run: :class:`_Runner` in this process, :class:`_DaskRunner` on a Dask cluster
(a LocalCluster made for the run, or an existing one); progress bars.

Every step of :func:`fruitcluster.tiling.detect_file` is a list of independent tasks whose
results come back to this process; an error in a task or a KeyboardInterrupt here stops the
step (in this process the running kernel stops on Ctrl-C; on Dask the pending futures are
cancelled).
"""

from __future__ import annotations

import logging
import os
import sys
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

from .. import _cancel
from .budget import BASE_ALLOWANCE, _Budget, _mib, _rss_now, peak_rss


def _warm() -> int:
    """Worker set-up: import what the tasks use, return the resident memory after it."""
    from .. import _native, clustering, pipeline, refine  # noqa: F401

    return _rss_now()


class _Runner:
    """Runs lists of tasks: in this process (the base class) or on Dask (:class:`_DaskRunner`).

    ``map`` returns the results in task order; an error or Ctrl-C stops the remaining tasks.
    """

    workers = 0
    description = "this process"

    def __init__(self, budget: int) -> None:
        self.budget = _Budget(budget, max(BASE_ALLOWANCE, _rss_now()))

    def map(self, fn: Callable[..., Any], args: Sequence[Tuple[Any, ...]], bar: Any = None,
            weights: Optional[Sequence[int]] = None) -> List[Any]:
        out = []
        for i, a in enumerate(args):
            out.append(fn(*a))
            if bar is not None:
                bar.update(1 if weights is None else weights[i])
        return out

    def peaks(self) -> Dict[str, int]:
        return {"main": peak_rss()}

    def close(self) -> None:
        pass


class _DaskRunner(_Runner):
    """Tasks on a Dask cluster: a LocalCluster of ``workers`` processes made for the run (each
    with ``memory_limit`` = the budget, one thread, Dask's spilling and pausing off: tiles are
    sized to the budget, and a pause would never end since freed memory stays with the
    allocators), or an existing cluster (an address or a ``distributed.Client``)."""

    def __init__(self, budget: int, workers: Optional[int], client: Any) -> None:
        try:
            import dask
            from distributed import Client, LocalCluster
        except ImportError:
            raise ImportError("tiled detection on workers needs dask.distributed: "
                              "pip install 'fruitcluster[batch]'") from None
        self.cluster = None
        self.own_client = False
        main_base = max(BASE_ALLOWANCE, _rss_now())
        if client is None:
            n = int(workers or 1)
            threads = max(1, (os.cpu_count() or 1) // n)
            config = {"distributed.worker.memory.target": False,
                      "distributed.worker.memory.spill": False,
                      "distributed.worker.memory.pause": False,
                      "distributed.worker.memory.terminate": 0.98,
                      "distributed.nanny.environ": {"RAYON_NUM_THREADS": str(threads),
                                                    "OMP_NUM_THREADS": "1"}}
            with dask.config.set(config):
                self.cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                            memory_limit=budget, dashboard_address=None,
                                            silence_logs=logging.ERROR,
                                            preload=[_cancel.WORKER_PRELOAD])
            self.client = Client(self.cluster)
            self.own_client = True
            self.description = f"a local Dask cluster of {n} worker processes"
        elif isinstance(client, str):
            try:
                self.client = Client(client, timeout=30)
            except (OSError, TimeoutError) as exc:
                raise ValueError(f"cannot reach the Dask scheduler at {client}: "
                                 f"{' '.join(str(exc).split()) or type(exc).__name__}") from None
            self.own_client = True
            self.description = f"the Dask cluster at {client}"
        elif isinstance(client, Client):
            self.client = client
            self.description = "the given Dask client"
        else:
            raise TypeError("client must be None, a scheduler address or a distributed.Client")
        try:
            bases = self.client.run(_warm)
            info = self.client.scheduler_info().get("workers", {})
            limits = [int(w.get("memory_limit") or 0) for w in info.values()]
            limit = min([budget] + [v for v in limits if v > 0])
            self.workers = len(bases)
            if self.workers == 0:
                raise ValueError(f"{self.description} has no workers")
            base = max([BASE_ALLOWANCE, main_base] + [int(b) for b in bases.values()])
            self.budget = _Budget(limit, base)
        except BaseException:
            self.close()
            raise

    def map(self, fn: Callable[..., Any], args: Sequence[Tuple[Any, ...]], bar: Any = None,
            weights: Optional[Sequence[int]] = None) -> List[Any]:
        from distributed import as_completed

        futures = [self.client.submit(_cancel.dask_task, fn, *a, pure=False) for a in args]
        index = {f.key: i for i, f in enumerate(futures)}
        out: List[Any] = [None] * len(futures)
        try:
            for fut in as_completed(futures):
                i = index[fut.key]
                try:
                    out[i] = _cancel.task_result(fut.result())
                except Exception as exc:
                    if type(exc).__name__ != "KilledWorker":
                        raise
                    raise RuntimeError(
                        f"a Dask worker died running {fn.__name__.lstrip('_')} (over its memory "
                        f"limit of {_mib(self.budget.total)}, or killed): {exc}") from None
                if bar is not None:
                    bar.update(1 if weights is None else weights[i])
        except BaseException:
            # the kernels of a cluster made for the run are cancelled too (it is closed next);
            # a shared cluster's workers are left as they are
            _cancel.cancel_dask(self.client, futures, workers=self.cluster is not None)
            raise
        return out

    def peaks(self) -> Dict[str, int]:
        out = {"main": peak_rss()}
        try:
            # (a LocalCluster's nannies live in this process: "main" covers them)
            for addr, v in self.client.run(peak_rss).items():
                out[f"worker {addr}"] = int(v)
        except Exception:  # a worker that went away: report what is known
            pass
        return out

    def close(self) -> None:
        if self.own_client:
            try:
                self.client.close()
            except Exception:
                pass
        if self.cluster is not None:
            try:
                self.cluster.close()
            except Exception:
                pass


def _bar(progress: bool, total: int, desc: str, unit: str) -> Any:
    if not progress:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, dynamic_ncols=True,
                unit_scale=unit == "pt")
