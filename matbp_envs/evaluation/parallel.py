"""Calls run in joblib worker processes, results in call order.

Worker processes (loky, multiprocessing) do not outlive the process that started them: an
exception in it (KeyboardInterrupt included, or SIGTERM turned into one by the caller) ends them
before it propagates, and when it dies without a word (SIGKILL) the kernel ends them (Linux;
elsewhere they see it within ``PARENT_POLL`` seconds); one still starting up exits once started.
Workers ignore SIGINT: a Ctrl-C at a terminal reaches the whole process group, and it is the
parent that stops the sweep.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import sys
import threading
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
from typing import Any

__all__ = ["run_calls", "stop_workers", "kill_workers", "PARENT_POLL"]

Call = tuple[Callable[..., Any], tuple, dict]

PARENT_POLL = 0.2  # seconds between a worker's checks that its parent is alive
PR_SET_PDEATHSIG = 1  # from <linux/prctl.h>


def _watch_parent(parent: int) -> None:
    while True:
        time.sleep(PARENT_POLL)
        if os.getppid() != parent:  # re-parented: the sweep's process is gone
            os._exit(1)


def _init_worker(parent: int) -> None:
    """First thing in a worker process: ignore SIGINT, and exit when ``parent`` does."""
    if sys.platform.startswith("linux"):
        try:  # the kernel kills this process when its parent dies: no polling, no GIL needed
            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent:  # the parent died while this worker started
        os._exit(1)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # elsewhere (and should the parent thread that spawned this worker end first): poll
    threading.Thread(target=_watch_parent, args=(parent,), daemon=True, name="matbp-parent-watch").start()


def kill_workers(timeout: float = 10.0) -> None:
    """SIGKILL the loky worker processes this process started, and reap them. Takes no lock:
    safe in a signal handler, wherever the main thread was.

    Killed here rather than left to loky, whose own kill runs ``pgrep`` for each worker (without
    psutil) and, should a second Ctrl-C end that ``pgrep``, leaves the worker running and the
    interpreter's exit waiting for it.
    """
    import multiprocessing

    workers = [p for p in multiprocessing.active_children() if type(p).__name__ == "LokyProcess"]
    for p in workers:
        try:
            os.kill(p.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    for p in workers:
        p.join(timeout)


def stop_workers() -> None:
    """:func:`kill_workers`, then loky's reusable executor shut down (a new one is made when
    next asked)."""
    kill_workers()
    try:
        from joblib.externals.loky import reusable_executor
    except ImportError:  # pragma: no cover - joblib without loky
        return
    executor = getattr(reusable_executor, "_executor", None)
    if executor is not None:  # waited for: loky then frees its queues' semaphores itself
        executor.shutdown(wait=True, kill_workers=True)


@contextlib.contextmanager
def _sigint_ignored():
    """SIGINT ignored while worker processes start, so that they inherit it ignored: a Ctrl-C
    before their initializer runs must not end them with a traceback (main thread only; a
    Ctrl-C in these few milliseconds is lost)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def run_calls(calls: Sequence[Call], workers: int = 1, parallel_backend: str = "loky") -> Iterator[Any]:
    """Results of ``fn(*args, **kwargs)`` for every ``(fn, args, kwargs)`` of ``calls``, in order.

    Streamed: each result is yielded as soon as it and those before it are done. One worker on
    joblib's default backend (``parallel_backend``) runs in this process; results never depend on
    ``workers`` as long as each call draws only from its own seeds. The Ray backend has no generator output
    (``return_as="generator"`` raises), so it runs chunks of ``2 * workers`` calls. On any
    exception (KeyboardInterrupt included) the workers are ended before it propagates.
    """
    if workers == 1 and parallel_backend == "loky":
        yield from (fn(*args, **kwargs) for fn, args, kwargs in calls)
        return
    from joblib import Parallel, delayed

    jobs = [delayed(fn)(*args, **kwargs) for fn, args, kwargs in calls]
    # worker processes of these backends are children of this one
    init = (
        dict(initializer=_init_worker, initargs=(os.getpid(),))
        if parallel_backend in ("loky", "multiprocessing")
        else {}
    )
    if parallel_backend == "ray":
        from ray.util.joblib import register_ray

        register_ray()
        step = max(1, 2 * workers)
        with Parallel(n_jobs=workers, backend=parallel_backend) as parallel:
            for i in range(0, len(jobs), step):
                yield from parallel(jobs[i : i + step])
        return
    with _sigint_ignored():  # the workers start here, inside joblib's first dispatch
        results = Parallel(n_jobs=workers, backend=parallel_backend, return_as="generator", **init)(jobs)
    try:
        for r in results:  # noqa: UP028 (``yield from`` would hand a close to joblib before us)
            yield r
    except BaseException:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # joblib's note that the cancelled tasks were cancelled
            results.close()
        if parallel_backend == "loky":
            stop_workers()
        raise
