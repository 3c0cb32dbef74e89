"""The wall clock of one training session and its ``max_minutes`` limit; Ctrl-C held off where it must not fall."""

from __future__ import annotations

import math
import signal
import threading
import time
from contextlib import contextmanager


class TimeLimitReached(Exception):
    """The session's ``max_minutes`` are spent (raised at a safe point; ``train`` catches it)."""


class SessionClock:
    """The wall clock of one training session and its ``max_minutes`` limit.

    ``check()`` is called at the safe points of the work (every rollout and evaluation step, every
    expert plan, every minibatch) and raises ``TimeLimitReached`` once the limit is spent, so the
    session overshoots its limit by at most one such unit (the longest: an expert plan, up to
    ``expert_time_limit`` plus its fallback). ``tick(elapsed)``, when set, is told the time at every
    check (the progress bar in minutes)."""

    def __init__(self, max_minutes: float = 0.0) -> None:
        self.start = time.perf_counter()
        self.limit = 60.0 * max_minutes if max_minutes else math.inf
        self.tick = None

    @property
    def limited(self) -> bool:
        return self.limit < math.inf

    def elapsed(self) -> float:
        return time.perf_counter() - self.start

    def check(self) -> None:
        elapsed = self.elapsed()
        if self.tick is not None:
            self.tick(elapsed)
        if elapsed >= self.limit:
            raise TimeLimitReached(f"max_minutes={self.limit / 60:g} reached")


NO_LIMIT = SessionClock()


@contextmanager
def interrupts_deferred():
    """Ctrl-C inside the block is held until the block ends, then raised (``KeyboardInterrupt``): the bookkeeping
    of a finished iteration (counters, log line, checkpoint) is done whole, never half. Elsewhere a session
    stops on Ctrl-C wherever it falls (``train`` goes back to the start of the unfinished iteration). Outside
    the main thread, where Python delivers no signal, and where SIGINT is ignored, the block runs as it is."""
    previous = signal.getsignal(signal.SIGINT)
    if threading.current_thread() is not threading.main_thread() or previous in (signal.SIG_IGN, None):
        yield
        return
    caught = []
    signal.signal(signal.SIGINT, lambda number, frame: caught.append(number))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
    if caught:
        raise KeyboardInterrupt
