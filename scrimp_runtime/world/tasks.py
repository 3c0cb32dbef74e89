"""Task streams of lifelong runs: each agent's sequence of goals, drawn from a keyed generator.

In a lifelong run an agent gets its next goal the step it reaches its current one (as POGEMA's
``on_target="restart"`` and the League of Robot Runners do). ``TaskStream(grid, starts, seed)`` gives
agent ``k`` its ``j``-th goal as a pure function of ``(seed, k, j)`` and the map: a free cell of the
agent's connected region drawn uniformly (``keyed_uniform(seed, Stream.TASKS, k, j)``), never the goal
before it (for ``j = 0``: never its start). ``first`` (optional, an instance's goals) gives every agent's
goal number 0 instead, and the draws begin at ``j = 1``. So the stream does not depend on the planner: every planner
of a comparison gets the same tasks in the same order, however fast it finishes them. Goals of
different agents may coincide (as in POGEMA): the agents then take the cell in turn. An agent alone in
a region of one cell gets no task (its goal is its cell, and it never counts an arrival).

``free_flow_arrivals`` is the bound a planner is measured against: the arrivals each agent would
reach alone on the map, moving one cell a step along a shortest path, within the same steps.
"""

from __future__ import annotations

import numpy as np

from ..errors import ScrimpError
from .distance import DistanceCache
from .grid import GridMap
from .keyed_random import Stream, keyed_uniform


class TaskStream:
    """Agent ``k``'s goals ``goal(k, 0), goal(k, 1), ...`` on ``grid`` for agents starting at ``starts``."""

    def __init__(self, grid: GridMap, starts: np.ndarray, seed: int, first: np.ndarray | None = None) -> None:
        starts = np.asarray(starts, dtype=np.int64).reshape(-1, 2)
        if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)):
            raise ScrimpError(f"a task stream's seed must be an integer, got {seed!r}")
        if len(starts) and ((starts < 0).any() or (starts[:, 0] >= grid.height).any() or (starts[:, 1] >= grid.width).any()):
            raise ScrimpError("a task stream's starts must lie on the map")
        if len(starts) and grid.obstacles[starts[:, 0], starts[:, 1]].any():
            raise ScrimpError("a task stream's starts must be free cells")
        self.grid, self.starts, self.seed = grid, starts, int(seed)
        labels = grid.components()
        free = grid.free_cells()
        region_of = labels[free[:, 0], free[:, 1]]
        self._regions = {int(r): free[region_of == r] for r in np.unique(labels[starts[:, 0], starts[:, 1]])} if len(starts) else {}
        self._cells = [self._regions[int(labels[r, c])] for r, c in starts.tolist()]  # each agent's region, row-major
        self._goals: list[list[tuple[int, int]]] = [[] for _ in range(len(starts))]
        if first is not None:  # the first goals given (an instance's): the keyed draws from goal number 1 on
            first = np.asarray(first, dtype=np.int64).reshape(-1, 2)
            if first.shape != starts.shape:
                raise ScrimpError(f"a task stream's first goals must be one per agent, got {first.shape} for {len(starts)} agents")
            for k, goal in enumerate(first.tolist()):
                if not (0 <= goal[0] < grid.height and 0 <= goal[1] < grid.width) or labels[goal[0], goal[1]] != labels[tuple(starts[k])]:
                    raise ScrimpError(f"agent {k}: its first goal {tuple(goal)} is not a free cell of its start's region")
                self._goals[k].append(tuple(goal))

    @property
    def num_agents(self) -> int:
        return len(self.starts)

    def goal(self, agent: int, index: int) -> tuple[int, int]:
        """Agent ``agent``'s goal number ``index`` (0 the first), ``(row, col)``."""
        if not 0 <= agent < self.num_agents:
            raise ScrimpError(f"agent {agent} is not in this stream of {self.num_agents} agents")
        if index < 0:
            raise ScrimpError(f"goal index must be >= 0, got {index}")
        known = self._goals[agent]
        while len(known) <= index:
            j = len(known)
            before = tuple(int(v) for v in self.starts[agent]) if j == 0 else known[-1]
            cells = self._cells[agent]
            if len(cells) == 1:  # a region of one cell: nowhere else to go
                known.append(before)
                continue
            pick = int(keyed_uniform(self.seed, int(Stream.TASKS), agent, j)[0] * len(cells))
            cell = tuple(int(v) for v in cells[min(pick, len(cells) - 1)])
            if cell == before:  # never the goal before: the next cell of the region instead
                cell = tuple(int(v) for v in cells[(min(pick, len(cells) - 1) + 1) % len(cells)])
            known.append(cell)
        return known[index]

    def first_goals(self) -> np.ndarray:
        """``(N, 2)``: every agent's goal number 0."""
        return np.array([self.goal(k, 0) for k in range(self.num_agents)], dtype=np.int64).reshape(-1, 2)

    def has_tasks(self, agent: int) -> bool:
        """False for an agent alone in a region of one cell (it never counts an arrival)."""
        return len(self._cells[agent]) > 1


def free_flow_arrivals(distances: DistanceCache, stream: TaskStream, steps: int) -> np.ndarray:
    """``(N,)``: the goals each agent of ``stream`` would reach within ``steps`` steps alone on the map,
    one cell a step along shortest paths from its start (the bound of lifelong throughput)."""
    return np.array([len(free_flow_goals(distances, stream, agent, steps)) - 1 if stream.has_tasks(agent) else 0
                     for agent in range(stream.num_agents)], dtype=np.int64)


def free_flow_goals(distances: DistanceCache, stream: TaskStream, agent: int, steps: int) -> list[tuple[int, int]]:
    """Agent ``agent``'s goals in order, up to the first it would not reach within ``steps`` steps alone on the
    map (``free_flow_arrivals``' walk), that one included: no planner reaches more of them in ``steps`` steps, so
    these goals are every task a run of that length can hand out (a finite goal list for another simulator)."""
    here, spent, j, goals = tuple(int(v) for v in stream.starts[agent]), 0, 0, []
    while True:
        goal = stream.goal(agent, j)
        goals.append(goal)
        spent += int(distances.distances(np.array([goal]), np.array([here]))[0])
        if spent > steps or not stream.has_tasks(agent):
            return goals
        here, j = goal, j + 1


__all__ = ["TaskStream", "free_flow_arrivals", "free_flow_goals"]
