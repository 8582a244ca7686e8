"""Timing one cell: the implementations of a kernel at one size, alternated round by round."""

from __future__ import annotations

import gc
import statistics
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Optional

from .scenes import Scene


@dataclass
class Impl:
    """One timed implementation in a cell: a closure that does the whole call."""

    name: str
    role: str                      # "project" or "peer"
    fn: Callable[[], Any]
    check: Optional[Callable[[Any], Any]] = None   # summary of the result, recorded once


@dataclass
class Case:
    """A kernel benchmarked at several sizes."""

    kernel: str
    sizes: list[int]
    setup: Callable[[Scene, int], list[Impl]]
    exponent: float = 1.0          # time ~ N^exponent, for predicting whether a peer fits
    reference: Optional[str] = None  # the peer the target is stated against
    notes: list[str] = field(default_factory=list)


def _timed(fn: Callable[[], Any]) -> tuple[float, Any]:
    gc.collect()
    gc.disable()
    try:
        t0 = time.perf_counter()
        res = fn()
        return time.perf_counter() - t0, res
    finally:
        gc.enable()


def run_cell(impls: list[Impl], budget: float, max_rounds: int, min_rounds: int,
             cap: float = float("inf")) -> dict[str, Any]:
    """Alternate the implementations (order reversed every other round) until the budget
    (seconds of wall time) is spent and min_rounds are done, or max_rounds are done.
    When one round takes long, min_rounds drops so that the cell stays within about
    `cap` seconds (never below 1 round)."""
    times: dict[str, list[float]] = {im.name: [] for im in impls}
    checks: dict[str, Any] = {}
    failed: dict[str, str] = {}
    t_warm = time.perf_counter()
    for im in impls:                              # one untimed warm-up when cheap
        try:
            dt, res = _timed(im.fn)
        except Exception as e:  # noqa: BLE001 - a failing peer is reported, not fatal
            failed[im.name] = f"{type(e).__name__}: {e}"[:300]
            continue
        if im.check is not None:
            checks[im.name] = im.check(res)
        del res
        if dt > 2.0:                              # too slow to waste: keep it as round 0
            times[im.name].append(dt)
    impls = [im for im in impls if im.name not in failed]
    w = time.perf_counter() - t_warm
    if w > budget:                                # one round already exceeds the budget
        min_rounds = max(1, min(min_rounds, int(cap // w)))
    # the budget counts the warm-up when warm-ups stand in for the first round
    t_start = t_warm if any(times.values()) else time.perf_counter()
    rounds = 0
    while rounds < max_rounds:
        order = impls if rounds % 2 == 0 else impls[::-1]
        for im in order:
            if len(times[im.name]) > rounds:      # kept warm-up stands in for this round
                continue
            dt, res = _timed(im.fn)
            del res
            times[im.name].append(dt)
        rounds += 1
        if rounds >= min_rounds and time.perf_counter() - t_start > budget:
            break
    cell: dict[str, Any] = {"rounds": rounds, "impls": {}, "failed": failed}
    projects = [im for im in impls if im.role == "project"]
    for im in impls:
        ts = times[im.name]
        cell["impls"][im.name] = {"role": im.role, "times_s": ts,
                                  "median_s": statistics.median(ts), "min_s": min(ts),
                                  "check": checks.get(im.name)}
    # per-round ratios project / peer for every (project variant, peer) pair
    ratios: dict[str, dict[str, float]] = {}
    for pj in projects:
        for pe in impls:
            if pe.role != "peer":
                continue
            a, b = times[pj.name], times[pe.name]
            m = min(len(a), len(b))
            rr = [a[i] / b[i] for i in range(m)]
            ratios.setdefault(pj.name, {})[pe.name] = statistics.median(rr)
    cell["ratio_project_over_peer"] = ratios
    return cell
