"""Scans larger than memory: :func:`detect_file` detects fruit in spatial tiles, in one process
or spread over Dask workers, with the peak resident memory of every process under a budget.

How it works (every step is a list of tasks, run in this process or on Dask workers; a task gets
paths and point ranges, reads its part of the files itself and returns small summaries):

1. **Read and filter** (the scan, in ranges of points): every point is read once in chunks; the
   Eq. 1 colour filter is per point and the first stage of :func:`fruitcluster.detect`, so only
   the fruit-coloured points (~10-20 %) go on, into a temporary file per range, with the
   bounds of the scan, the count of NaN/inf coordinates and the colour range.
2. **Plan** (in this process): the two tiling axes are the two largest extents of the fruit
   points (no axis is assumed up); a coarse count histogram over them (pass over the temporary
   files) sizes the tiles by recursive halving at the median until every tile, with its overlap
   ``margin`` on each side, holds at most the points that fit the budget. Tile edges lie on the
   voxel lattice (the voxel of a point is floor(x / voxel_size) per axis, the same global
   lattice as :func:`fruitcluster.voxel_downsample` in memory), so every voxel lies wholly in
   one tile's core and has the same points, in file order, as in the in-memory run.
3. **Bucket**: the fruit points go into one temporary file per tile and range (core + margin).
4. **k-NN per tile**: each tile is voxelised and the Eq. 2 mean k-NN distance computed for its
   voxels; the voxels of the tile's core (its own) give count, mean and spread, combined over
   all tiles into the global mu and sigma of Eq. 3 (Chan's pairwise update, so the result is
   the whole cloud's to rounding).
5. **Detect per tile**: the Eq. 4 rule with the global mu and sigma, then
   :func:`fruitcluster.detect` on the tile's inlier voxels (``voxel_size=None, alpha=None``:
   the clustering and refinement of the in-memory run, on the same voxels); a detection is kept
   by the one tile whose core holds its centre.

A voxel in a tile's core has every neighbour within ``margin`` in the tile, so its k-NN
distance, density and subtraction terms are those of the in-memory run; ``margin`` (default
:data:`DEFAULT_FRUIT_SIZE` plus the clustering reach, see :func:`default_margin`) covers the
largest fruit, so the points of every fruit whose centre lies in a core are in that tile.

Memory: a tile costs about :data:`BYTES_PER_TILE_POINT` bytes per fruit point in it (overlap
included) at its peak; a process holds about :data:`BASE_ALLOWANCE` before any tile. A budget too
small for the smallest possible tile raises :class:`MemoryBudgetError` before the scan is read
(from the fixed costs) or before any tile is detected (from the scan's densest tile).
Temporary files live in a fresh directory (``tmpdir``, default the system's) removed at the end,
on errors and on Ctrl-C too; with ``client`` / ``scheduler`` the workers must see it.

Cancellation: every step is a list of independent tasks (a range of the scan, a tile) whose
results come back to this process; an error in a task or a KeyboardInterrupt here stops the
step (in this process: the running kernel stops on Ctrl-C; on Dask: the pending futures are
cancelled) and the temporary directory goes with it. Nothing a task leaves behind is read again.
"""

from __future__ import annotations

import logging
import math
import os
import re
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, Iterator, List, Optional, Sequence, Tuple, Union

import numpy as np

from .params import DetectParams
from .results import FruitModels, FruitViews
from .scan import ScanResult

__all__ = [
    "TiledDetection",
    "MemoryBudgetError",
    "detect_file",
    "parse_size",
    "default_margin",
    "DEFAULT_FRUIT_SIZE",
    "BYTES_PER_TILE_POINT",
    "BASE_ALLOWANCE",
]

#: Length (metres) of the largest fruit a tile's overlap must hold whole: elongated sweet
#: peppers are up to 25 cm long.
DEFAULT_FRUIT_SIZE = 0.25

#: Peak memory of one tile's work (k-NN round or detection round) per fruit point in the tile,
#: overlap included, bytes. Measured (2-core EPYC): voxel grid ~140 B per point, k-NN ~200 B
#: per voxel, clustering + refinement ~250 B per voxel, detect() on 4.5e5 voxel-down-sampled
#: points ~450 B per point in all; a whole tiled run with one tile of 5e5 fruit points peaked
#: at 261 MiB (~420 B per point above the interpreter). 600 leaves room for allocator slack.
BYTES_PER_TILE_POINT = 600

#: Memory a process holds before its first tile (Python, NumPy, the extension; a Dask worker
#: with them measured 63 MiB, this process ~60 MiB); the larger of this and the measured size
#: is used, so the tile plan does not depend on the run unless a process is larger.
BASE_ALLOWANCE = 128 << 20

#: A tile must be able to hold at least this many points (else the budget is refused at once).
MIN_TILE_POINTS = 50_000

#: Points per reading range (a task, and a step of the progress bar); at most _MAX_PARTS ranges.
_PART_POINTS = 4_000_000
_MAX_PARTS = 256

#: At most this many histogram cells per tiling axis.
_MAX_CELLS = 512

#: A big key standing for "unbounded" at the outer edges of the outer tiles.
_BIG = 1 << 62

_UNITS = {"": 1, "B": 1, "K": 1 << 10, "M": 1 << 20, "G": 1 << 30, "T": 1 << 40}

#: Fruit points after reading: float64 coordinates, both colour readings (see io.stream).
_FRUIT_DTYPE = np.dtype([("xyz", "<f8", (3,)), ("a", "u1", (3,)), ("b", "u1", (3,))])
#: Tile points: float64 coordinates and the final uint8 colour.
_TILE_DTYPE = np.dtype([("xyz", "<f8", (3,)), ("rgb", "u1", (3,))])
#: A tile's voxels between the two tile rounds: centroid, mean colour (0..255), Eq. 2 distance,
#: whether the voxel lies in the tile's core.
_VOXEL_DTYPE = np.dtype([("xyz", "<f8", (3,)), ("rgb", "<f8", (3,)), ("d", "<f8"),
                         ("own", "u1")])


class MemoryBudgetError(ValueError):
    """The memory budget is too small for the fixed costs or for the scan's densest tile."""


def parse_size(size: Union[str, int, float]) -> int:
    """A memory size in bytes: an int, or text such as ``512M``, ``4G``, ``1.5G``, ``800MiB``
    (K/M/G/T = 2^10/2^20/2^30/2^40 bytes; a bare number is bytes).

    Raises:
        ValueError: unreadable or not positive.
    """
    if isinstance(size, (int, float)) and not isinstance(size, bool):
        value = float(size)
    elif isinstance(size, str):
        m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+)\s*([KMGT]?)(I?B)?\s*", size.upper())
        if m is None:
            raise ValueError(f"max_memory: expected a size such as 512M or 4G, got {size!r}")
        value = float(m.group(1)) * _UNITS[m.group(2)]
    else:
        raise TypeError(f"max_memory: expected a size such as '512M' or a number of bytes, "
                        f"got {type(size).__name__}")
    if not math.isfinite(value) or value <= 0:
        raise ValueError(f"max_memory: must be positive, got {size!r}")
    return int(value)


def _mib(n: float) -> str:
    return f"{n / 2 ** 20:.0f} MiB"


def _size_text(n: float) -> str:
    """A size the command line accepts, rounded up to whole MiB."""
    return f"{int(math.ceil(n / 2 ** 20))}M"


# ------------------------------------------------------------------------------ parameters


def _reach(params: DetectParams) -> float:
    """How far (metres) one voxel's presence changes another's result in detect(): the density
    cutoff, the subtraction's skip radius (terms below 1e-12 D are skipped: 2.63 rb), the
    minimum centre distance and the refinement's reach (its 6 cm assignment radius)."""
    cp = params.clustering
    ra = float(np.max(np.asarray(cp.ra, dtype=np.float64)))
    rb = float(np.max(np.asarray(cp.rb, dtype=np.float64)))
    dens = ra * (cp.cutoff if cp.cutoff is not None else 10.0)
    sub = rb / 2.0 * math.sqrt(-math.log(1e-12))
    return float(max(dens, sub, cp.r, 0.06))


def default_margin(**detect_params: Any) -> float:
    """The default tile overlap (metres): :data:`DEFAULT_FRUIT_SIZE` plus the clustering reach
    of the given :func:`fruitcluster.detect` parameters (0.31 m at the defaults)."""
    return DEFAULT_FRUIT_SIZE + _reach(DetectParams.from_kwargs(**detect_params))


# ------------------------------------------------------------------------------ result


@dataclass(frozen=True)
class TiledDetection(FruitViews):
    """Result of :func:`detect_file`: the detections of a whole scan (no per-point arrays).

    Attributes:
        centers: (K, 3) float64, one point per detected fruit (metres, the scan's frame), as
            :attr:`fruitcluster.Detection.centers`; sorted by potential, highest first.
        potentials: (K,) float64 density of each centre when it was chosen.
        fruits: the per-fruit model (:class:`fruitcluster.results.FruitModels`: fitted centres,
            radii, supporting voxels, the paper's centres) when the pipeline refines, else None.
        counts: points after each stage over the whole scan (``input``, ``valid``, ``fruit``,
            ``voxels``, ``inliers``, ``detections``), the number of ``tiles``, and
            ``far_voxels`` (see :func:`detect_file`).
        timings: seconds per step (``read``, ``plan``, ``bucket``, ``knn``, ``detect``, ``total``).
        params: the detect() parameters used (resolved), plus ``max_memory`` (bytes),
            ``margin`` (m), ``axes`` (the two tiling axes), ``workers`` (0: this process) and
            ``tile_points`` (the most fruit points a tile may hold).
        peak_rss: peak resident memory (bytes) per process: ``main`` (this process, over its
            whole life) and ``worker <address>`` per Dask worker, where the platform reports it.
        tiles: per tile: ``core`` bounds on the two tiling axes (metres, None = unbounded),
            ``points`` (fruit points with the overlap), ``voxels``, ``owned_voxels``,
            ``detections``.
        source: the scan's path.
    """

    centers: np.ndarray
    potentials: np.ndarray
    fruits: Optional[FruitModels] = None
    counts: Dict[str, int] = field(default_factory=dict)
    timings: Dict[str, float] = field(default_factory=dict)
    params: Dict[str, Any] = field(default_factory=dict)
    peak_rss: Dict[str, int] = field(default_factory=dict)
    tiles: List[Dict[str, Any]] = field(default_factory=list)
    source: str = ""

    def __len__(self) -> int:
        return int(self.centers.shape[0])

    @property
    def n_points(self) -> Optional[np.ndarray]:
        """(K,) voxels supporting each fruit's model, or None."""
        return None if self.fruits is None else self.fruits.n_points

    def to_scan_result(self) -> ScanResult:
        """The same detections as a :class:`fruitcluster.scan.ScanResult` (what the command
        line writes)."""
        return ScanResult(source=self.source, centers=self.centers, potentials=self.potentials,
                          fruits=self.fruits, n_points=int(self.counts.get("input", 0)),
                          n_fruit_points=int(self.counts.get("fruit", 0)),
                          n_inliers=int(self.counts.get("inliers", 0)),
                          seconds=float(self.timings.get("total", 0.0)), counts=dict(self.counts),
                          timings=dict(self.timings), params=dict(self.params))


# ------------------------------------------------------------------------------ memory


def _rss_now() -> int:
    """Resident memory of this process (bytes), 0 when unknown."""
    try:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError, AttributeError):
        return 0


def peak_rss() -> int:
    """Peak resident memory of this process so far (bytes; VmHWM on Linux, else getrusage)."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        import resource

        scale = 1 if sys.platform == "darwin" else 1024
        return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * scale
    except (ImportError, OSError):
        return 0


def _warm() -> int:
    """Worker set-up: import what the tasks use, return the resident memory after it."""
    from . import _native, clustering, pipeline, refine  # noqa: F401

    return _rss_now()


@dataclass(frozen=True)
class _Budget:
    """The memory budget of one process and what it allows."""

    total: int
    base: int

    @property
    def reserve(self) -> int:
        """Slack for allocator fragmentation and Python objects: 8 MiB + 1/16 of the budget."""
        return (8 << 20) + self.total // 16

    @property
    def free(self) -> int:
        return self.total - self.base - self.reserve

    def tile_points(self) -> int:
        return max(0, self.free // BYTES_PER_TILE_POINT)

    def chunk_points(self, bytes_per_point: int) -> int:
        """Points per read chunk: a quarter of the free memory, 4096 .. 2^20."""
        return int(min(1 << 20, max(4096, self.free // 4 // max(1, bytes_per_point))))


# ------------------------------------------------------------------------------ runners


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
                                            silence_logs=logging.ERROR)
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

        futures = [self.client.submit(fn, *a, pure=False) for a in args]
        index = {f.key: i for i, f in enumerate(futures)}
        out: List[Any] = [None] * len(futures)
        try:
            for fut in as_completed(futures):
                i = index[fut.key]
                try:
                    out[i] = fut.result()
                except Exception as exc:
                    if type(exc).__name__ != "KilledWorker":
                        raise
                    raise RuntimeError(
                        f"a Dask worker died running {fn.__name__.lstrip('_')} (over its memory "
                        f"limit of {_mib(self.budget.total)}, or killed): {exc}") from None
                if bar is not None:
                    bar.update(1 if weights is None else weights[i])
        except BaseException:
            self.client.cancel(futures)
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


# ------------------------------------------------------------------------------ geometry


@dataclass(frozen=True)
class _Lattice:
    """Keys of the global voxel lattice on the two tiling axes: floor(x / unit)."""

    unit: float
    axes: Tuple[int, int]

    def keys(self, xyz: np.ndarray) -> np.ndarray:
        """(n, 2) int64 keys on the tiling axes (the voxel_downsample rule: floor(x / size))."""
        u, v = self.axes
        out = np.empty((xyz.shape[0], 2), dtype=np.int64)
        out[:, 0] = np.floor(xyz[:, u] / self.unit)
        out[:, 1] = np.floor(xyz[:, v] / self.unit)
        return out


@dataclass(frozen=True)
class _Grid:
    """The coarse count histogram over the tiling axes: cells of ``g`` keys from ``kmin``."""

    lattice: _Lattice
    kmin: Tuple[int, int]
    g: Tuple[int, int]
    n: Tuple[int, int]

    def cells(self, keys: np.ndarray) -> np.ndarray:
        """(n,) flat cell index of each key pair (clipped to the grid)."""
        cu = np.clip((keys[:, 0] - self.kmin[0]) // self.g[0], 0, self.n[0] - 1)
        cv = np.clip((keys[:, 1] - self.kmin[1]) // self.g[1], 0, self.n[1] - 1)
        return cu * self.n[1] + cv


@dataclass(frozen=True)
class _Tiles:
    """Tile cores (keys, half-open, outer edges unbounded) and the cell -> candidate tiles map."""

    core: np.ndarray      # (T, 4) int64: u0, u1, v0, v1
    margin_keys: int
    ptr: np.ndarray       # (cells + 1,) int64
    idx: np.ndarray       # (ptr[-1],) int32

    @property
    def ext(self) -> np.ndarray:
        m = self.margin_keys
        e = self.core.copy()
        e[:, 0] -= m
        e[:, 1] += m
        e[:, 2] -= m
        e[:, 3] += m
        return e


def _in_core(core: Tuple[int, int, int, int], keys: np.ndarray) -> np.ndarray:
    u0, u1, v0, v1 = core
    return ((keys[:, 0] >= u0) & (keys[:, 0] < u1) & (keys[:, 1] >= v0) & (keys[:, 1] < v1))


def _plan_tiles(hist: np.ndarray, grid: _Grid, margin_keys: int, cap: int,
                target: Optional[int] = None) -> Tuple[List[Tuple[int, int, int, int]], int]:
    """Recursive halving of the cell grid until each tile plus its margin holds <= cap points
    (or <= ``target`` points, when given and the densest tile allows it: smaller tiles for
    spreading the work over workers).

    Returns (tiles as cell rectangles (a0, a1, b0, b1), largest estimated points of a tile).
    Raises MemoryBudgetError (message, points) when one cell with its margin holds more than
    cap: every tile holding that cell holds at least those points.
    """
    nu, nv = grid.n
    h = hist.reshape(nu, nv)
    sat = np.zeros((nu + 1, nv + 1), dtype=np.int64)
    sat[1:, 1:] = np.cumsum(np.cumsum(h, axis=0), axis=1)
    mu_c = -(-margin_keys // grid.g[0])
    mv_c = -(-margin_keys // grid.g[1])

    def total(a0: int, a1: int, b0: int, b1: int) -> int:
        a0, b0 = max(a0, 0), max(b0, 0)
        a1, b1 = min(a1, nu), min(b1, nv)
        return int(sat[a1, b1] - sat[a0, b1] - sat[a1, b0] + sat[a0, b0])

    # the smallest tile holding a cell is that cell with its margin: the densest one decides
    # whether the budget can work at all
    ia = np.arange(nu)
    ib = np.arange(nv)
    a0s, a1s = np.maximum(ia - mu_c, 0), np.minimum(ia + 1 + mu_c, nu)
    b0s, b1s = np.maximum(ib - mv_c, 0), np.minimum(ib + 1 + mv_c, nv)
    ext_cells = (sat[a1s][:, b1s] - sat[a0s][:, b1s] - sat[a1s][:, b0s] + sat[a0s][:, b0s])
    densest = int(ext_cells.max()) if ext_cells.size else 0
    if densest > cap:
        unit = grid.lattice.unit
        side_u = (grid.g[0] + 2 * margin_keys) * unit
        side_v = (grid.g[1] + 2 * margin_keys) * unit
        raise MemoryBudgetError(
            f"the densest tile possible ({side_u:.2f} x {side_v:.2f} m with its overlap) "
            f"holds {densest} fruit-coloured points, about "
            f"{_mib(densest * BYTES_PER_TILE_POINT)} to detect, but the budget leaves room for "
            f"{cap} points", densest)
    limit = cap if target is None else max(densest, min(cap, int(target)))
    out: List[Tuple[int, int, int, int]] = []
    largest = 0
    stack = [(0, nu, 0, nv)]
    unit = grid.lattice.unit
    while stack:
        a0, a1, b0, b1 = stack.pop()
        ext = total(a0 - mu_c, a1 + mu_c, b0 - mv_c, b1 + mv_c)
        if ext <= limit or (a1 - a0 == 1 and b1 - b0 == 1):
            if ext > 0:
                out.append((a0, a1, b0, b1))
                largest = max(largest, ext)
            continue
        len_u = (a1 - a0) * grid.g[0] * unit
        len_v = (b1 - b0) * grid.g[1] * unit
        split_u = (a1 - a0 > 1) and (len_u >= len_v or b1 - b0 == 1)
        if split_u:
            w = h[a0:a1, b0:b1].sum(axis=1)
            c = np.cumsum(w)
            s = a0 + 1 + int(np.searchsorted(c[:-1], c[-1] / 2.0)) if c[-1] > 0 else (a0 + a1) // 2
            s = min(max(s, a0 + 1), a1 - 1)
            stack.extend([(s, a1, b0, b1), (a0, s, b0, b1)])
        else:
            w = h[a0:a1, b0:b1].sum(axis=0)
            c = np.cumsum(w)
            s = b0 + 1 + int(np.searchsorted(c[:-1], c[-1] / 2.0)) if c[-1] > 0 else (b0 + b1) // 2
            s = min(max(s, b0 + 1), b1 - 1)
            stack.extend([(a0, a1, s, b1), (a0, a1, b0, s)])
    out.sort()
    return out, largest


def _tiles_from_cells(rects: List[Tuple[int, int, int, int]], grid: _Grid, margin_keys: int
                      ) -> _Tiles:
    nu, nv = grid.n
    core = np.empty((len(rects), 4), dtype=np.int64)
    members: List[np.ndarray] = []
    owners: List[np.ndarray] = []
    for t, (a0, a1, b0, b1) in enumerate(rects):
        u0 = -_BIG if a0 == 0 else grid.kmin[0] + a0 * grid.g[0]
        u1 = _BIG if a1 == nu else grid.kmin[0] + a1 * grid.g[0]
        v0 = -_BIG if b0 == 0 else grid.kmin[1] + b0 * grid.g[1]
        v1 = _BIG if b1 == nv else grid.kmin[1] + b1 * grid.g[1]
        core[t] = (u0, u1, v0, v1)
        # the cells that the extended rectangle [u0 - m, u1 + m) x [v0 - m, v1 + m) touches
        ku_end = grid.kmin[0] + nu * grid.g[0]
        kv_end = grid.kmin[1] + nv * grid.g[1]
        ca0 = (max(u0 - margin_keys, grid.kmin[0]) - grid.kmin[0]) // grid.g[0]
        ca1 = (min(u1 + margin_keys, ku_end) - 1 - grid.kmin[0]) // grid.g[0] + 1
        cb0 = (max(v0 - margin_keys, grid.kmin[1]) - grid.kmin[1]) // grid.g[1]
        cb1 = (min(v1 + margin_keys, kv_end) - 1 - grid.kmin[1]) // grid.g[1] + 1
        cu, cv = np.meshgrid(np.arange(ca0, ca1), np.arange(cb0, cb1), indexing="ij")
        cells = (cu * nv + cv).ravel()
        members.append(cells)
        owners.append(np.full(cells.size, t, dtype=np.int32))
    cells_all = np.concatenate(members) if members else np.zeros(0, np.int64)
    owner_all = np.concatenate(owners) if owners else np.zeros(0, np.int32)
    order = np.argsort(cells_all, kind="stable")
    counts = np.bincount(cells_all, minlength=nu * nv)
    ptr = np.zeros(nu * nv + 1, dtype=np.int64)
    np.cumsum(counts, out=ptr[1:])
    return _Tiles(core=core, margin_keys=margin_keys, ptr=ptr, idx=owner_all[order])


# ------------------------------------------------------------------------------ tasks


@dataclass
class _PartStats:
    n: int = 0
    nonfinite: int = 0
    first_bad: int = -1
    first_bad_value: Tuple[float, ...] = ()
    fruit: int = 0
    lo: Tuple[float, float, float] = (math.inf, math.inf, math.inf)
    hi: Tuple[float, float, float] = (-math.inf, -math.inf, -math.inf)
    colour_max: float = -math.inf
    seconds: float = 0.0


def _append(path: str, rec: np.ndarray) -> None:
    if rec.shape[0]:
        with open(path, "ab") as fh:
            rec.tofile(fh)


def _read_part(src: Any, start: int, stop: Optional[int], out: str, delta: float,
               chunk: int) -> _PartStats:
    """Task 1: read points [start, stop) of the scan, keep those that pass the colour filter
    under either colour reading (the final choice needs the whole file's colour range)."""
    from .io.stream import iter_chunks

    t0 = time.perf_counter()
    st = _PartStats()
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    open(out, "wb").close()
    for ch in iter_chunks(src, start, stop, chunk):
        xyz = ch.xyz
        finite = np.isfinite(xyz).all(axis=1)
        bad = int(finite.size - np.count_nonzero(finite))
        if bad and st.first_bad < 0:
            j = int(np.flatnonzero(~finite)[0])
            st.first_bad = ch.start + j
            st.first_bad_value = tuple(float(v) for v in xyz[j])
        st.nonfinite += bad
        st.n += len(ch)
        st.colour_max = max(st.colour_max, ch.colour_max)
        a = ch.rgb_a.astype(np.int16)
        keep = (a[:, 0] - a[:, 1]) > delta
        if ch.rgb_b is not ch.rgb_a:
            b = ch.rgb_b.astype(np.int16)
            keep |= (b[:, 0] - b[:, 1]) > delta
        keep &= finite
        idx = np.flatnonzero(keep)
        if idx.size:
            rec = np.empty(idx.size, dtype=_FRUIT_DTYPE)
            rec["xyz"] = xyz[idx]
            rec["a"] = ch.rgb_a[idx]
            rec["b"] = ch.rgb_b[idx]
            lo = np.minimum(lo, rec["xyz"].min(axis=0))
            hi = np.maximum(hi, rec["xyz"].max(axis=0))
            _append(out, rec)
            st.fruit += int(idx.size)
    st.lo = (float(lo[0]), float(lo[1]), float(lo[2]))
    st.hi = (float(hi[0]), float(hi[1]), float(hi[2]))
    st.seconds = time.perf_counter() - t0
    return st


def _fruit_chunks(path: str, n: int, chunk: int, use_b: bool, delta: float
                  ) -> Iterator[Tuple[np.ndarray, np.ndarray]]:
    """(xyz, rgb) of the points of a task-1 file that pass the colour filter under the chosen
    reading, in file order."""
    with open(path, "rb") as fh:
        done = 0
        while done < n:
            m = min(chunk, n - done)
            rec = np.fromfile(fh, dtype=_FRUIT_DTYPE, count=m)
            if rec.shape[0] != m:
                raise OSError(f"temporary file {path} is shorter than written")
            done += m
            rgb = rec["b"] if use_b else rec["a"]
            c = rgb.astype(np.int16)
            keep = (c[:, 0] - c[:, 1]) > delta
            yield np.ascontiguousarray(rec["xyz"][keep]), np.ascontiguousarray(rgb[keep])


def _histogram_part(path: str, n: int, grid: _Grid, use_b: bool, delta: float, chunk: int
                    ) -> Tuple[np.ndarray, np.ndarray, int]:
    """Task 2: fruit points per histogram cell (sparse: cells, counts) and the total."""
    hist = np.zeros(grid.n[0] * grid.n[1], dtype=np.int64)
    total = 0
    for xyz, _ in _fruit_chunks(path, n, chunk, use_b, delta):
        hist += np.bincount(grid.cells(grid.lattice.keys(xyz)), minlength=hist.size)
        total += xyz.shape[0]
    nz = np.flatnonzero(hist)
    return nz, hist[nz], total


def _bucket_part(path: str, n: int, part: int, grid: _Grid, tiles: _Tiles, use_b: bool,
                 delta: float, chunk: int, out_dir: str) -> np.ndarray:
    """Task 3: append every fruit point to the file of each tile whose core + margin holds
    it (file order kept). Returns (T,) points written per tile."""
    T = tiles.core.shape[0]
    written = np.zeros(T, dtype=np.int64)
    ext = tiles.ext
    for xyz, rgb in _fruit_chunks(path, n, chunk, use_b, delta):
        keys = grid.lattice.keys(xyz)
        cells = grid.cells(keys)
        starts = tiles.ptr[cells]
        counts = tiles.ptr[cells + 1] - starts
        tot = int(counts.sum())
        if tot == 0:
            continue
        point = np.repeat(np.arange(xyz.shape[0]), counts)
        offs = np.arange(tot) - np.repeat(np.cumsum(counts) - counts, counts)
        cand = tiles.idx[np.repeat(starts, counts) + offs].astype(np.int64)
        e = ext[cand]
        k = keys[point]
        ok = (k[:, 0] >= e[:, 0]) & (k[:, 0] < e[:, 1]) & (k[:, 1] >= e[:, 2]) & (k[:, 1] < e[:, 3])
        point, cand = point[ok], cand[ok]
        order = np.argsort(cand, kind="stable")
        point, cand = point[order], cand[order]
        bounds = np.flatnonzero(np.diff(cand)) + 1
        for lo_i, hi_i in zip(np.concatenate([[0], bounds]), np.concatenate([bounds, [cand.size]])):
            if hi_i <= lo_i:
                continue
            t = int(cand[lo_i])
            sel = point[lo_i:hi_i]
            rec = np.empty(sel.size, dtype=_TILE_DTYPE)
            rec["xyz"] = xyz[sel]
            rec["rgb"] = rgb[sel]
            _append(_tile_file(out_dir, t, part), rec)
            written[t] += sel.size
    return written


def _tile_file(out_dir: str, tile: int, part: int) -> str:
    return os.path.join(out_dir, f"t{tile:05d}-p{part:04d}.bin")


def _voxel_file(out_dir: str, tile: int) -> str:
    return os.path.join(out_dir, f"t{tile:05d}-voxels.bin")


@dataclass(frozen=True)
class _TileTask:
    index: int
    parts: Tuple[Tuple[str, int], ...]    # (file, points) in part order
    core: Tuple[int, int, int, int]
    lattice: _Lattice
    voxel_file: str

    @property
    def n_points(self) -> int:
        return sum(c for _, c in self.parts)


@dataclass
class _KnnStats:
    points: int = 0
    voxels: int = 0
    owned: int = 0
    mean: float = 0.0
    m2: float = 0.0
    dmin: float = math.inf
    dmax: float = -math.inf
    far: int = 0


def _tile_knn(task: _TileTask, voxel_size: Optional[float], k: int, knn: bool,
              margin: float) -> _KnnStats:
    """Task 4: voxelise a tile and compute the Eq. 2 distance of each voxel; write the voxels
    (centroid, mean colour, distance, in the core or not) to the tile's voxel file and return
    the statistics of the core's voxels."""
    from .clustering import knn_mean_distance, voxel_downsample

    n = task.n_points
    rec = np.empty(n, dtype=_TILE_DTYPE)
    pos = 0
    for path, count in task.parts:
        got = np.fromfile(path, dtype=_TILE_DTYPE, count=count)
        if got.shape[0] != count:
            raise OSError(f"temporary file {path} is shorter than written")
        rec[pos:pos + count] = got
        del got
        pos += count
        os.unlink(path)
    xyz = np.ascontiguousarray(rec["xyz"])
    if voxel_size is not None:
        grid = voxel_downsample(xyz, voxel_size)
        m = len(grid)
        out = np.empty(m, dtype=_VOXEL_DTYPE)
        out["xyz"] = grid.xyz
        inverse = grid.inverse
        cnt = np.maximum(grid.counts, 1).astype(np.float64)
        del grid
        for j in range(3):
            out["rgb"][:, j] = np.bincount(inverse, weights=rec["rgb"][:, j], minlength=m) / cnt
        # a voxel's key is that of any of its points (the same floor(x / size) rule)
        first = np.full(m, -1, dtype=np.int64)
        first[inverse[::-1]] = np.arange(n - 1, -1, -1)
        del inverse, cnt
        vkeys = task.lattice.keys(xyz[first])
        del first
    else:
        m = n
        out = np.empty(m, dtype=_VOXEL_DTYPE)
        out["xyz"] = xyz
        out["rgb"] = rec["rgb"]
        vkeys = task.lattice.keys(xyz)
    del rec, xyz
    own = _in_core(task.core, vkeys)
    del vkeys
    out["own"] = own
    st = _KnnStats(points=n, voxels=m, owned=int(np.count_nonzero(own)))
    if knn and m:
        cloud = np.ascontiguousarray(out["xyz"])
        d = knn_mean_distance(cloud, k)
        del cloud
        out["d"] = d
        # A core voxel's k nearest neighbours lie within k * d of it, and the tile holds every
        # point within the margin of its core: where k * d <= margin the distance is the whole
        # cloud's. Larger ones (far outliers) are upper bounds of it; counted here.
        od = d[own]
        st.far = int(np.count_nonzero(k * od > margin))
        if od.size:
            st.mean = float(od.mean())
            st.m2 = float(((od - st.mean) ** 2).sum())
            st.dmin, st.dmax = float(od.min()), float(od.max())
    else:
        out["d"] = 0.0
    out.tofile(task.voxel_file)
    return st


def _combine(stats: Sequence[_KnnStats]) -> Tuple[float, float]:
    """Global population mean and standard deviation from per-tile (n, mean, M2): Chan et al.'s
    pairwise update; all equal values give sigma 0 exactly (as the in-memory rule)."""
    n, mean, m2 = 0, 0.0, 0.0
    dmin, dmax = math.inf, -math.inf
    for s in stats:
        if s.owned == 0:
            continue
        dmin, dmax = min(dmin, s.dmin), max(dmax, s.dmax)
        tot = n + s.owned
        delta = s.mean - mean
        mean += delta * s.owned / tot
        m2 += s.m2 + delta * delta * n * s.owned / tot
        n = tot
    if n == 0:
        return 0.0, 0.0
    if dmin == dmax:
        return dmin, 0.0
    return mean, math.sqrt(max(m2, 0.0) / n)


def _tile_detect(task: _TileTask, rule: Optional[Tuple[float, float, bool]], alone: bool,
                 params: DetectParams) -> Dict[str, Any]:
    """Task 5: the Eq. 4 rule with the global mu and sigma; detect() on the inlier voxels
    (``params`` has no voxel grid and no outlier removal: that was done); keep the detections
    whose centre lies in the tile's core.

    ``alone``: the tile holds at most k voxels while the whole cloud holds more, so its k-NN
    ran with fewer neighbours than the in-memory one: its voxels have no other voxel within the
    margin and count as outliers (as they are, far ones, in the whole cloud)."""
    from .pipeline import run_detect

    vox = np.fromfile(task.voxel_file, dtype=_VOXEL_DTYPE)
    os.unlink(task.voxel_file)
    if alone:
        keep = np.zeros(vox.shape[0], dtype=bool)
    elif rule is not None:
        lo, hi, two_sided = rule
        d = vox["d"]
        keep = d < hi
        if two_sided:
            keep &= d > lo
    else:
        keep = np.ones(vox.shape[0], dtype=bool)
    inliers = int(np.count_nonzero(keep & (vox["own"] != 0)))
    xyz = np.ascontiguousarray(vox["xyz"][keep])
    # mean colours on the 0..255 scale -> [0, 1] (detect scales floats by 255); every voxel
    # passes the colour filter again, since a mean of values above delta is above delta
    rgb = np.clip(vox["rgb"][keep] / 255.0, 0.0, 1.0)
    del vox, keep
    det = run_detect(xyz, rgb, params)
    centers = np.asarray(det.centers, dtype=np.float64).reshape(-1, 3)
    mine = _in_core(task.core, task.lattice.keys(centers))
    fruits = None if det.fruits is None else \
        {name: np.asarray(v)[mine] for name, v in det.fruits.columns().items()}
    return {"inliers": inliers, "centers": centers[mine],
            "potentials": np.asarray(det.potentials, dtype=np.float64)[mine], "fruits": fruits}


# ------------------------------------------------------------------------------ driver


def _check_params(detect_params: Dict[str, Any]) -> DetectParams:
    params = DetectParams.from_kwargs(**detect_params)
    if params.method != "subtractive":
        raise ValueError(f"method: tiled detection runs the subtractive pipeline only, "
                         f"got {params.method!r}")
    return params


def _bar(progress: bool, total: int, desc: str, unit: str) -> Any:
    if not progress:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, dynamic_ncols=True,
                unit_scale=unit == "pt")


def detect_file(path: "str | os.PathLike[str]", *, max_memory: Union[str, int],
                client: Any = None, workers: Optional[int] = None, progress: bool = True,
                margin: Optional[float] = None, tile_points: Optional[int] = None,
                tmpdir: Optional[str] = None, parts: Optional[int] = None,
                **detect_params: Any) -> TiledDetection:
    """Detect fruit in a scan of any size, in spatial tiles, within a memory budget per process.

    Args:
        path: the scan: binary PLY, binary PCD, LAS/LAZ are streamed (any size); other
            formats :func:`fruitcluster.io.read_cloud` reads are read whole when that fits.
        max_memory: peak resident memory allowed to every process (this one and each
            worker): bytes, or text such as ``"512M"``, ``"4G"`` (K/M/G = 2^10/2^20/2^30).
        client: None (the tiles run in this process, or on a LocalCluster with ``workers``),
            a Dask scheduler address (``"tcp://host:8786"``) or a ``distributed.Client``.
            Workers read the scan and the temporary files themselves: they must see both paths.
        workers: run on a Dask LocalCluster of this many worker processes (each limited to
            ``max_memory``); needs the ``batch`` extra.
        progress: show tqdm progress bars on stderr (reading, and per tile).
        margin: the tiles' overlap on each side (metres); default :func:`default_margin`
            (the largest fruit, 0.25 m, plus the clustering reach). Fruits longer than
            ``margin`` minus the reach may be reported twice or cut near tile edges.
        tile_points: at most this many points per tile (default: what the budget allows);
            a small value forces many tiles (tests).
        tmpdir: where the temporary directory is made (default: the system's temp dir).
        parts: ranges the scan is read in (default: one per 4e6 points, at least 4 per Dask
            worker; each is a task and a step of the progress bar).
        **detect_params: :func:`fruitcluster.detect` parameters (``delta``, ``voxel_size``,
            ``ra`` ...; ``method="ransac"`` is not available here).

    Returns:
        :class:`TiledDetection`.

    Raises:
        MemoryBudgetError: ``max_memory`` is too small (before the scan is read when the fixed
            costs exceed it, else before any tile is detected).
        CloudReadError: a missing or malformed scan; ValueError / TypeError: bad parameters
            (NaN/inf coordinates without ``drop_invalid=True``, as :func:`fruitcluster.detect`).
        ImportError: ``workers`` / ``client`` without dask.distributed, LAS without laspy.
    """
    from .io.stream import bytes_per_point, open_source

    t_start = time.perf_counter()
    budget_total = parse_size(max_memory)
    params = _check_params(detect_params)
    from . import _checks

    fe = params.front_end
    delta, vs, kk, alpha = fe.delta, fe.voxel_size, fe.k, fe.alpha
    two_sided, drop_invalid = fe.two_sided, fe.drop_invalid
    mg = DEFAULT_FRUIT_SIZE + _reach(params) if margin is None else \
        _checks.real(margin, "margin", positive=True)
    if workers is not None and client is not None:
        raise ValueError("give either workers (a local Dask cluster) or client, not both")
    if workers is not None and (isinstance(workers, bool) or int(workers) < 1):
        raise ValueError(f"workers: must be at least 1, got {workers!r}")
    if tile_points is not None and int(tile_points) < 1:
        raise ValueError(f"tile_points: must be at least 1, got {tile_points!r}")
    src = open_source(path)  # the header only: a missing or malformed file fails here

    runner: _Runner = _Runner(budget_total) if workers is None and client is None else \
        _DaskRunner(budget_total, workers, client)
    tmp = None
    timings: Dict[str, float] = {}
    try:
        budget = runner.budget
        if budget.tile_points() < MIN_TILE_POINTS:
            need = budget.base + (8 << 20) + MIN_TILE_POINTS * BYTES_PER_TILE_POINT
            need = int(need * 16 / 15) + 1
            raise MemoryBudgetError(
                f"max_memory {_size_text(budget.total)} is too small: a process holds about "
                f"{_mib(budget.base)} before any tile and the smallest useful tile "
                f"({MIN_TILE_POINTS} points) needs {_mib(MIN_TILE_POINTS * BYTES_PER_TILE_POINT)} "
                f"more; give at least {_size_text(need)}")
        if not src.streamed and budget.base + budget.reserve + src.read_bytes > budget.total:
            raise MemoryBudgetError(
                f"{src.path}: {src.fmt} cannot be read in parts, and reading it whole needs "
                f"about {_mib(src.read_bytes)}, more than max_memory {_size_text(budget.total)} "
                f"allows; convert it to binary PLY (fruitcluster convert) or give at least "
                f"{_size_text(budget.base + budget.reserve + src.read_bytes)}")
        cap = budget.tile_points() if tile_points is None else min(int(tile_points),
                                                                   budget.tile_points())
        chunk = budget.chunk_points(bytes_per_point(src))
        tmp = tempfile.mkdtemp(prefix="fruitcluster-tiles-", dir=tmpdir)

        # 1. read and filter
        t0 = time.perf_counter()
        if src.streamed and src.n_points > 0:
            # ranges of about _PART_POINTS points (progress), at least 4 per worker (balance)
            nparts = parts if parts is not None else \
                min(_MAX_PARTS, max(4 * runner.workers, -(-src.n_points // _PART_POINTS)))
            nparts = max(1, min(int(nparts), -(-src.n_points // 4096)))
            cuts = [src.n_points * i // nparts for i in range(nparts + 1)]
            ranges: List[Tuple[int, Optional[int]]] = [(cuts[i], cuts[i + 1]) for i in range(nparts)]
        else:
            ranges = [(0, None)]
        fruit_files = [os.path.join(tmp, f"fruit-{i:04d}.bin") for i in range(len(ranges))]
        sizes = [(b if b is not None else 1) - a for a, b in ranges]
        bar = _bar(progress, sum(sizes), "read", "pt")
        try:
            stats: List[_PartStats] = runner.map(
                _read_part, [(src, a, b, fruit_files[i], delta, chunk)
                             for i, (a, b) in enumerate(ranges)], bar, sizes)
        finally:
            if bar is not None:
                bar.close()
        n_total = sum(s.n for s in stats)
        nonfinite = sum(s.nonfinite for s in stats)
        if nonfinite and not drop_invalid:
            first = next(s for s in stats if s.first_bad >= 0)
            raise ValueError(
                f"xyz: coordinates must be finite; {nonfinite} of {n_total} rows contain NaN or "
                f"inf (first: row {first.first_bad} = {list(first.first_bad_value)}); pass "
                f"drop_invalid=True to detect() to drop them")
        cmax = max([s.colour_max for s in stats] + [-math.inf])
        use_b = src.colour_limit is not None and cmax > src.colour_limit
        lo = np.min([s.lo for s in stats], axis=0)
        hi = np.max([s.hi for s in stats], axis=0)
        timings["read"] = time.perf_counter() - t0

        # 2. plan
        t0 = time.perf_counter()
        unit = vs if vs is not None else 0.004
        n_cand = sum(s.fruit for s in stats)
        tiles_info: List[Dict[str, Any]] = []
        det_rows: List[Dict[str, Any]] = []
        knn_stats: List[_KnnStats] = []
        n_fruit = 0
        axes: Tuple[int, int] = (0, 1)
        if n_cand:
            span = hi - lo
            longest = sorted(range(3), key=lambda a: (-span[a], a))[:2]
            axes = (min(longest), max(longest))
            lattice = _Lattice(unit, axes)
            kmin = (int(math.floor(lo[axes[0]] / unit)), int(math.floor(lo[axes[1]] / unit)))
            kmax = (int(math.floor(hi[axes[0]] / unit)), int(math.floor(hi[axes[1]] / unit)))
            margin_keys = int(math.ceil(mg / unit)) + 1
            g_min = max(1, margin_keys // 4)
            g = tuple(max(g_min, -(-(kmax[i] - kmin[i] + 1) // _MAX_CELLS)) for i in range(2))
            nc = tuple(-(-(kmax[i] - kmin[i] + 1) // g[i]) for i in range(2))
            grid = _Grid(lattice, kmin, (int(g[0]), int(g[1])), (int(nc[0]), int(nc[1])))
            hist = np.zeros(grid.n[0] * grid.n[1], dtype=np.int64)
            for (cells, counts, total) in runner.map(
                    _histogram_part, [(fruit_files[i], stats[i].fruit, grid, use_b, delta, chunk)
                                      for i in range(len(ranges))]):
                hist[cells] += counts
                n_fruit += int(total)
            # on workers, at least two tiles per worker (when the budget does not already ask
            # for more), so that they share the work
            target = -(-n_fruit // (2 * runner.workers)) if tile_points is None and \
                runner.workers > 1 else None
            try:
                rects, _ = _plan_tiles(hist, grid, margin_keys, cap, target)
            except MemoryBudgetError as exc:
                ext = int(exc.args[1])
                need = budget.base + budget.reserve + ext * BYTES_PER_TILE_POINT
                hint = (f"; give max_memory at least {_size_text(need * 16 / 15)}"
                        if tile_points is None or cap == budget.tile_points() else
                        "; raise tile_points")
                raise MemoryBudgetError(f"max_memory {_size_text(budget.total)} is too small "
                                        f"for this scan: {exc.args[0]}{hint}") from None
            tiles = _tiles_from_cells(rects, grid, margin_keys)
            timings["plan"] = time.perf_counter() - t0

            # 3. bucket
            t0 = time.perf_counter()
            written = runner.map(_bucket_part, [
                (fruit_files[i], stats[i].fruit, i, grid, tiles, use_b, delta, chunk, tmp)
                for i in range(len(ranges))])
            for f in fruit_files:
                os.unlink(f)
            per_tile = np.vstack(written)  # (parts, T)
            tasks: List[_TileTask] = []
            for ti in range(tiles.core.shape[0]):
                prts = tuple((_tile_file(tmp, ti, p), int(per_tile[p, ti]))
                             for p in range(per_tile.shape[0]) if per_tile[p, ti] > 0)
                if prts:
                    c = tiles.core[ti]
                    tasks.append(_TileTask(ti, prts, (int(c[0]), int(c[1]), int(c[2]), int(c[3])),
                                           lattice, _voxel_file(tmp, ti)))
            timings["bucket"] = time.perf_counter() - t0

            # 4. k-NN per tile, global mu and sigma
            t0 = time.perf_counter()
            bar = _bar(progress, len(tasks), "tiles: k-NN", "tile")
            try:
                knn_stats = runner.map(_tile_knn, [(t, vs, kk, alpha is not None, mg)
                                                   for t in tasks], bar)
            finally:
                if bar is not None:
                    bar.close()
            rule: Optional[Tuple[float, float, bool]] = None
            if alpha is not None:
                mu, sigma = _combine(knn_stats)
                rule = (mu - alpha * sigma, mu + alpha * sigma, two_sided)
            timings["knn"] = time.perf_counter() - t0

            # 5. detect per tile
            t0 = time.perf_counter()
            p2 = params.replace(voxel_size=None, alpha=None, drop_invalid=False)
            bar = _bar(progress, len(tasks), "tiles: detect", "tile")
            try:
                n_vox = sum(st.owned for st in knn_stats)
                det_rows = runner.map(_tile_detect, [
                    (t, rule, alpha is not None and st.voxels <= kk and n_vox > st.voxels, p2)
                    for t, st in zip(tasks, knn_stats)], bar)
            finally:
                if bar is not None:
                    bar.close()
            timings["detect"] = time.perf_counter() - t0
            for t, st, row in zip(tasks, knn_stats, det_rows):
                u0, u1, v0, v1 = t.core
                tiles_info.append({
                    "tile": t.index,
                    "core": [None if abs(x) >= _BIG else x * unit for x in (u0, u1, v0, v1)],
                    "points": st.points, "voxels": st.voxels, "owned_voxels": st.owned,
                    "detections": int(row["centers"].shape[0])})
        peaks = runner.peaks()
    finally:
        runner.close()
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)

    centers = np.concatenate([r["centers"] for r in det_rows]) if det_rows else np.zeros((0, 3))
    pot = np.concatenate([r["potentials"] for r in det_rows]) if det_rows else np.zeros(0)
    order = np.lexsort((centers[:, 2], centers[:, 1], centers[:, 0], -pot))
    centers, pot = centers[order], pot[order]
    fruits: Optional[FruitModels] = None
    if params.refine:
        if det_rows and all(r["fruits"] is not None for r in det_rows):
            cols = {name: np.concatenate([r["fruits"][name] for r in det_rows])[order]
                    for name in det_rows[0]["fruits"]}
            fruits = FruitModels(**cols)
        elif not det_rows:
            fruits = FruitModels(centers=np.zeros((0, 3)), radii=np.zeros(0),
                                 n_points=np.zeros(0, np.int64), paper_centers=np.zeros((0, 3)))
    counts = {"input": n_total, "valid": n_total - nonfinite, "fruit": n_fruit,
              "voxels": sum(s.owned for s in knn_stats),
              "inliers": sum(int(r["inliers"]) for r in det_rows),
              "detections": int(centers.shape[0]), "tiles": len(tiles_info),
              "far_voxels": sum(s.far for s in knn_stats)}
    used = params.as_dict()
    used.update(max_memory=budget_total, margin=mg, axes=list(axes), workers=runner.workers,
                tile_points=cap)
    timings["total"] = time.perf_counter() - t_start
    return TiledDetection(centers=centers, potentials=pot, fruits=fruits, counts=counts,
                          timings=timings, params=used, peak_rss=peaks, tiles=tiles_info,
                          source=src.path)
