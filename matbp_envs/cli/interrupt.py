"""Ctrl-C and SIGTERM during a sweep: one line on stderr saying how to resume, exit 130 or 143.

The sweep's worker processes are ended on the way out (see
:mod:`matbp_envs.evaluation.parallel`); the runs finished before the signal are in the results
store, so the same command run again resumes.
"""

from __future__ import annotations

import signal
import sys
import threading
from collections.abc import Callable

__all__ = ["Terminated", "run_interruptible", "EXIT_INTERRUPTED", "EXIT_TERMINATED"]

EXIT_INTERRUPTED = 128 + signal.SIGINT  # 130, as a shell reports a Ctrl-C
EXIT_TERMINATED = 128 + signal.SIGTERM  # 143


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread so that it unwinds as a Ctrl-C does."""


def _raise_terminated(signum, frame):
    raise Terminated()


def run_interruptible(prog: str, work: Callable[[], int], resume: str) -> int:
    """``work()``'s exit status; on Ctrl-C or SIGTERM, ``"PROG: interrupted; RESUME"`` on stderr
    and 130 (Ctrl-C) or 143 (SIGTERM)."""
    main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _raise_terminated) if main else None
    previous_int = signal.getsignal(signal.SIGINT)
    try:
        return work()
    except KeyboardInterrupt as exc:
        if main:
            signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C must not cut the line short
        terminated = isinstance(exc, Terminated)
        sys.stdout.flush()
        print(f"{prog}: {'terminated' if terminated else 'interrupted'}; {resume}", file=sys.stderr, flush=True)
        return EXIT_TERMINATED if terminated else EXIT_INTERRUPTED
    finally:
        if main:
            signal.signal(signal.SIGTERM, previous)
            signal.signal(signal.SIGINT, previous_int)
