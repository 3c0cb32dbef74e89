"""How an agent process uses the CPU: its scheduling policy (``scrimp-agent --sched``,
``LocalFleet(sched=)``) and the threads of its Zenoh runtime (``one_runtime_thread``)."""

from __future__ import annotations

import os

from ..errors import ScrimpError

SCHED_POLICIES = ("normal", "batch")

# Zenoh's runtime in one thread: its receive, send, network and accept work handed over to its
# application pool of one worker (by default five pools and six threads, rx with two). An agent hears
# about 50 small messages a step; on few cores each hand-over between those threads is a context switch.
ONE_RUNTIME_THREAD = "(rx: (handover: app), tx: (handover: app), net: (handover: app), acc: (handover: app))"


def one_runtime_thread(environ=None) -> None:
    """Ask for Zenoh's runtime in one thread (``ZENOH_RUNTIME``, read when the process opens its first
    session), unless the environment already says how to run it (``ZENOH_RUNTIME=()``: Zenoh's own
    defaults)."""
    (os.environ if environ is None else environ).setdefault("ZENOH_RUNTIME", ONE_RUNTIME_THREAD)


def shared_cores_policy() -> str:
    """The policy for agents that share a machine's cores: ``batch`` where Linux's SCHED_BATCH exists."""
    return "batch" if hasattr(os, "SCHED_BATCH") else "normal"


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
