"""Run one function in a forked child process while the parent goes on with its own work.

Why: the correspondence fit's first pose stage runs twice from the same start, with and
without the silhouette term (:attr:`ahs.fit.correspondence.CorrespondenceConfig.pose_hypotheses`),
and the initialisation refines many rigid hypotheses.  The pieces are independent and
single-threaded Python and SciPy for most of their time (the fitter kept one of two
cores busy), so half of them run in a child process, one core each.

Fork, not spawn: the child shares the parent's model, data and caches without pickling
them, and starts at once.  It runs only NumPy, SciPy and libigl code and leaves through
``os._exit`` (multiprocessing's fork start), so the parent's Mitsuba / Dr.Jit state (its
thread pool) is neither used nor torn down in the child.  Both sides hold BLAS to one
thread while they run side by side (threadpoolctl), so two processes do not share two
cores four ways.

Where fork is unavailable (Windows), only one core is usable, the process may not have
children (a daemonic worker, e.g. Dask's) or the work is already spread over the cores
(:func:`shared_cores`: the study runner's workers, unless a task runs alone), :func:`start`
returns None and the caller runs the work itself; when the child fails (an exception, or
it died), :meth:`Forked.result` raises :class:`ChildFailed` and the caller may do the
same.  On Linux the child is killed with its parent (``PR_SET_PDEATHSIG``): a fit stopped
by ``kill -9`` leaves no orphan computing on.  :func:`side_by_side` and
:func:`split_map` wrap this for callers.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import threading
import traceback
from collections.abc import Iterator
from typing import Any, Callable

__all__ = ["ChildFailed", "Forked", "allowed", "shared_cores", "side_by_side", "split_map", "start",
           "usable_cores"]

_SHARED = 0  # tasks running in :func:`shared_cores` scopes of this process
_LOCK = threading.Lock()


def allowed() -> bool:
    """Whether :func:`start` may fork in this process now: no :func:`shared_cores`
    scope is open."""
    return _SHARED == 0


@contextlib.contextmanager
def shared_cores(shared: bool = True) -> Iterator[None]:
    """A scope in which this process shares the cores with other work (``shared``
    True): no forking while any such scope is open, in any thread.  The study runner's
    workers run every task that does not run alone in one."""
    global _SHARED
    if not shared:
        yield
        return
    with _LOCK:
        _SHARED += 1
    try:
        yield
    finally:
        with _LOCK:
            _SHARED -= 1


class ChildFailed(RuntimeError):
    """The child raised (the message is its traceback) or died without a result."""


def usable_cores() -> int:
    """CPU cores this process may run on (its affinity mask where the OS has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


class Forked:
    """A running child; :meth:`result` waits for its return value, :meth:`cancel` stops it."""

    def __init__(self, proc: Any, conn: Any):
        self._proc, self._conn = proc, conn

    def result(self) -> Any:
        """The function's return value (blocks until the child sends it).

        Raises:
            ChildFailed: the function raised in the child, or the child died.
        """
        try:
            ok, payload = self._conn.recv()
        except (EOFError, OSError):
            self._proc.join()
            raise ChildFailed(f"the child process died (exit code {self._proc.exitcode})") from None
        finally:
            self._conn.close()
        self._proc.join()
        if not ok:
            raise ChildFailed(payload)
        return payload

    def cancel(self) -> None:
        """Stop the child if it still runs (idempotent)."""
        if self._proc.is_alive():
            self._proc.kill()
        self._proc.join()
        self._conn.close()


def _die_with_parent() -> None:
    try:
        import ctypes
        import signal

        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL))  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):  # not Linux: the parent's cancel() is all there is
        pass


def _child(conn: Any, fn: Callable[..., Any], args: tuple[Any, ...], parent: int) -> None:
    from threadpoolctl import threadpool_limits

    global _SHARED
    _die_with_parent()
    if os.getppid() != parent:  # the parent died before the line above took effect
        os._exit(1)
    _SHARED += 1  # this child has one core: nothing it runs forks again

    try:
        with threadpool_limits(1):
            out = fn(*args)
        conn.send((True, out))
    except BaseException as e:  # noqa: BLE001 - everything goes back to the parent
        try:
            conn.send((False, "".join(traceback.format_exception(e)).rstrip()))
        except Exception:  # noqa: BLE001 - the parent is gone or the payload does not pickle
            pass
    finally:
        conn.close()


def start(fn: Callable[..., Any], *args: Any) -> Forked | None:
    """Run ``fn(*args)`` in a forked child; None where that cannot help (see the module).

    ``fn`` and its result must be picklable only as far as the result goes: the
    function itself is inherited through fork.  The caller should call
    :meth:`Forked.result` (or :meth:`Forked.cancel` when it stops early).
    """
    if not allowed() or usable_cores() < 2 or "fork" not in mp.get_all_start_methods():
        return None
    if mp.current_process().daemon:  # multiprocessing forbids children here
        return None
    ctx = mp.get_context("fork")
    r, w = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_child, args=(w, fn, args, os.getpid()), daemon=True)
    try:
        proc.start()
    except (OSError, AssertionError):  # out of processes or memory; not allowed
        r.close()
        w.close()
        return None
    w.close()
    return Forked(proc, r)


def side_by_side(here: Callable[[], Any], there: Callable[..., Any], *args: Any) -> tuple[Any, Any, bool]:
    """``here()`` in this process while ``there(*args)`` runs in a forked child.

    Both hold BLAS to one thread while they overlap, and neither forks again (each
    has one core; a :class:`ahs.fit.energy.Problem` evaluated inside one of the pose
    stage's two runs does not split its frames).  Returns ``(here's value,
    there's value, True)``, or ``(here's value, None, False)`` when no child could
    help (:func:`start` declined) or it failed: the caller then runs ``there`` itself,
    with whatever arguments a run after ``here`` needs.  The child is stopped if
    ``here`` raises (Ctrl-C included).
    """
    from threadpoolctl import threadpool_limits

    child = start(there, *args)
    if child is None:
        return here(), None, False
    try:
        with threadpool_limits(1), shared_cores():  # here() has one core: no nested fork
            a = here()
        try:
            b, ok = child.result(), True
        except ChildFailed:
            b, ok = None, False
        child = None
    finally:
        if child is not None:
            child.cancel()
    return a, b, ok


def split_map(fn: Callable[[Any], Any], items: list[Any]) -> list[Any]:
    """``[fn(x) for x in items]``, the second half in a forked child where one can help
    (:func:`side_by_side`; all here otherwise)."""
    def run(part: list[Any]) -> list[Any]:
        return [fn(x) for x in part]

    if len(items) < 2:
        return run(items)
    half = (len(items) + 1) // 2
    first, second, ok = side_by_side(lambda: run(items[:half]), run, items[half:])
    return first + (second if ok else run(items[half:]))
