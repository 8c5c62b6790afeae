"""Stopping a job early: SIGTERM and the ``Interrupted`` error it ends in.

A cluster scheduler sends SIGTERM before it preempts. The handler only records the
request in ``STOP``; the runner reads it at its next safe point (a learning phase: the
next moment every env is at an episode boundary, after a checkpoint; an evaluation: its
next episode boundary) and raises :class:`Interrupted`. The same command then resumes.
"""
from __future__ import annotations

from typing import Any, Callable


class Interrupted(RuntimeError):
    """A job stopped before its end: by a stop request (SIGTERM) after a checkpoint, or by
    the ``stop_after_env_steps`` testing hook (as if the process died)."""


class StopRequest:
    """Process-wide request to stop running jobs at their next safe point.

    Set by SIGTERM (``install_stop_signal``) or by ``request``; the first reason wins.
    """

    def __init__(self) -> None:
        self.reason: str | None = None

    def request(self, reason: str) -> None:
        self.reason = self.reason or reason

    def clear(self) -> None:
        self.reason = None


STOP = StopRequest()


def install_stop_signal(on_stop: Callable[[str], None] | None = None) -> Any:
    """SIGTERM → ``STOP.request("SIGTERM")`` (then ``on_stop``), in the main thread only.
    Returns the previous handler (to restore), or None where nothing was installed."""
    import signal
    import threading
    if threading.current_thread() is not threading.main_thread():
        return None

    def handler(signum, frame) -> None:
        STOP.request(signal.Signals(signum).name)
        if on_stop is not None:
            on_stop(STOP.reason)
    return signal.signal(signal.SIGTERM, handler)
