"""The expert as a reference planner of ``scrimp-eval`` (``--expert``), registered in the entry-point
group ``scrimp.reference_planners`` (pyproject), so the runtime's evaluation finds it without
importing the trainer.
"""

from __future__ import annotations

import numpy as np

from scrimp_runtime.world.scenario import Instance

from .config import ExpertConfig
from .planner import plan

TIME_LIMIT = 5.0  # seconds of search per instance before the fallbacks take over
LACAM_TIME_LIMIT = 5.0  # seconds of LaCAM when PIBT does not solve either (as the trainer's expert)


def solve(instance: Instance, max_steps: int) -> tuple[np.ndarray, bool, str, str | None]:
    """``(paths (T + 1, N, 2), solved, outcome, reason)`` of the expert on ``instance``, within ``max_steps``
    steps: ``outcome`` and ``reason`` are the result's ``outcome`` and ``fallback_reason``."""
    result = plan(instance.grid, instance.starts, instance.goals, ExpertConfig(time_limit=TIME_LIMIT, max_steps=max_steps, lacam_time_limit=LACAM_TIME_LIMIT))
    return result.paths, result.solved, result.outcome, result.fallback_reason
