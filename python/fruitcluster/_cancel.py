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
have not started and lets the scheduler drop the running ones' results.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from typing import Any, Iterable, Iterator, Optional

from . import _native

__all__ = ["Cancelled", "EXIT_INTERRUPTED", "cancel", "cancelled", "check", "reset",
           "sigint_cancels", "cancel_dask"]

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


def _on_sigint(signum: int, frame: Any) -> None:
    cancel()
    raise KeyboardInterrupt


@contextlib.contextmanager
def sigint_cancels() -> Iterator[None]:
    """While inside, Ctrl-C (SIGINT) calls :func:`cancel` and raises :class:`KeyboardInterrupt`
    in the main thread. Outside the main thread it only resets on exit (signals cannot be
    handled there). Nested uses are fine; the outermost exit restores the previous handler and
    calls :func:`reset`."""
    global _scopes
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
            reset()


def cancel_dask(client: Any, futures: Iterable[Any]) -> None:
    """Cancel Dask futures (pending ones never start; running ones' results are dropped),
    ignoring a client that is already closing."""
    items = list(futures)
    if not items:
        return
    try:
        client.cancel(items, force=True)
    except Exception:  # a closed or closing client: nothing left to cancel
        pass
