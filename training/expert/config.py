"""The expert's configuration and its result.

``ExpertConfig`` is validated once, when it is made: a bad field raises a ``ScrimpError`` that names the
field and the allowed range. ``ExpertResult`` holds one joint plan as actions and as the joint states
they lead through, plus what produced it and what it cost.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from scrimp_runtime.errors import ScrimpError
from scrimp_runtime.evaluation import OUTCOMES

SOLVERS = ("cbs", "pibt")
MAX_SUBOPTIMALITY = 2.0


@dataclass(frozen=True)
class ExpertConfig:
    """How the centralized expert plans.

    - ``time_limit``: seconds the primary solver (CBS / ECBS) may search before giving up.
    - ``max_steps``: the horizon; no plan is longer, and PIBT stops after this many steps.
    - ``solver``: ``"cbs"`` (conflict-based search, PIBT fallback) or ``"pibt"`` (PIBT only).
    - ``suboptimality``: ``w``; 1.0 is optimal CBS, ``1 < w <= 2`` runs ECBS (focal search at both
      levels), whose sum of costs is at most ``w`` times the optimum.
    - ``fallback``: run PIBT when the primary solver gives up (time limit, horizon).
    - ``seed``: the keyed tie-breaking of PIBT (and LaCAM's order of trying moves).
    - ``lacam_time_limit``: seconds for LaCAM (Okumura 2023), a complete search that uses PIBT as its
      successor generator, run only when the fallback PIBT does not bring every agent to its goal
      within ``max_steps``; 0 (the default) turns it off. Its plans are not short, but they arrive.
    """

    time_limit: float = 5.0
    max_steps: int = 256
    solver: str = "cbs"
    suboptimality: float = 1.0
    fallback: bool = True
    seed: int = 0
    lacam_time_limit: float = 0.0

    def __post_init__(self) -> None:
        if isinstance(self.time_limit, bool) or not isinstance(self.time_limit, (int, float, np.integer, np.floating)):
            raise ScrimpError(f"ExpertConfig.time_limit must be a number of seconds > 0, got {self.time_limit!r}")
        if not (math.isfinite(self.time_limit) and self.time_limit > 0):
            raise ScrimpError(f"ExpertConfig.time_limit must be a finite number of seconds > 0, got {self.time_limit!r}")
        if isinstance(self.max_steps, bool) or not isinstance(self.max_steps, (int, np.integer)) or self.max_steps < 1:
            raise ScrimpError(f"ExpertConfig.max_steps must be an integer >= 1, got {self.max_steps!r}")
        if self.solver not in SOLVERS:
            raise ScrimpError(f"ExpertConfig.solver must be one of {', '.join(map(repr, SOLVERS))}, got {self.solver!r}")
        w = self.suboptimality
        if isinstance(w, bool) or not isinstance(w, (int, float, np.integer, np.floating)) or not (1.0 <= w <= MAX_SUBOPTIMALITY):
            raise ScrimpError(
                f"ExpertConfig.suboptimality must be a number in [1, {MAX_SUBOPTIMALITY:g}] "
                f"(1 = optimal CBS, above 1 = ECBS), got {w!r}"
            )
        if not isinstance(self.fallback, (bool, np.bool_)):
            raise ScrimpError(f"ExpertConfig.fallback must be True or False, got {self.fallback!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)):
            raise ScrimpError(f"ExpertConfig.seed must be an integer, got {self.seed!r}")
        lacam = self.lacam_time_limit
        if isinstance(lacam, bool) or not isinstance(lacam, (int, float, np.integer, np.floating)) or not (math.isfinite(lacam) and lacam >= 0):
            raise ScrimpError(f"ExpertConfig.lacam_time_limit must be a finite number of seconds >= 0 (0 = off), got {lacam!r}")
        object.__setattr__(self, "lacam_time_limit", float(lacam))
        object.__setattr__(self, "time_limit", float(self.time_limit))
        object.__setattr__(self, "max_steps", int(self.max_steps))
        object.__setattr__(self, "suboptimality", float(w))
        object.__setattr__(self, "fallback", bool(self.fallback))
        object.__setattr__(self, "seed", int(self.seed))


@dataclass(frozen=True)
class ExpertResult:
    """One joint plan of ``N`` agents over ``T`` steps.

    - ``actions (T, N) int64``: the joint move of each step (``0 stay, 1 up, 2 down, 3 left, 4 right``).
    - ``paths (T + 1, N, 2) int64``: ``paths[0]`` is the start state, ``paths[t + 1]`` the state after
      step ``t``.
    - ``solved``: every agent is on its goal at the end.
    - ``solver``: what produced the plan, ``"cbs"``, ``"ecbs"`` or ``"pibt"`` (``"lacam"`` when it is on
      and it solved what PIBT could not).
    - ``seconds``: wall time of the whole ``plan`` call, fallback included.
    - ``sum_of_costs``: per agent, the step after which it stays on its goal (``T`` for an agent that
      ends off its goal), summed; ``makespan``: the largest of them.
    - ``expanded`` / ``generated``: high-level nodes the primary conflict-based search expanded and
      generated (also when it gave up and PIBT produced the plan); ``None`` when no search ran.
    - ``fallback_reason``: why the primary solver gave up, when PIBT took over, and why PIBT (and LaCAM,
      when it ran) did not solve the instance, when they did not; ``None`` when the primary solver solved it.
    - ``outcome``: one of ``OUTCOMES``: ``"solved"``; ``"unsolvable"`` only with a proof that no plan of
      at most ``max_steps`` steps exists (an agent farther from its goal than that, CBS / ECBS running
      out of nodes, LaCAM exploring every configuration); ``"timed out"`` when a time limit stopped a
      search that might, given more time, have solved it or proved it unsolvable; ``"gave up"`` otherwise (PIBT alone failing proves
      nothing, nor does a LaCAM plan longer than the horizon). ``fallback_reason`` says which.
    """

    actions: np.ndarray
    paths: np.ndarray
    solved: bool
    solver: str
    seconds: float
    sum_of_costs: int
    makespan: int
    expanded: int | None = None
    generated: int | None = None
    fallback_reason: str | None = None
    outcome: str = "solved"

    def __post_init__(self) -> None:
        if self.outcome not in OUTCOMES or (self.outcome == "solved") != self.solved:
            raise AssertionError(f"expert bug: outcome {self.outcome!r} with solved={self.solved}")

    @property
    def num_steps(self) -> int:
        return int(self.actions.shape[0])

    @property
    def num_agents(self) -> int:
        return int(self.paths.shape[1])
