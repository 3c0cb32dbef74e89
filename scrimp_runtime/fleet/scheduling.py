"""The CPU scheduling policy of an agent process (``scrimp-agent --sched``, ``LocalFleet(sched=)``)."""

from __future__ import annotations

import os

from ..errors import ScrimpError

SCHED_POLICIES = ("normal", "batch")


def set_scheduling(policy: str) -> None:
    """Give this process (and the threads it starts from now on) the CPU scheduling ``policy``.

    ``batch`` is Linux's SCHED_BATCH: the scheduler takes the process for a CPU-bound one, and a thread
    of it that a message wakes does not preempt the thread that runs (it waits for that one's time
    slice). Sixteen agents on two cores then switch less often in the middle of each other's step."""
    if policy == "normal":
        return
    if policy != "batch":
        raise ScrimpError(f"--sched must be one of {', '.join(SCHED_POLICIES)}, got {policy!r}")
    if not hasattr(os, "SCHED_BATCH"):
        raise ScrimpError("--sched batch needs Linux (SCHED_BATCH)")
    try:
        os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))
    except OSError as error:
        raise ScrimpError(f"--sched batch: cannot set SCHED_BATCH: {error}") from None
