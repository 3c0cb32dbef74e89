"""Lifelong runs: every agent gets its next task the step it finishes one; throughput is the headline.

``run_lifelong(stepper, grid, starts, stream, steps)`` plays ``steps`` joint moves: each step the
``stepper`` maps the team's cells and current goals to its next cells, every joint move is checked
(one cell at most, no vertex or swap conflict, no obstacle: ``world.rules.check_joint_move``), and an
agent that stands on its goal after the move counts one arrival and takes its next goal from the
``world.tasks.TaskStream``, which no planner influences. Reported (``LifelongResult``):

- throughput: arrivals per step (goal arrivals / ``steps``, as POGEMA and the League of Robot Runners
  count them);
- its share of the free-flow bound: the arrivals each agent would reach alone on shortest paths
  (``tasks.free_flow_arrivals``) summed over the team;
- starved agents: those with tasks that never arrived.

Steppers: ``PlannerStepper`` (a ``Planner``, any settling mode; an agent with a new goal starts a new
episode of its recurrent state, as ``Planner.step`` does for a changed goal), and the references by
distance alone, no learning: ``PIBTStepper`` (plain PIBT, PIBT's priorities: steps since the last
arrival), ``GuidedPIBTStepper`` (PIBT with candidates by the congestion-aware guide costs of
``guidance``) and ``LaCAMStepper`` (the real-time LaCAM of ``lookahead`` with candidates by
distance, a new search whenever a goal changes). ``LIFELONG_REFERENCES`` names them for ``scrimp-eval
--lifelong``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..errors import ScrimpError
from ..world.distance import DistanceCache
from ..world.grid import GridMap
from ..world.rules import ACTION_DELTAS, check_joint_move
from ..world.tasks import TaskStream, free_flow_arrivals
from .guidance import CongestionGuidance
from .lookahead import RealTimeLaCAM
from .pibt import (STUCK_SWAP_AFTER, StuckFirst, _actions_into, guided_preference, next_priorities, next_waits, outcome_codes, priority_fractions,
                   shield)

LIFELONG_STEPS = 256

@dataclass(frozen=True)
class LifelongResult:
    """One lifelong run: ``arrivals (N,)`` and ``free_flow (N,)`` per agent, over ``steps`` steps."""

    steps: int
    arrivals: np.ndarray
    free_flow: np.ndarray
    has_tasks: np.ndarray
    seconds_per_step: float

    @property
    def throughput(self) -> float:
        return float(self.arrivals.sum()) / max(1, self.steps)

    @property
    def free_flow_throughput(self) -> float:
        return float(self.free_flow.sum()) / max(1, self.steps)

    @property
    def free_flow_share(self) -> float:
        return float(self.arrivals.sum()) / max(1, int(self.free_flow.sum()))

    @property
    def starved(self) -> int:
        """Agents with tasks and not a single arrival."""
        return int(np.sum(self.has_tasks & (self.arrivals == 0)))


def _actions(cells: np.ndarray, following: np.ndarray, step: int) -> np.ndarray:
    far = np.abs(following - cells).sum(axis=1) > 1
    if far.any():
        k = int(np.argmax(far))
        raise ScrimpError(f"step {step}: agent {k} moves from {tuple(cells[k])} to {tuple(following[k])}, more than one cell")
    return _actions_into(following, cells)


def run_lifelong(stepper, grid: GridMap, starts: np.ndarray, stream: TaskStream, steps: int = LIFELONG_STEPS,
                 distances: DistanceCache | None = None) -> LifelongResult:
    """Play ``steps`` joint moves of ``stepper(cells (N, 2), goals (N, 2), step) -> next cells (N, 2)``
    from ``starts``, the goals from ``stream``; raises ``ScrimpError`` on a joint move the rules forbid."""
    if isinstance(steps, (bool, np.bool_)) or not isinstance(steps, (int, np.integer)) or steps < 1:
        raise ScrimpError(f"a lifelong run needs steps >= 1, got {steps!r}")
    cells = np.asarray(starts, dtype=np.int64).reshape(-1, 2).copy()
    n = len(cells)
    if stream.num_agents != n:
        raise ScrimpError(f"the task stream has {stream.num_agents} agents, the team {n}")
    goals = stream.first_goals()
    has_tasks = np.array([stream.has_tasks(k) for k in range(n)], dtype=bool)
    taken = np.zeros(n, dtype=np.int64)  # the index of each agent's current goal in its stream
    arrivals = np.zeros(n, dtype=np.int64)
    began = time.perf_counter()
    for t in range(int(steps)):
        following = np.asarray(stepper(cells, goals.copy(), t), dtype=np.int64).reshape(-1, 2)
        if following.shape != cells.shape:
            raise ScrimpError(f"step {t}: the stepper answered {following.shape} cells for {n} agents")
        report = check_joint_move(grid, cells, _actions(cells, following, t))
        if not report.conflict_free or report.hit_obstacle.any():
            raise ScrimpError(f"step {t}: the stepper's joint move has a conflict or enters an obstacle")
        cells = following
        for k in np.flatnonzero(np.all(cells == goals, axis=1) & has_tasks).tolist():
            arrivals[k] += 1
            taken[k] += 1
            goals[k] = stream.goal(k, int(taken[k]))
    seconds = (time.perf_counter() - began) / steps
    bound = free_flow_arrivals(distances or DistanceCache(grid), stream, int(steps))
    return LifelongResult(int(steps), arrivals, bound, has_tasks, seconds)


class PlannerStepper:
    """A ``Planner`` as a stepper: agent ``k`` has id ``k``."""

    def __init__(self, planner) -> None:
        self.planner = planner
        planner.reset()

    def __call__(self, cells: np.ndarray, goals: np.ndarray, step: int) -> np.ndarray:
        decisions = self.planner.step({k: (tuple(cells[k].tolist()), tuple(goals[k].tolist())) for k in range(len(cells))})
        return np.array([decisions[k].next_cell for k in range(len(cells))], dtype=np.int64).reshape(-1, 2)


class _DistanceReference:
    """What both references keep: the map's distances and PIBT's priorities, one more each step off the
    goal, the agent's keyed fraction the step after an arrival (its goal changed) or on its goal."""

    def __init__(self, grid: GridMap, seed: int = 0) -> None:
        self.distances, self.seed = DistanceCache(grid), int(seed)
        self.goals: np.ndarray | None = None
        self.priority: np.ndarray | None = None

    def _priorities(self, cells: np.ndarray, goals: np.ndarray) -> tuple[np.ndarray, bool]:
        fractions = priority_fractions(self.seed, np.arange(len(cells)))
        changed = self.goals is None or self.goals.shape != goals.shape or bool((self.goals != goals).any())
        if self.priority is None or self.priority.shape != fractions.shape:
            self.priority = fractions.copy()
        else:
            fresh = np.any(self.goals != goals, axis=1) | np.all(cells == goals, axis=1)
            self.priority = next_priorities(self.priority, fresh, fractions)
        self.goals = goals.copy()
        return self.priority, changed


class PIBTStepper(_DistanceReference):
    """Plain PIBT: candidates by distance alone, the shield's rules (no rotations)."""

    def __call__(self, cells: np.ndarray, goals: np.ndarray, step: int) -> np.ndarray:
        priority, _ = self._priorities(cells, goals)
        actions, _ = shield(self.distances, cells, goals, None, priority, seed=self.seed, step=step)
        return cells + ACTION_DELTAS[actions]


class GuidedPIBTStepper(_DistanceReference):
    """PIBT with candidates by guide cost (``guidance.CongestionGuidance``: distance priced by the traffic
    planned against each move), BFS distance among equal ones, and an agent denied its first choice
    ``swap_after`` steps in a row may start LaCAM*'s swap (``pibt.SwapRule``; None: never), and an agent left
    in place after ``pibt.STUCK_FIRST_AFTER`` such steps may decide first (``pibt.StuckFirst``): what the
    lifelong settling of ``Planner`` does, without learning."""

    def __init__(self, grid: GridMap, seed: int = 0, swap_after: int | None = STUCK_SWAP_AFTER) -> None:
        super().__init__(grid, seed)
        self.guidance = CongestionGuidance(self.distances)
        self.swap_after, self.waits = swap_after, None
        self.stuck_first = StuckFirst()

    def __call__(self, cells: np.ndarray, goals: np.ndarray, step: int) -> np.ndarray:
        priority, _ = self._priorities(cells, goals)
        ids = np.arange(len(cells))
        preference = guided_preference(self.guidance, ids, cells, goals)  # nearer first; zero: never a candidate
        if self.waits is None or len(self.waits) != len(cells):
            self.waits = np.zeros(len(cells))
        swappers = None if self.swap_after is None else self.waits >= self.swap_after
        actions, first = self.stuck_first.settle(
            lambda ranked: shield(self.distances, cells, goals, preference, ranked, seed=self.seed, step=step, swappers=swappers),
            ids, cells, goals, priority, self.waits)
        self.waits = next_waits(self.waits, outcome_codes(first, actions))
        return cells + ACTION_DELTAS[actions]


class LaCAMStepper(_DistanceReference):
    """The real-time LaCAM by distance (``lookahead.RealTimeLaCAM``, the default budget, no time budget):
    a new search whenever a goal changes, as ``Planner``'s lookahead does."""

    def __init__(self, grid: GridMap, seed: int = 0) -> None:
        super().__init__(grid, seed)
        self.search: RealTimeLaCAM | None = None

    def __call__(self, cells: np.ndarray, goals: np.ndarray, step: int) -> np.ndarray:
        priority, changed = self._priorities(cells, goals)
        if self.search is None or changed:
            self.search = RealTimeLaCAM(self.distances, goals, seed=self.seed, ms_budget=None)
        graph = self.distances.graph
        following = self.search.step(graph.index[cells[:, 0], cells[:, 1]], priority, step=step)
        return graph.cells[following]


LIFELONG_REFERENCES = {"pibt": PIBTStepper, "pibt-guided": GuidedPIBTStepper, "lacam": LaCAMStepper}

__all__ = ["GuidedPIBTStepper", "LIFELONG_REFERENCES", "LIFELONG_STEPS", "LaCAMStepper", "LifelongResult", "PIBTStepper", "PlannerStepper", "run_lifelong"]
