"""Calls run in joblib worker processes, results in call order."""

from __future__ import annotations

from typing import Any, Callable, Iterator, Sequence

__all__ = ["run_calls"]

Call = tuple[Callable[..., Any], tuple, dict]


def run_calls(calls: Sequence[Call], workers: int = 1, backend: str = "loky") -> Iterator[Any]:
    """Results of ``fn(*args, **kwargs)`` for every ``(fn, args, kwargs)`` of ``calls``, in order.

    Streamed: each result is yielded as soon as it and those before it are done. One worker on
    the default backend runs in this process; results never depend on ``workers`` as long as each
    call draws only from its own seeds. The Ray backend has no generator output
    (``return_as="generator"`` raises), so it runs chunks of ``2 * workers`` calls.
    """
    if workers == 1 and backend == "loky":
        yield from (fn(*args, **kwargs) for fn, args, kwargs in calls)
        return
    from joblib import Parallel, delayed

    if backend != "ray":
        yield from Parallel(n_jobs=workers, backend=backend, return_as="generator")(
            delayed(fn)(*args, **kwargs) for fn, args, kwargs in calls)
        return
    step = max(1, 2 * workers)
    with Parallel(n_jobs=workers, backend=backend) as parallel:
        for i in range(0, len(calls), step):
            yield from parallel(delayed(fn)(*args, **kwargs) for fn, args, kwargs in calls[i:i + step])
