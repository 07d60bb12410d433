"""Ctrl-C and SIGTERM during a sweep: one line on stderr saying how to resume, exit 130 or 143.

The first signal kills the sweep's worker processes at once (see
:mod:`matbp_envs.evaluation.parallel`) and unwinds as a KeyboardInterrupt; later ones are ignored
until the process has exited. The runs finished before the signal are in the results store, so the
same command run again resumes.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
from collections.abc import Callable

from matbp_envs.evaluation.parallel import kill_workers

__all__ = ["Terminated", "run_interruptible", "EXIT_INTERRUPTED", "EXIT_TERMINATED"]

EXIT_INTERRUPTED = 128 + signal.SIGINT  # 130, as a shell reports a Ctrl-C
EXIT_TERMINATED = 128 + signal.SIGTERM  # 143


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread so that it unwinds as a Ctrl-C does."""


def _on_signal(signum, frame):
    # the first signal only: later ones (a second Ctrl-C) must not cut the cleanup or the exit
    # short, so they stay ignored until the process ends
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    kill_workers()  # at once, before the exception unwinds through joblib
    raise Terminated() if signum == signal.SIGTERM else KeyboardInterrupt()


def _quiet_resource_tracker() -> None:
    # loky's resource tracker outlives killed workers and warns on stderr about the temporary
    # folders they used, which this process has already removed: the one line must stay one
    entry = "ignore:resource_tracker:UserWarning"
    current = os.environ.get("PYTHONWARNINGS", "")
    if entry not in current.split(","):
        os.environ["PYTHONWARNINGS"] = f"{current},{entry}" if current else entry


def run_interruptible(prog: str, work: Callable[[], int], resume: str) -> int:
    """``work()``'s exit status; on Ctrl-C or SIGTERM, ``"PROG: interrupted; RESUME"`` on stderr
    and 130 (Ctrl-C) or 143 (SIGTERM)."""
    _quiet_resource_tracker()
    main = threading.current_thread() is threading.main_thread()
    if main:
        previous = {s: signal.signal(s, _on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        return work()
    except KeyboardInterrupt as exc:
        terminated = isinstance(exc, Terminated)
        sys.stdout.flush()
        print(f"{prog}: {'terminated' if terminated else 'interrupted'}; {resume}", file=sys.stderr, flush=True)
        return EXIT_TERMINATED if terminated else EXIT_INTERRUPTED
    finally:
        if main:
            for s, handler in previous.items():
                if signal.getsignal(s) is _on_signal:  # not after a signal (see _on_signal)
                    signal.signal(s, handler)
