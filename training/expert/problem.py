"""The search view of one planning problem: free cells as compact ids, neighbours and heuristics.

Every solver of the expert works on compact free-cell ids (``FreeCellGraph`` of ``scrimp_runtime``):
cell ``k`` is ``graph.cells[k]``. The heuristic of an agent is the exact BFS distance field of its goal
from ``DistanceCache`` (other agents ignored), as a Python list for the scalar searches and as a numpy
array for the vectorized ones.
"""

from __future__ import annotations

import time

import numpy as np

from scrimp_runtime.distance import UNREACHABLE, DistanceCache, bfs_fields
from scrimp_runtime.grid import GridMap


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
        slots = distances.slots(goals)
        self.heuristics = [distances.heuristic(int(slot)) for slot in slots]  # N lists over ids
        cells = self.graph.cells
        p = distances.padding
        fields = distances.padded[slots[:, None], cells[None, :, 0] + p, cells[None, :, 1] + p].astype(np.int64)  # (N, K)
        big = np.int64(1 << 40)
        fields[fields == int(UNREACHABLE)] = big
        self.h_arrays = np.concatenate([fields, np.full((self.num_agents, 1), big, dtype=np.int64)], axis=1)  # (N, K+1)
        self.deadline = deadline
        self._blocked_heuristics: dict[tuple[int, frozenset[int]], list[int]] = {}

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
        field = self._blocked_heuristics.get(key)
        if field is None:
            cells = self.graph.cells
            blocked = self.grid.padded(1).copy()
            gone = cells[list(removed)]
            blocked[gone[:, 0] + 1, gone[:, 1] + 1] = True
            goal = cells[int(self.goals[agent])]
            width = blocked.shape[1]
            if blocked[goal[0] + 1, goal[1] + 1]:
                values = np.full(len(cells), 1 << 40, dtype=np.int64)
            else:
                dist = bfs_fields(blocked, np.array([(goal[0] + 1) * width + goal[1] + 1]))[0]
                values = dist[cells[:, 0] + 1, cells[:, 1] + 1].astype(np.int64)
                values[values == int(UNREACHABLE)] = 1 << 40
            field = self._blocked_heuristics[key] = values.tolist()
        return field
