"""Conflicts between the agents' paths, found vectorized, and the cardinality of each conflict.

Paths are lists of compact cell ids, ``path[t]`` for ``t = 0..C``; after ``C`` the agent stays on its
goal. ``find_conflicts`` pads them into one ``(N, L)`` array and finds, with sorts instead of Python
loops, every vertex conflict (two agents in one cell at one time) and every swap conflict (two agents
exchanging cells between ``t`` and ``t + 1``): the two conflicts the world's rules forbid. Following
into a vacated cell and rotations are not conflicts, exactly as in ``scrimp_runtime.world.rules``.

Cardinality (Boyarski et al. 2015, ICBS) uses the width of each agent's multi-valued decision diagram
(the cells of all its cost-``C`` paths at each time): a conflict is cardinal for an agent when the
agent's MDD has only the conflicting cell (or edge) at that time, so every optimal path has it.
``mdd_singletons`` computes, per time, the only MDD cell or -1, vectorized over cells.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

VERTEX, EDGE = 0, 1


@dataclass(frozen=True)
class Conflicts:
    """All conflicts of one set of paths, ordered by time.

    Conflict ``c`` is at time ``time[c]`` between agents ``first[c] < second[c]`` (for a vertex conflict)
    or agents ``first[c]``, ``second[c]`` (a swap). For ``kind == VERTEX`` both are in cell ``cell_a``
    at ``time``; for ``kind == EDGE``, ``first`` moves ``cell_a -> cell_b`` and ``second`` moves
    ``cell_b -> cell_a`` between ``time`` and ``time + 1``.
    """

    time: np.ndarray
    kind: np.ndarray
    first: np.ndarray
    second: np.ndarray
    cell_a: np.ndarray
    cell_b: np.ndarray

    def __len__(self) -> int:
        return len(self.time)

    def get(self, index: int) -> tuple[int, int, int, int, int, int]:
        return (
            int(self.time[index]),
            int(self.kind[index]),
            int(self.first[index]),
            int(self.second[index]),
            int(self.cell_a[index]),
            int(self.cell_b[index]),
        )


def padded_paths(paths: list[list[int]]) -> np.ndarray:
    """``(N, L)`` int64: each path padded with its last cell (the goal it stays on) to the longest."""
    length = max(len(path) for path in paths)
    out = np.empty((len(paths), length), dtype=np.int64)
    for agent, path in enumerate(paths):
        n = len(path)
        out[agent, :n] = path
        out[agent, n:] = path[-1]
    return out


def find_conflicts(paths: list[list[int]], num_cells: int) -> Conflicts:
    """Every vertex and swap conflict of ``paths`` (compact ids over ``num_cells`` cells), by time."""
    positions = padded_paths(paths)  # (N, L)
    length = positions.shape[1]
    k = np.int64(num_cells)
    times = np.arange(length, dtype=np.int64)

    # vertex conflicts: equal (t, cell) keys, found as neighbours in sorted order
    keys = (times[None, :] * k + positions).ravel()
    order = np.argsort(keys, kind="stable")
    sorted_keys = keys[order]
    same = np.flatnonzero(sorted_keys[1:] == sorted_keys[:-1])
    v_first = order[same] // length
    v_second = order[same + 1] // length
    v_time = sorted_keys[same] // k
    v_cell = sorted_keys[same] % k

    # swap conflicts: a move a -> b at t whose reverse b -> a at t is someone else's move
    if length > 1:
        src = positions[:, :-1]
        dst = positions[:, 1:]
        moving = src != dst
        agents, steps = np.nonzero(moving)
        a = src[agents, steps]
        b = dst[agents, steps]
        forward = (steps * k + a) * k + b
        backward = (steps * k + b) * k + a
        fwd_order = np.argsort(forward, kind="stable")
        fwd_sorted = forward[fwd_order]
        where = np.minimum(np.searchsorted(fwd_sorted, backward), max(len(fwd_sorted) - 1, 0))
        hit = (fwd_sorted[where] == backward) if len(fwd_sorted) else np.zeros(0, dtype=bool)
        partner = agents[fwd_order[where[hit]]]
        mine = agents[hit]
        keep = mine < partner
        e_first = mine[keep]
        e_second = partner[keep]
        e_time = steps[hit][keep]
        e_a = a[hit][keep]
        e_b = b[hit][keep]
    else:
        e_first = e_second = e_time = e_a = e_b = np.zeros(0, dtype=np.int64)

    time = np.concatenate([v_time, e_time])
    kind = np.concatenate([np.full(len(v_time), VERTEX), np.full(len(e_time), EDGE)]).astype(np.int64)
    first = np.concatenate([np.minimum(v_first, v_second), e_first])
    second = np.concatenate([np.maximum(v_first, v_second), e_second])
    cell_a = np.concatenate([v_cell, e_a])
    cell_b = np.concatenate([np.full(len(v_time), -1, dtype=np.int64), e_b])
    by_time = np.argsort(time, kind="stable")
    return Conflicts(time[by_time], kind[by_time], first[by_time], second[by_time], cell_a[by_time], cell_b[by_time])


def mdd_singletons(
    neighbours: np.ndarray,
    start_field: np.ndarray,
    goal_field: np.ndarray,
    start: int,
    goal: int,
    cost: int,
    vertex_constraints: list[tuple[int, int]],
) -> np.ndarray:
    """``(cost + 1,)`` int64: at each time, the only cell of the agent's cost-``cost`` MDD, or -1.

    ``neighbours (K, 4)`` (sentinel ``K``), ``start_field`` / ``goal_field`` ``(K + 1,)`` BFS distances
    from the start / to the goal (huge on the sentinel). The MDD honours the agent's vertex constraints;
    edge constraints are ignored, which can only widen it, so a width of one is still exact: every
    path of that cost satisfying all the constraints goes through that cell.
    """
    num_cells = neighbours.shape[0]
    if cost == 0:
        return np.array([start], dtype=np.int64)
    # only cells on some shortest-enough path matter: the MDD lives inside this ellipse
    region = np.flatnonzero(start_field[:-1] + goal_field[:-1] <= cost)
    if not len(region):  # no path of this cost: nothing is forced
        return np.full(cost + 1, -1, dtype=np.int64)
    local = np.full(num_cells + 1, len(region), dtype=np.int64)
    local[region] = np.arange(len(region))
    times = np.arange(cost + 1, dtype=np.int64)[:, None]
    inside = (start_field[None, region] <= times) & (goal_field[None, region] <= cost - times)  # (C+1, R)
    relevant = [(t, int(local[cell])) for t, cell in vertex_constraints if t <= cost and local[cell] < len(region)]
    if relevant:
        size = len(region)
        near = local[neighbours[region]]  # (R, 4), sentinel R
        layers = np.zeros((cost + 1, size + 1), dtype=bool)
        layers[:, :-1] = inside
        for t, cell in relevant:
            layers[t, cell] = False
        for t in range(1, cost + 1):
            before = layers[t - 1]
            layers[t, :-1] &= before[:-1] | before[near].any(axis=1)
        goal_local = local[goal]
        reached = layers[cost, goal_local]
        layers[cost] = False
        layers[cost, goal_local] = reached
        for t in range(cost - 1, -1, -1):
            after = layers[t + 1]
            layers[t, :-1] &= after[:-1] | after[near].any(axis=1)
        inside = layers[:, :-1]
    width = inside.sum(axis=1)
    return np.where(width == 1, region[inside.argmax(axis=1)], -1).astype(np.int64)
