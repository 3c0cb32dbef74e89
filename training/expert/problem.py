"""The search view of one planning problem: free cells as compact ids, neighbours and heuristics.

Every solver of the expert works on compact free-cell ids (``FreeCellGraph`` of ``scrimp_runtime``):
cell ``k`` is ``graph.cells[k]``. The heuristic of an agent is the exact BFS distance field of its goal
from ``DistanceCache`` (other agents ignored), as a Python list for the scalar searches and as a numpy
array for the vectorized ones.
"""

from __future__ import annotations

import time

import numpy as np

from scrimp_runtime.world.distance import UNREACHABLE, DistanceCache, bfs_fields
from scrimp_runtime.world.grid import GridMap

HUGE = 1 << 40  # distance of unreachable cells in the int64 fields


class SearchTimeout(Exception):
    """The deadline of the primary solver passed (internal: ``plan`` turns it into a fallback)."""


class Problem:
    """Compact-id view of ``(grid, starts, goals)`` shared by CBS, its low level and PIBT."""

    def __init__(self, grid: GridMap, starts: np.ndarray, goals: np.ndarray, distances: DistanceCache, deadline: float = float("inf")) -> None:
        self.grid = grid
        self.distances = distances
        self.graph = distances.graph
        self.num_cells = self.graph.num_cells  # K; id K is the "no cell" sentinel
        self.adjacency = self.graph.adjacency()  # list of neighbour-id lists
        self.neighbours = self.graph.neighbours  # (K, 4) with sentinel K
        index = self.graph.index
        self.starts = index[starts[:, 0], starts[:, 1]].astype(np.int64)  # (N,)
        self.goals = index[goals[:, 0], goals[:, 1]].astype(np.int64)  # (N,)
        self.num_agents = len(self.starts)
        self.deadline = deadline
        self.goal_cells = np.array(goals, dtype=np.int64)
        self.start_cells = np.array(starts, dtype=np.int64)
        self._heuristics: dict[int, list[int]] = {}
        self._goal_fields: dict[int, np.ndarray] = {}
        self._start_fields: dict[int, np.ndarray] = {}
        self._blocked_heuristics: dict[tuple[int, frozenset[int]], list[int]] = {}

    # ------------------------------------------------------------------ per-agent fields, made on first use
    def heuristic(self, agent: int) -> list[int]:
        """The BFS distance to the agent's goal over compact ids, as a list (for the scalar searches)."""
        values = self._heuristics.get(agent)
        if values is None:
            # ask for the slot right before reading it: a shared cache may have moved its fields since
            slot = int(self.distances.slots(self.goal_cells[agent : agent + 1])[0])
            values = self._heuristics[agent] = self.distances.heuristic(slot)
        return values

    def goal_field(self, agent: int) -> np.ndarray:
        """``(K + 1,)`` int64 distance to the agent's goal (``HUGE`` where unreachable and on the sentinel)."""
        field = self._goal_fields.get(agent)
        if field is None:
            field = self._goal_fields[agent] = _with_sentinel(np.array(self.heuristic(agent), dtype=np.int64))
        return field

    def start_field(self, agent: int) -> np.ndarray:
        """``(K + 1,)`` int64 distance from the agent's start (computed here, not stored in the shared cache)."""
        field = self._start_fields.get(agent)
        if field is None:
            field = self._start_fields[agent] = _with_sentinel(self._bfs(self.start_cells[agent], frozenset()))
        return field

    def _bfs(self, source: np.ndarray, removed: frozenset[int]) -> np.ndarray:
        """``(K,)`` int64 BFS distance from ``source`` with the compact cells ``removed`` blocked."""
        cells = self.graph.cells
        blocked = self.grid.padded(1)
        if removed:
            blocked = blocked.copy()
            gone = cells[sorted(removed)]
            blocked[gone[:, 0] + 1, gone[:, 1] + 1] = True
        if blocked[source[0] + 1, source[1] + 1]:
            return np.full(len(cells), HUGE, dtype=np.int64)
        width = blocked.shape[1]
        dist = bfs_fields(blocked, np.array([(source[0] + 1) * width + source[1] + 1]))[0]
        values = dist[cells[:, 0] + 1, cells[:, 1] + 1].astype(np.int64)
        values[values == int(UNREACHABLE)] = HUGE
        return values

    def cells_of(self, ids: np.ndarray) -> np.ndarray:
        """``(..., 2)`` (row, col) cells of compact ids."""
        return self.graph.cells[np.asarray(ids, dtype=np.int64)]

    def check_time(self) -> None:
        if time.perf_counter() > self.deadline:
            raise SearchTimeout()

    def heuristic_without(self, agent: int, removed: frozenset[int]) -> list[int]:
        """The agent's distance field with the cells ``removed`` taken out of the map (cached).

        Target reasoning forbids cells for good from some time on; after that time this is the exact
        distance, so searches see at once when the goal has been cut off.
        """
        key = (agent, removed)
        values = self._blocked_heuristics.get(key)
        if values is None:
            values = self._blocked_heuristics[key] = self._bfs(self.goal_cells[agent], removed).tolist()
        return values


def _with_sentinel(field: np.ndarray) -> np.ndarray:
    field = np.where(field >= int(UNREACHABLE), HUGE, field)
    return np.concatenate([field, np.array([HUGE], dtype=np.int64)])
