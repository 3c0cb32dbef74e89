"""Procedurally generated map families beyond the paper's random worlds (no downloads).

``family_map(name, side, seed)`` makes one map of ``side x side`` cells, the same for the same
arguments:

- ``maze``: a depth-first maze of one-cell corridors (walls between the cells of a lattice, reaching
  the map's edge), with 15% of its inner walls knocked out so that corridors meet in cycles, as in
  MovingAI's maze maps;
- ``rooms``: square rooms of 4-7 cells separated by one-cell walls, each wall between neighbouring
  rooms with one or two one-cell doors (a spanning tree of doors, so every room is reachable, plus
  extra doors);
- ``warehouse``: rows of shelf blocks (1-2 cells deep, 3-8 long) with one-cell aisles between them
  and a cross aisle every few blocks, a free ring around;
- ``city``: an open map of rectangular building blocks (2-6 cells a side) on a street grid whose
  streets are 1-3 cells wide.

The trainer mixes them into its world distribution (``EnvConfig.families``) with seeds that have the
top bit of 63 set; evaluation sets use seeds below 2**32, so a held-back test map is never one the
model trained on.
"""

from __future__ import annotations

import numpy as np

from ..errors import ScrimpError
from .grid import GridMap

FAMILIES = ("maze", "rooms", "warehouse", "city")
TRAINING_SEED_BIT = 1 << 62  # training draws family maps only from seeds with this bit set


def family_map(name: str, side: int, seed: int) -> GridMap:
    """One map of family ``name`` (``FAMILIES``), ``side x side`` cells (``side`` >= 9), from ``seed``."""
    if name not in FAMILIES:
        raise ScrimpError(f"unknown map family {name!r}; families: {', '.join(FAMILIES)}")
    if isinstance(side, bool) or not isinstance(side, (int, np.integer)) or side < 9:
        raise ScrimpError(f"a family map needs side >= 9, got {side!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= int(seed) < 2**63:
        raise ScrimpError(f"family map seed must be an integer in 0..2**63-1, got {seed!r}")
    rng = np.random.default_rng([int(seed), FAMILIES.index(name), int(side)])
    blocked = {"maze": _maze, "rooms": _rooms, "warehouse": _warehouse, "city": _city}[name](int(side), rng)
    return GridMap(blocked, name=f"{name}-{side}-{seed}")


def _maze(side: int, rng: np.random.Generator, loops: float = 0.15) -> np.ndarray:
    """The maze is drawn on a lattice with a wall ring, which is then cut off: corridors reach the edge
    of the map (an even side keeps one blocked row and column, the lattice needs an odd one)."""
    inner = side if side % 2 else side - 1
    maze = _lattice_maze(inner + 2, rng, loops)[1:-1, 1:-1]
    blocked = np.ones((side, side), dtype=bool)
    blocked[:inner, :inner] = maze
    return blocked


def _lattice_maze(side: int, rng: np.random.Generator, loops: float) -> np.ndarray:
    n = (side - 1) // 2
    blocked = np.ones((side, side), dtype=bool)
    seen = np.zeros((n, n), dtype=bool)
    stack = [(0, 0)]
    seen[0, 0] = True
    blocked[1, 1] = False
    while stack:
        r, c = stack[-1]
        options = [(r + dr, c + dc) for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1))
                   if 0 <= r + dr < n and 0 <= c + dc < n and not seen[r + dr, c + dc]]
        if not options:
            stack.pop()
            continue
        nr, nc = options[rng.integers(len(options))]
        blocked[2 * nr + 1, 2 * nc + 1] = False
        blocked[r + nr + 1, c + nc + 1] = False  # the wall between the two lattice cells
        seen[nr, nc] = True
        stack.append((nr, nc))
    inner = [tuple(w) for w in np.argwhere(blocked[1 : 2 * n, 1 : 2 * n]) + 1 if (w[0] % 2) != (w[1] % 2)]
    if inner:
        for k in rng.choice(len(inner), int(loops * len(inner)), replace=False):
            blocked[inner[k]] = False
    return blocked


def _cuts(side: int, rng: np.random.Generator, low: int, high: int) -> list[int]:
    """Positions of one-cell walls splitting ``0..side-1`` into spans of ``low..high`` cells."""
    cuts, at = [], -1
    while True:
        at += int(rng.integers(low, high + 1)) + 1
        if at >= side - low:
            return cuts
        cuts.append(at)


def _rooms(side: int, rng: np.random.Generator) -> np.ndarray:
    rows, cols = _cuts(side, rng, 4, 7), _cuts(side, rng, 4, 7)
    blocked = np.zeros((side, side), dtype=bool)
    blocked[rows, :] = True
    blocked[:, cols] = True
    row_spans = list(zip([-1, *rows], [*rows, side]))
    col_spans = list(zip([-1, *cols], [*cols, side]))
    # walls between neighbouring rooms: a random spanning tree gets one door each, the rest a door with probability 0.5
    walls = []
    for i, (r0, r1) in enumerate(row_spans):
        for j, (c0, c1) in enumerate(col_spans):
            if j + 1 < len(col_spans):
                walls.append(((i, j), (i, j + 1), [(r, c1) for r in range(r0 + 1, r1)]))
            if i + 1 < len(row_spans):
                walls.append(((i, j), (i + 1, j), [(r1, c) for c in range(c0 + 1, c1)]))
    parent = {(i, j): (i, j) for i in range(len(row_spans)) for j in range(len(col_spans))}

    def root(x):
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for k in rng.permutation(len(walls)):
        a, b, cells = walls[k]
        joined = root(a) != root(b)
        if joined:
            parent[root(a)] = root(b)
        for _ in range(1 if joined else int(rng.random() < 0.5)):
            blocked[cells[int(rng.integers(len(cells)))]] = False
    return blocked


def _warehouse(side: int, rng: np.random.Generator) -> np.ndarray:
    blocked = np.zeros((side, side), dtype=bool)
    row = 2
    while row < side - 2:
        depth = int(rng.integers(1, 3))
        col, blocks = 2, 0
        while col < side - 2:
            length = min(int(rng.integers(3, 9)), side - 2 - col)
            blocked[row : min(row + depth, side - 2), col : col + length] = True
            blocks += 1
            col += length + (2 if blocks % int(rng.integers(2, 4)) == 0 else 1)  # a wider cross aisle now and then
        row += depth + 1
    return blocked


def _city(side: int, rng: np.random.Generator) -> np.ndarray:
    blocked = np.zeros((side, side), dtype=bool)
    row = int(rng.integers(1, 3))
    while row < side - 2:
        height = int(rng.integers(2, 7))
        col = int(rng.integers(1, 3))
        while col < side - 2:
            width = int(rng.integers(2, 7))
            blocked[row : min(row + height, side - 1), col : min(col + width, side - 1)] = True
            col += width + int(rng.integers(1, 4))
        row += height + int(rng.integers(1, 4))
    return blocked


__all__ = ["FAMILIES", "TRAINING_SEED_BIT", "family_map"]
