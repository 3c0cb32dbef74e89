"""LaCAM in the expert: the runtime's real-time LaCAM* (``scrimp_runtime.planning.lookahead``, compiled
where the extension is built) run offline by distance alone, the last resort after CBS/ECBS and PIBT.

PIBT plans one joint move at a time and never looks back, so it can go round in circles. LaCAM (Okumura
2023) searches the graph of joint configurations depth first with PIBT as the generator of each
successor and a lazy tree of low-level constraints per configuration, so every successor is eventually
generated: it is complete, and it solves the crowded and corridor instances where CBS runs out of time
(not with short plans: on 32x32 mazes with 32 agents its sum of costs was 1.3x ECBS's where both
finished). The expert and the lookahead share one search (``lookahead.solve``).
"""

from __future__ import annotations

import numpy as np

from scrimp_runtime.planning.lookahead import solve

from .problem import Problem


def lacam(problem: Problem, max_steps: int, seed: int, deadline: float) -> tuple[np.ndarray | None, str, str]:
    """``(ids, outcome, why)``: a solution as ``(T + 1, N)`` compact ids and ``"solved"``, or ``None`` and
    ``"timed out"`` (the deadline), ``"gave up"`` (not solved within ``max_steps`` steps: a plan may exist)
    or ``"unsolvable"`` (every configuration reachable from the start was explored: a proof).
    """
    ids, outcome = solve(problem.distances, problem.start_cells, problem.goal_cells, max_steps, seed=seed, deadline=deadline)
    if outcome == "solved":
        return ids, outcome, outcome
    why = {"timed out": "lacam reached its time limit", "gave up": f"lacam did not bring every agent to its goal within {max_steps} steps",
           "unsolvable": "lacam: no solution exists (every configuration was explored)"}[outcome]
    return None, outcome, why
