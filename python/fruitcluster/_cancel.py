"""Cancellation shared by the command line, :func:`fruitcluster.batch` and tiled runs.

Only the main thread of a process sees SIGINT (Ctrl-C), but the work runs in many places: the
Rust kernels (on rayon's threads, called from any Python thread), Python threads of a
``ThreadPoolExecutor``, Dask worker processes. One process-wide *cancelled* state ties them
together:

* :func:`cancel` marks the process cancelled. Every native kernel call that is running, in any
  thread, stops at its next interrupt check and raises :class:`KeyboardInterrupt`; every kernel
  call started later raises it at once, and :func:`check` raises :class:`Cancelled` -- until
  :func:`reset`.
* :func:`sigint_cancels` (a context manager for the main thread) makes Ctrl-C call
  :func:`cancel` and raise :class:`KeyboardInterrupt` in the main thread, so a front end that
  waits on threads or on Dask futures wakes up, cancels the rest (:func:`cancel_dask`) and exits
  with status 130 (:data:`EXIT_INTERRUPTED`). Leaving it restores the previous handler and
  resets the state.
* Work loops (files of a batch, tiles, stages of a scan) call :func:`check` between units, so
  nothing new starts after a cancel.

The state is a flag in the native module (an atomic the kernels read without the GIL), mirrored
here; there is one per process, as there is one SIGINT per process. A Dask worker process has
its own: cancelling a batch cancels its futures (:func:`cancel_dask`), which stops the tasks that
have not started and lets the scheduler drop the running ones' results; on a cluster made for
the run it also cancels every worker process, so that their running kernels stop too and the
cluster closes at once.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from typing import Any, Iterable, Iterator, Optional

from . import _native

__all__ = ["Cancelled", "EXIT_INTERRUPTED", "cancel", "cancelled", "check", "reset",
           "sigint_cancels", "cancel_dask", "WORKER_PRELOAD", "dask_setup", "INTERRUPTED",
           "dask_task", "task_result"]

#: The exit status of a command stopped by Ctrl-C (128 + SIGINT), as shells report it.
EXIT_INTERRUPTED = 130


class Cancelled(KeyboardInterrupt):
    """Raised by :func:`check` (and so by the front ends' work loops) after :func:`cancel`."""


_lock = threading.Lock()
_scopes = 0


def cancel() -> None:
    """Mark the process cancelled: running kernels stop at their next check (well within a
    second), later ones and :func:`check` raise until :func:`reset`. Safe from any thread and
    from a signal handler."""
    _native.set_cancelled(True)


def cancelled() -> bool:
    """True after :func:`cancel` until :func:`reset`."""
    return bool(_native.is_cancelled())


def reset() -> None:
    """Clear the cancelled state (call once every cancelled unit of work has stopped)."""
    _native.set_cancelled(False)


def check() -> None:
    """Raise :class:`Cancelled` if the process is cancelled; call between units of work."""
    if _native.is_cancelled():
        raise Cancelled("interrupted")


_raised = False  # KeyboardInterrupt raised by _on_sigint in the current scope


def _on_sigint(signum: int, frame: Any) -> None:
    # Only the first Ctrl-C raises: later ones (pressed twice, or one reaching both a process
    # group and a forwarding parent) would otherwise land inside the cleanup that the first
    # one started (cancelling tasks, closing a cluster) and break it off half-way.
    global _raised
    cancel()
    if not _raised:
        _raised = True
        raise KeyboardInterrupt


@contextlib.contextmanager
def sigint_cancels() -> Iterator[None]:
    """While inside, Ctrl-C (SIGINT) calls :func:`cancel` and raises :class:`KeyboardInterrupt`
    in the main thread (once: a repeated Ctrl-C only cancels again, so that it cannot break off
    the cleanup the first one started). Outside the main thread it only resets on exit (signals
    cannot be handled there). Nested uses are fine; the outermost exit restores the previous
    handler and calls :func:`reset`."""
    global _scopes, _raised
    main = threading.current_thread() is threading.main_thread()
    previous: Optional[Any] = None
    if main:
        previous = signal.signal(signal.SIGINT, _on_sigint)
    with _lock:
        _scopes += 1
    try:
        yield
    finally:
        if main and previous is not None:
            signal.signal(signal.SIGINT, previous)
        with _lock:
            _scopes -= 1
            last = _scopes == 0
        if last:
            _raised = False
            reset()


def cancel_dask(client: Any, futures: Iterable[Any], *, workers: bool = False) -> None:
    """Cancel Dask futures (pending ones never start; running ones' results are dropped),
    ignoring a client that is already closing.

    With ``workers=True`` every worker process of the client's cluster is also marked cancelled
    (:func:`cancel` run on each), so a kernel running there stops at its next check and the
    worker can close at once instead of finishing the task (a Nanny waits 4 s for a busy worker
    before it kills it). This leaves those workers cancelled for good: only for a cluster made
    for the run and closed right after, never for a shared one."""
    if workers:  # first: the running kernels stop while the futures are being cancelled
        try:
            client.run(cancel)
        except Exception:  # a worker that went away or a closing client
            pass
    items = list(futures)
    if items:
        try:
            client.cancel(items, force=True)
        except Exception:  # a closed or closing client: nothing left to cancel
            pass


#: What :func:`dask_task` returns when the task's kernels were cancelled.
INTERRUPTED = "fruitcluster: interrupted"


def dask_task(fn: Any, *args: Any) -> Any:
    """Run ``fn(*args)`` as a Dask task: its result, or :data:`INTERRUPTED` when its kernels were
    cancelled (:func:`cancel_dask`). A KeyboardInterrupt raised out of a task would go through
    Dask's task runner and take the worker's event loop down with a traceback (and an error
    would be logged); :func:`task_result` turns the marker back into KeyboardInterrupt."""
    try:
        return fn(*args)
    except KeyboardInterrupt:
        return INTERRUPTED


def task_result(value: Any) -> Any:
    """``value`` (a :func:`dask_task` result), or KeyboardInterrupt when it is the marker."""
    if isinstance(value, str) and value == INTERRUPTED:
        raise KeyboardInterrupt("interrupted")
    return value


#: The Dask worker preload (``LocalCluster(preload=[WORKER_PRELOAD])``) of the clusters that
#: fruitcluster makes: see :func:`dask_setup`.
WORKER_PRELOAD = __name__


def dask_setup(worker: Any) -> None:
    """Dask's preload hook, run in each worker as it starts: a worker *process* ignores SIGINT.

    Ctrl-C in a terminal reaches the whole foreground process group, the worker processes of a
    local cluster included; left alone, each would die with a KeyboardInterrupt traceback (and
    its Nanny start another). The process that made the cluster handles Ctrl-C once for all:
    it cancels the tasks and the workers' kernels (:func:`cancel_dask`) and closes the cluster.
    A worker thread (``processes=False``) shares that process's handler and is left alone."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)
