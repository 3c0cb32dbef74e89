"""Distance fields: BFS distance from every free cell to a goal, over free cells (other agents ignored).

``DistanceCache`` computes the field of each goal once, batched over all the goals asked for at the same
time (one frontier expansion per BFS layer for all of them together), and keeps it for the next
request. The fields are what the "closer" observation channels, the blocking reward and the expert
heuristics read.
"""

from __future__ import annotations

import heapq

import numpy as np

from ..errors import InstanceError, ScrimpError
from .grid import GridMap

UNREACHABLE = np.int32(np.iinfo(np.int32).max)
"""Distance value of obstacle cells and of cells from which the goal cannot be reached."""

DEFAULT_MAX_BYTES = 1 << 30
"""Default memory bound of a ``DistanceCache`` (1 GiB: about 250 fields of a 1024x1024 map, 4,000 of a 256x256 one)."""

# Moves in action order (up, down, left, right); the stay action is not a move.
_MOVES = np.array([[-1, 0], [1, 0], [0, -1], [0, 1]], dtype=np.int64)


class FreeCellGraph:
    """The free cells of a map as a compact graph: cell ``k`` has up to 4 neighbours ``neighbours[k]``.

    Missing neighbours point at the sentinel index ``K`` (= number of free cells), so a gather never
    needs a mask.
    """

    def __init__(self, grid: GridMap) -> None:
        self.grid = grid
        free = ~grid.obstacles
        self.cells = np.argwhere(free).astype(np.int64)  # (K, 2) row-major
        self.num_cells = len(self.cells)
        self.index = np.full(grid.shape, self.num_cells, dtype=np.int64)  # (H, W): compact id or K
        self.index[free] = np.arange(self.num_cells)
        targets = self.cells[:, None, :] + _MOVES[None, :, :]  # (K, 4, 2)
        ok = grid.is_free(targets)
        rows = np.where(ok, targets[..., 0], 0)
        cols = np.where(ok, targets[..., 1], 0)
        self.neighbours = np.where(ok, self.index[rows, cols], self.num_cells)  # (K, 4)
        self._adjacency: list[list[int]] | None = None

    def adjacency(self) -> list[list[int]]:
        """Neighbour lists as plain Python lists, for the scalar searches (A*)."""
        if self._adjacency is None:
            k = self.num_cells
            self._adjacency = [[int(n) for n in row if n != k] for row in self.neighbours]
        return self._adjacency


def bfs_fields(blocked: np.ndarray, sources: np.ndarray, chunk: int = 32, out: np.ndarray | None = None) -> np.ndarray:
    """BFS distance fields over the free cells of a bordered grid, one per source cell.

    ``blocked`` is an ``(H, W)`` bool grid whose outermost ring is blocked (a padded map), ``sources``
    ``(G,)`` flat indices of free cells. Returns ``(G, H, W)`` int32 with ``UNREACHABLE`` on blocked and
    cut-off cells (written into ``out`` when given). Frontier-based and vectorized over all sources of a
    chunk: each BFS layer expands the frontiers of ``chunk`` searches in one step, neighbours are fixed
    flat offsets (the blocked ring keeps them in range), a cell is new when its distance is still
    unset, and a layer's duplicates are removed by sorting it, which also keeps the next layer's
    reads and writes in address order. The distances are written straight into the output: no
    scratch beyond it. Measured on 2 cores: the same speed as a sort-free dedupe on 40x40 and 256x256
    maps; on 1024x1024 at 15% obstacles 65-110 ms per field.
    """
    height, width = blocked.shape
    cells = height * width
    sources = np.asarray(sources, dtype=np.int64).reshape(-1)
    if out is None:
        out = np.empty((len(sources), height, width), dtype=np.int32)
    offsets = np.array([-width, width, -1, 1], dtype=np.int64)
    unset = np.where(blocked.ravel(), np.int32(-1), UNREACHABLE)  # -1: blocked, never new
    for first in range(0, len(sources), chunk):
        batch = sources[first : first + chunk]
        count = len(batch)
        dist = out[first : first + count].reshape(-1)  # a view: distances land in the output
        dist.reshape(count, cells)[:] = unset  # broadcast: no tiled copy
        frontier = np.arange(count, dtype=np.int64) * cells + batch
        dist[frontier] = 0
        layer = 0
        while len(frontier):
            layer += 1
            candidates = (frontier[:, None] + offsets).ravel()
            candidates = candidates[dist[candidates] == UNREACHABLE]
            if not len(candidates):
                break
            candidates.sort()
            fresh = np.empty(len(candidates), dtype=bool)
            fresh[0] = True
            np.not_equal(candidates[1:], candidates[:-1], out=fresh[1:])
            frontier = candidates[fresh]
            dist[frontier] = layer
        dist[dist < 0] = UNREACHABLE
    return out


class DistanceCache:
    """Per-goal BFS distance fields of one map, computed once per goal and kept.

    ``slots(goals)`` returns, for an ``(N, 2)`` array of goal cells, the index of each goal's field,
    computing all missing fields in one batched BFS. ``fields[slot, r, c]`` is the number of moves from
    ``(r, c)`` to the goal, ``UNREACHABLE`` on obstacles and cut-off cells. The fields are stored with a
    border of ``padding`` ``UNREACHABLE`` cells on every side (``padded``), so that windows around any
    cell of the map can be gathered without bounds checks; ``fields`` is the unpadded view.

    The store grows as needed, up to ``max_bytes`` (default ``DEFAULT_MAX_BYTES``, 1 GiB) and
    ``max_fields``: when a request would go past either, the fields it does not ask for are dropped
    first, so lifelong runs with ever new goals stay within the bound. The goals of one request are
    always served, even when their fields alone are more than the bound (``nbytes`` says what is held).
    """

    def __init__(self, grid: GridMap, max_fields: int = 4096, padding: int = 6, max_bytes: int | None = None) -> None:
        if isinstance(max_fields, bool) or not isinstance(max_fields, (int, np.integer)) or max_fields < 1:
            raise ScrimpError(f"max_fields must be an integer >= 1, got {max_fields!r}")
        max_bytes = DEFAULT_MAX_BYTES if max_bytes is None else max_bytes
        if isinstance(max_bytes, bool) or not isinstance(max_bytes, (int, np.integer)) or max_bytes < 1:
            raise ScrimpError(f"max_bytes must be a positive integer (bytes), got {max_bytes!r}")
        self.max_bytes = int(max_bytes)
        if padding < 1:
            raise ScrimpError(f"padding must be >= 1 (the BFS needs a blocked border), got {padding}")
        self._max_fields = int(max_fields)
        self.padding = padding
        self._bind(grid)
        self.padded = np.empty((0, grid.height + 2 * padding, grid.width + 2 * padding), dtype=np.int32)
        self._heuristics: dict[int, list[int]] = {}
        self.computed = 0  # number of BFS runs so far (for tests and benchmarks)

    def _bind(self, grid: GridMap) -> None:
        self.grid = grid
        self._graph: FreeCellGraph | None = None
        self._slot_map = np.full(grid.height * grid.width, -1, dtype=np.int64)  # flat goal cell -> slot
        self._size = 0

    def __len__(self) -> int:
        return self._size

    @property
    def field_bytes(self) -> int:
        """Bytes of one stored (padded) field."""
        return int(np.prod(self.padded.shape[1:])) * self.padded.itemsize

    @property
    def max_fields(self) -> int:
        """How many fields the bounds allow (``max_fields`` and ``max_bytes``, whichever is fewer)."""
        return max(1, min(self._max_fields, self.max_bytes // self.field_bytes))

    @property
    def nbytes(self) -> int:
        """Bytes the store holds now (stored fields and the room allocated for more)."""
        return int(self.padded.nbytes)

    @property
    def graph(self) -> FreeCellGraph:
        """The map's free cells as a graph (built on first use: only the A* searches need it)."""
        if self._graph is None:
            self._graph = FreeCellGraph(self.grid)
        return self._graph

    @property
    def fields(self) -> np.ndarray:
        """``(G, H, W)`` view of the stored fields, without the padding."""
        p = self.padding
        return self.padded[:, p : p + self.grid.height, p : p + self.grid.width]

    def slots(self, goals: np.ndarray) -> np.ndarray:
        goals = np.asarray(goals, dtype=np.int64).reshape(-1, 2)
        flat = goals[:, 0] * self.grid.width + goals[:, 1]
        inside = self.grid.in_bounds(goals)
        slots = self._slot_map[np.where(inside, flat, 0)]
        if not inside.all() or np.any(slots < 0):
            free = self.grid.is_free(goals)
            if not free.all():
                bad = goals[np.argmin(free)]
                raise InstanceError(f"goal cell {tuple(int(v) for v in bad)} is an obstacle or outside the map")
            self._add(np.unique(flat[slots < 0]), keep=flat)
            slots = self._slot_map[flat]
        return slots

    def field(self, goal: tuple[int, int] | np.ndarray) -> np.ndarray:
        """The ``(H, W)`` distance field of one goal cell (read-only view)."""
        slot = self.slots(np.asarray(goal).reshape(1, 2))[0]  # may grow the store: before reading it
        view = self.fields[slot]
        view.setflags(write=False)
        return view

    def distances(self, goals: np.ndarray, cells: np.ndarray) -> np.ndarray:
        """Distance from ``cells[i]`` to ``goals[i]`` for each i: ``(N,)`` int32."""
        cells = np.asarray(cells, dtype=np.int64).reshape(-1, 2)
        slots = self.slots(goals)  # may grow the store: before reading self.padded
        p = self.padding
        return self.padded[slots, cells[:, 0] + p, cells[:, 1] + p]

    def heuristic(self, slot: int) -> list[int]:
        """The field of ``slot`` over the compact free-cell ids, as a Python list (for A*)."""
        values = self._heuristics.get(slot)
        if values is None:
            cells = self.graph.cells
            p = self.padding
            values = self._heuristics[slot] = self.padded[slot, cells[:, 0] + p, cells[:, 1] + p].tolist()
        return values

    def ensure_padding(self, padding: int) -> None:
        """Re-store the fields with at least ``padding`` cells of border."""
        if padding <= self.padding:
            return
        old, p = self.fields[: self._size], padding
        self.padding = padding
        self.padded = np.full((len(old), self.grid.height + 2 * p, self.grid.width + 2 * p), UNREACHABLE, dtype=np.int32)
        self.fields[:] = old

    def clear(self) -> None:
        """Forget every field and give back their memory."""
        self._slot_map.fill(-1)
        self._size = 0
        self._heuristics.clear()
        self.padded = self.padded[:0].copy()

    def rebase(self, grid: GridMap, changed: np.ndarray) -> None:
        """Move to ``grid``, which differs from the current map only inside the bool mask ``changed``.

        Only valid when the changed region is walled off from the rest (tiled worlds): the fields of
        goals outside it stay exact, those of goals inside it are dropped.
        """
        if grid.shape != self.grid.shape:
            raise ScrimpError(f"rebase needs a map of the same shape {self.grid.shape}, got {grid.shape}")
        keep = np.flatnonzero((self._slot_map >= 0) & ~np.asarray(changed, dtype=bool).ravel())
        self._compact(keep)
        slot_map, size = self._slot_map, self._size
        self._bind(grid)
        self._slot_map, self._size = slot_map, size

    def _add(self, missing: np.ndarray, keep: np.ndarray) -> None:
        if self._size + len(missing) > self.max_fields:
            self._compact(keep)
        width, p = self.grid.width, self.padding
        start = self._size
        needed = start + len(missing)
        if needed > len(self.padded):
            room = max(needed, min(2 * len(self.padded), self.max_fields))  # doubling, but never past the bound for nothing
            grown = np.empty((room, *self.padded.shape[1:]), dtype=np.int32)  # every slot is written whole before it is read
            grown[:start] = self.padded[:start]
            self.padded = grown
        padded_width = self.padded.shape[2]
        sources = (missing // width + p) * padded_width + missing % width + p
        bfs_fields(self.grid.padded(p), sources, out=self.padded[start:needed])
        self._slot_map[missing] = np.arange(start, needed)
        self._size = needed
        self.computed += len(missing)

    def _compact(self, keep: np.ndarray) -> None:
        """Drop every field whose goal is not in ``keep`` (flat cells), packing the rest to the front."""
        keep = np.unique(keep)
        kept_flat = keep[self._slot_map[keep] >= 0]
        kept_slots = self._slot_map[kept_flat]
        self.padded[: len(kept_slots)] = self.padded[kept_slots]
        self._slot_map.fill(-1)
        self._slot_map[kept_flat] = np.arange(len(kept_flat))
        self._size = len(kept_flat)
        self._heuristics.clear()


def path_length_avoiding(
    graph: FreeCellGraph, heuristic: list[int], start: tuple[int, int], blocked: tuple[int, int], bound: int
) -> int | None:
    """Shortest path length from ``start`` to the goal of ``field`` with the cell ``blocked`` removed.

    A* whose heuristic is the goal's own distance field over the compact free-cell ids
    (``DistanceCache.heuristic``): the exact distance without the blocked cell, admissible and
    consistent for the blocked problem, and exact wherever the block does not matter, so the search
    walks straight down an unaffected shortest path). Returns ``None`` when the goal cannot be reached
    within ``bound`` moves.
    """
    index = graph.index
    start_id = int(index[start])
    blocked_id = int(index[blocked])
    if start_id == graph.num_cells or start_id == blocked_id:
        return None
    adjacency = graph.adjacency()
    h_start = heuristic[start_id]
    if h_start == UNREACHABLE or h_start > bound:
        return None
    # ties on f go to the deepest node first (-g in the key): with a near-exact heuristic the search
    # then dives down an equally short detour instead of sweeping the whole band of equal f
    best = {start_id: 0}
    heap = [(h_start, 0, start_id)]
    while heap:
        f, negative_g, cell = heapq.heappop(heap)
        g = -negative_g
        if f > bound:
            return None
        if g > best.get(cell, g):
            continue
        if f == g:  # heuristic 0: this is the goal
            return g
        for nxt in adjacency[cell]:
            if nxt == blocked_id:
                continue
            ng = g + 1
            if ng < best.get(nxt, 1 << 30):
                hn = heuristic[nxt]
                if hn == UNREACHABLE:
                    continue
                best[nxt] = ng
                heapq.heappush(heap, (ng + hn, -ng, nxt))
    return None
