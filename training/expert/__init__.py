"""The centralized expert: joint plans for imitation learning and DAgger relabelling (numpy only).

``plan(grid, starts, goals, config)`` runs Conflict-Based Search (optimal; ECBS when
``config.suboptimality > 1``) with a time limit and falls back to PIBT (``scrimp_runtime.planning.pibt``; then, if
``config.lacam_time_limit > 0``, to LaCAM), and returns an ``ExpertResult`` whose every step has been
checked against ``scrimp_runtime.world.rules``.
"""

from .config import ExpertConfig, ExpertResult
from .planner import plan
from .validate import ExpertPlanError

__all__ = ["ExpertConfig", "ExpertPlanError", "ExpertResult", "plan"]
