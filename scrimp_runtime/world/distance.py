"""Distance fields: BFS distance from every free cell to a goal, over free cells (other agents ignored).

``DistanceCache`` holds, per goal, the distances its readers ask for, in 32x32 tiles of int32, and
computes them when first read. On maps of up to ``FULL_FIELD_CELLS`` free cells a goal's field is
computed whole (one BFS). On larger maps, with the compiled searches, a read of cells whose distance
is not known yet runs an A* from the goal towards them (``_bfs.search``) that settles those cells, the
cells around them and the cells about a shortest path from them to the goal, and stores only the tiles
it reached: an agent walking to its goal reads settled cells until it strays, and then its next read
searches again. The fields are what the "closer" observation channels, the shield, the blocking
reward and the expert heuristics read.
"""

from __future__ import annotations

import heapq
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from ..errors import InstanceError, ScrimpError
from .grid import GridMap

try:  # the compiled searches (an optional extension, built by the install when a C compiler is there)
    from . import _bfs
except ImportError:  # pragma: no cover - exercised where no compiler was available
    _bfs = None

UNREACHABLE = np.int32(np.iinfo(np.int32).max)
"""Distance value of obstacle cells and of cells from which the goal cannot be reached."""

RECENT_GOAL_ARRAYS = 4
"""``DistanceCache.slots`` remembers its answers for this many goal arrays (until slots are renumbered),
``DistanceCache.whole_fields`` its offsets for this many slot arrays (until a field changes)."""

DEFAULT_MAX_BYTES = 1 << 30
"""Default memory bound of a ``DistanceCache`` (1 GiB: about 250 whole fields of a 1024x1024 map,
4,000 of a 256x256 one; on maps past ``FULL_FIELD_CELLS`` a goal holds only the tiles its agent needs)."""

TILE = 32
"""Side of the square tiles the distances are stored in (a tile of int32 is one 4 KiB page)."""

FULL_FIELD_CELLS = 1 << 16
"""Maps with at most this many free cells get whole fields; larger ones the searches towards the readers."""

_MIN_TILES = 16  # a goal of a large map keeps at least this many tiles about its readers
_RESERVE_FROM = 64 << 20  # a tile pool past this size reserves room up to the bound instead of doubling
_UNKNOWN = np.int32(-2)  # a stored value: not computed yet (never returned)
_UNREACHABLE_TILE, _UNKNOWN_TILE = 0, 1  # the two shared tiles at the front of the pool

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
        self.bordered_index = np.pad(self.index, 1, constant_values=self.num_cells)  # (H + 2, W + 2): K off the map too
        targets = self.cells[:, None, :] + _MOVES[None, :, :]  # (K, 4, 2)
        ok = grid.is_free(targets)
        rows = np.where(ok, targets[..., 0], 0)
        cols = np.where(ok, targets[..., 1], 0)
        self.neighbours = np.ascontiguousarray(np.where(ok, self.index[rows, cols], self.num_cells))  # (K, 4)
        self._adjacency: list[list[int]] | None = None
        self._scratch: tuple[np.ndarray, np.ndarray] | None = None
        self._generation = 0

    def adjacency(self) -> list[list[int]]:
        """Neighbour lists as plain Python lists, for the scalar searches (A*)."""
        if self._adjacency is None:
            k = self.num_cells
            self._adjacency = [[int(n) for n in row if n != k] for row in self.neighbours]
        return self._adjacency

    def scratch(self, searches: int = 1) -> tuple[np.ndarray, np.ndarray, int]:
        """``(best, stamp, generation)`` for ``searches`` compiled A* (``_bfs.avoiding``, ``avoiding_many``):
        K-entry buffers kept between calls, never cleared (a cell is search k's when its stamp is
        ``generation + 2k`` or one more)."""
        if self._scratch is None or self._generation + 2 * searches >= 2**32 - 4:
            self._scratch = (np.zeros(self.num_cells, dtype=np.int32), np.zeros(self.num_cells, dtype=np.uint32))
            self._generation = 1
        else:
            self._generation += 2
        generation = self._generation
        self._generation += 2 * (searches - 1)
        return (*self._scratch, generation)


def bfs_fields(blocked: np.ndarray, sources: np.ndarray, chunk: int = 32, out: np.ndarray | None = None, compiled: bool = True) -> np.ndarray:
    """BFS distance fields over the free cells of a bordered grid, one per source cell.

    ``blocked`` is an ``(H, W)`` bool grid whose outermost ring is blocked (a padded map), ``sources``
    ``(G,)`` flat indices of free cells. Returns ``(G, H, W)`` int32 with ``UNREACHABLE`` on blocked and
    cut-off cells (written into ``out`` when given). Frontier-based and vectorized over all sources of a
    chunk: each BFS layer expands the frontiers of ``chunk`` searches in one step, neighbours are fixed
    flat offsets (the blocked ring keeps them in range), a cell is new when its distance is still
    unset, and a layer's duplicates are removed by sorting it, which also keeps the next layer's
    reads and writes in address order. The distances are written straight into the output: no
    scratch beyond it. Measured on 2 cores: the same speed as a sort-free dedupe on 40x40 and 256x256
    maps; on 1024x1024 at 15% obstacles 65-110 ms per field. With the compiled extension (and
    ``compiled``) a plain queue BFS in C computes the same fields, 20-25 ms per 1024x1024 field.
    """
    height, width = blocked.shape
    cells = height * width
    sources = np.asarray(sources, dtype=np.int64).reshape(-1)
    if out is None:
        out = np.empty((len(sources), height, width), dtype=np.int32)
    if _bfs is not None and compiled and len(sources) and out.flags.c_contiguous:
        _bfs.fields(np.ascontiguousarray(blocked, dtype=np.uint8), width, sources, out)
        return out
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
    """Per-goal BFS distances on one map, computed when first read and kept, within a memory bound.

    ``slots(goals)`` gives each goal of an ``(N, 2)`` array a slot (no search yet); ``at(slots, rows,
    cols)`` reads the distances of the cells ``(rows, cols)`` to the goals of ``slots`` (arrays that
    broadcast together; cells off the map or blocked read ``UNREACHABLE``, as do cells cut off from the
    goal), computing what is missing first; ``distances(goals, cells)`` does both for pairs, and
    ``field(goal)`` returns a goal's whole ``(H, W)`` field. Every value read is the exact BFS
    distance: what differs between maps is only how much of a field is kept (module docstring).

    Memory: the tiles are bounded by ``max_bytes`` (default ``DEFAULT_MAX_BYTES``, 1 GiB) and the goals
    by ``max_fields``. When a read needs room past the bound, the tiles of the goals read longest ago
    are given back first (their goals keep their slots and are searched again when read); goals past
    ``max_fields`` lose their slots, the goals of the request being served kept. What one read needs
    is always served, even past the bound (``nbytes`` says what is held).
    """

    def __init__(self, grid: GridMap, max_fields: int = 4096, padding: int = 6, max_bytes: int | None = None, threads: int = 1) -> None:
        if isinstance(max_fields, bool) or not isinstance(max_fields, (int, np.integer)) or max_fields < 1:
            raise ScrimpError(f"max_fields must be an integer >= 1, got {max_fields!r}")
        max_bytes = DEFAULT_MAX_BYTES if max_bytes is None else max_bytes
        if isinstance(max_bytes, bool) or not isinstance(max_bytes, (int, np.integer)) or max_bytes < 1:
            raise ScrimpError(f"max_bytes must be a positive integer (bytes), got {max_bytes!r}")
        if isinstance(padding, bool) or not isinstance(padding, (int, np.integer)) or not 1 <= padding <= TILE:
            raise ScrimpError(f"padding must be an integer in 1..{TILE} (the widest window around a cell that is read), got {padding!r}")
        if isinstance(threads, bool) or not isinstance(threads, (int, np.integer)) or threads < 1:
            raise ScrimpError(f"threads must be an integer >= 1, got {threads!r}")
        self.max_bytes = int(max_bytes)
        self.max_fields = int(max_fields)
        self.threads = int(threads)  # searches run at once (the compiled search releases the GIL)
        self._pool_of_threads: ThreadPoolExecutor | None = None
        self.padding = int(padding)
        # A search settles the cells whose distance plus heuristic is within this of the farthest
        # reader's: a window of ``padding`` around every cell of a shortest path, with room to stray.
        self.margin = 2 * self.padding + 8
        self.computed = 0  # searches run so far (for tests and benchmarks)
        self._tick = 0
        self._bind(grid)
        self._reset_store()

    # ------------------------------------------------------------------ map
    def _bind(self, grid: GridMap) -> None:
        self.grid = grid
        self._graph: FreeCellGraph | None = None
        height, width = grid.shape
        self._lazy = _bfs is not None and grid.num_free > FULL_FIELD_CELLS
        if self._lazy:  # 32x32 tiles with a border of whole blocked tiles
            self._border, self._tile_h, self._tile_w = TILE, TILE, TILE
            self._tiles_high, self._tiles_wide = -(-height // TILE) + 2, -(-width // TILE) + 2
        else:  # one "tile" per goal: the whole field, row-major, with a border of ``padding`` cells
            self._border, self._tile_h, self._tile_w = self.padding, height + 2 * self.padding, width + 2 * self.padding
            self._tiles_high = self._tiles_wide = 1
        self._span = (self._tiles_high * self._tile_h, self._tiles_wide * self._tile_w)
        self._tile_cells = self._tile_h * self._tile_w
        blocked = np.ones(self._span, dtype=bool)
        blocked[self._border : self._border + height, self._border : self._border + width] = grid.obstacles
        self._blocked = self._tiled(blocked)  # (tiles, cells of a tile) bool
        self._blocked_bytes = self._blocked.astype(np.uint8).tobytes()
        # a goal's tiles before anything is known: all-blocked (and border) tiles read UNREACHABLE
        self._template = np.where(self._blocked.all(axis=1), _UNREACHABLE_TILE, _UNKNOWN_TILE).astype(np.int32)
        self._scratch: list[tuple[np.ndarray, np.ndarray]] = []  # per search thread: distances, stamps
        self._generation: list[int] = []

    def _tiled(self, cells: np.ndarray) -> np.ndarray:
        """A map-sized array (with the border) in tile-major order: ``(tiles, cells of a tile)``."""
        th, tw = self._tile_h, self._tile_w
        return cells.reshape(self._tiles_high, th, self._tiles_wide, tw).transpose(0, 2, 1, 3).reshape(-1, th * tw).copy()

    def _reset_store(self) -> None:
        self._slot_map = np.full(self.grid.height * self.grid.width, -1, dtype=np.int64)  # flat goal cell -> slot
        self._shape_u64 = np.array(self.grid.shape, dtype=np.uint64)  # slots' bounds check
        self._goal_of = np.zeros(0, dtype=np.int64)  # slot -> flat goal cell
        self._table = np.zeros((0, len(self._template)), dtype=np.int32)  # slot -> pool index of each tile
        self._complete = np.zeros(0, dtype=bool)  # slot -> every tile known
        self._last_read = np.zeros(0, dtype=np.int64)  # slot -> tick of its last read
        self._owned: list[np.ndarray] = []  # slot -> the pool tiles it owns
        self._size = 0
        self._pool = np.empty((2, self._tile_cells), dtype=np.int32)
        self._pool[_UNREACHABLE_TILE] = UNREACHABLE
        self._pool[_UNKNOWN_TILE] = _UNKNOWN
        self._pool_used = 2
        self._free: list[np.ndarray] = []  # runs of pool tiles given back
        self._free_count = 0
        self._heuristics: dict[int, np.ndarray] = {}
        self._recent_slots: dict[bytes, np.ndarray] = {}  # goals' bytes -> their slots (slots()), until slots are renumbered
        self._recent_whole: dict[bytes, np.ndarray] = {}  # slots' bytes -> their whole fields' offsets (whole_fields()), until a field changes

    def __len__(self) -> int:
        return self._size

    @property
    def field_bytes(self) -> int:
        """Bytes of one whole field (its tiles that hold a free cell)."""
        return int(np.count_nonzero(self._template == _UNKNOWN_TILE)) * self._tile_cells * 4

    @property
    def tiles_held(self) -> int:
        """Tiles of distances held for the goals now (not counting the room given back)."""
        return self._pool_used - 2 - self._free_count

    @property
    def held_bytes(self) -> int:
        """Bytes of the distance tiles held for the goals now."""
        return self.tiles_held * self._tile_cells * 4

    @property
    def nbytes(self) -> int:
        """Bytes the cache holds now: the tiles written so far (given-back ones included: they are reused), the
        tables and the search scratch. Room for tiles not yet written is reserved, not taken."""
        scratch = sum(a.nbytes + b.nbytes for a, b in self._scratch)
        return int(self._pool_used * self._tile_cells * 4 + self._table.nbytes + self._slot_map.nbytes + scratch)

    @property
    def graph(self) -> FreeCellGraph:
        """The map's free cells as a graph (built on first use: only the searches of the planners need it)."""
        if self._graph is None:
            self._graph = FreeCellGraph(self.grid)
        return self._graph

    # ------------------------------------------------------------------ reading
    def slots(self, goals: np.ndarray) -> np.ndarray:
        """The slot of each goal of an ``(N, 2)`` array (new goals get one; nothing is computed yet).

        The answers for the last few goal arrays are remembered until slots are renumbered (``_compact``,
        ``clear``): a planner's step asks for the same team's goals three or four times (its observations,
        priorities, shield): 1.4-1.7 us a call instead of 12.5-14 us for 16 to 64 goals."""
        goals = np.asarray(goals, dtype=np.int64).reshape(-1, 2)
        key = goals.tobytes()
        known = self._recent_slots.get(key)
        if known is not None:
            return known.copy()
        slots = self._slots(goals)
        if len(self._recent_slots) >= RECENT_GOAL_ARRAYS:
            self._recent_slots.clear()
        self._recent_slots[key] = slots.copy()
        return slots

    def _slots(self, goals: np.ndarray) -> np.ndarray:
        flat = goals[:, 0] * self.grid.width + goals[:, 1]
        inside = (goals.view(np.uint64) < self._shape_u64).all(axis=1)  # in bounds (a negative word is huge as unsigned)
        slots = self._slot_map[np.where(inside, flat, 0)]
        if not inside.all() or (slots < 0).any():
            free = self.grid.is_free(goals)
            if not free.all():
                bad = goals[np.argmin(free)]
                raise InstanceError(f"goal cell {tuple(int(v) for v in bad)} is an obstacle or outside the map")
            self._add(np.unique(flat[slots < 0]), keep=flat)
            slots = self._slot_map[flat]
        return slots

    def at(self, slots: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """int32 distances of the cells ``(rows, cols)`` to the goals of ``slots`` (broadcast together).

        Cells off the map (by any amount) or on obstacles read ``UNREACHABLE``."""
        slots = np.asarray(slots, dtype=np.int64)
        self._tick += 1
        self._last_read[slots] = self._tick
        tile, inner = self._locate(rows, cols)
        flat = self._table[slots, tile] * self._tile_cells + inner
        values = self._pool.reshape(-1)[flat]
        missing = values == _UNKNOWN
        if missing.any():
            shape = values.shape
            values, missing = values.reshape(-1), missing.reshape(-1)  # (a scalar read too)
            slots, tile, inner = (np.broadcast_to(a, shape).reshape(-1)[missing] for a in (slots, tile, inner))
            self._fill(slots, tile, inner)
            values[missing] = self._pool.reshape(-1)[self._table[slots, tile] * self._tile_cells + inner]
            values[missing & (values == _UNKNOWN)] = UNREACHABLE  # only blocked cells of tiles no search reached
            values = values.reshape(shape)
        return values

    def _locate(self, rows: np.ndarray, cols: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(tile, cell within the tile)`` of map cells; off the map, a cell of the border (UNREACHABLE)."""
        # np.minimum/np.maximum, not np.clip: its wrapper costs more than the read on small maps
        rows = np.minimum(np.maximum(np.asarray(rows, dtype=np.int64) + self._border, 0), self._span[0] - 1)
        cols = np.minimum(np.maximum(np.asarray(cols, dtype=np.int64) + self._border, 0), self._span[1] - 1)
        if not self._lazy:
            return np.zeros_like(rows), rows * self._tile_w + cols
        return (rows >> 5) * self._tiles_wide + (cols >> 5), ((rows & (TILE - 1)) << 5) + (cols & (TILE - 1))

    def _goal_cells(self, slots: np.ndarray) -> np.ndarray:
        """The goal of each slot as a cell of the stored layout (tile-major on large maps)."""
        goals = self._goal_of[slots]
        tile, inner = self._locate(goals // self.grid.width, goals % self.grid.width)
        return tile * self._tile_cells + inner

    def distances(self, goals: np.ndarray, cells: np.ndarray) -> np.ndarray:
        """Distance from ``cells[i]`` to ``goals[i]`` for each i: ``(N,)`` int32."""
        cells = np.asarray(cells, dtype=np.int64).reshape(-1, 2)
        return self.at(self.slots(goals), cells[:, 0], cells[:, 1])

    def field(self, goal: tuple[int, int] | np.ndarray) -> np.ndarray:
        """The whole ``(H, W)`` distance field of one goal cell (read-only)."""
        slot = int(self.slots(np.asarray(goal).reshape(1, 2))[0])
        self._make_complete(slot)
        tiles = self._pool[self._table[slot]].reshape(self._tiles_high, self._tiles_wide, self._tile_h, self._tile_w)
        whole = tiles.transpose(0, 2, 1, 3).reshape(self._span)
        b = self._border
        out = whole[b : b + self.grid.height, b : b + self.grid.width].copy()
        out.setflags(write=False)
        return out

    def whole_fields(self, slots: np.ndarray) -> tuple[np.ndarray, np.ndarray, tuple[int, int], int] | None:
        """The whole fields of ``slots`` where the map keeps whole fields (else ``None``), read in place:
        ``(pool, offsets, shape, border)``, the field of ``slots[k]`` being the ``shape[0] * shape[1]``
        ``pool`` entries from ``offsets[k]`` on, row-major over the map with a blocked border of ``border``
        cells (INT32_MAX where the goal cannot be reached). Valid until the cache next computes a field.

        The offsets of the last few slot arrays are remembered (read-only) until a field is stored or
        given back or the slots are renumbered: a planner's step reads its team's fields twice (the
        shield, the blocking term)."""
        if self._lazy:
            return None
        slots = np.asarray(slots, dtype=np.int64)
        key = slots.tobytes()
        offsets = self._recent_whole.get(key)
        if offsets is None:
            missing = ~self._complete[slots]
            if missing.any():
                self._fill_whole(np.unique(slots[missing]))
            offsets = self._table[slots, 0].astype(np.int64) * self._tile_cells
            offsets.setflags(write=False)
            if len(self._recent_whole) >= RECENT_GOAL_ARRAYS:
                self._recent_whole.clear()
            self._recent_whole[key] = offsets
        self._tick += 1
        self._last_read[slots] = self._tick
        return self._pool.reshape(-1), offsets, (self._tile_h, self._tile_w), self._border

    def heuristic_field(self, slot: int) -> np.ndarray:
        """The whole field of ``slot`` over the compact free-cell ids, ``(K,)`` int32 (read-only, kept)."""
        values = self._heuristics.get(slot)
        if values is None:
            self._make_complete(slot)
            cells = self.graph.cells
            values = self._heuristics[slot] = np.ascontiguousarray(self.at(slot, cells[:, 0], cells[:, 1]), dtype=np.int32)
            values.setflags(write=False)
        return values

    def heuristic(self, slot: int) -> list[int]:
        """``heuristic_field(slot)`` as a Python list, for the scalar searches written in Python."""
        return self.heuristic_field(slot).tolist()

    # ------------------------------------------------------------------ lifetime
    def clear(self) -> None:
        """Forget every field and give back their memory."""
        self._reset_store()
        self._scratch, self._generation = [], []

    def rebase(self, grid: GridMap, changed: np.ndarray) -> None:
        """Move to ``grid``, which differs from the current map only inside the bool mask ``changed``.

        Only valid when the changed region is walled off from the rest (tiled worlds): the distances of
        goals outside it stay exact, those of goals inside it are dropped.
        """
        if grid.shape != self.grid.shape:
            raise ScrimpError(f"rebase needs a map of the same shape {self.grid.shape}, got {grid.shape}")
        keep = np.flatnonzero((self._slot_map >= 0) & ~np.asarray(changed, dtype=bool).ravel())
        self._compact(keep)
        state = (self._slot_map, self._goal_of, self._table, self._complete, self._last_read, self._owned, self._size)
        self._bind(grid)
        self._slot_map, self._goal_of, self._table, self._complete, self._last_read, self._owned, self._size = state
        # tiles that were all obstacle may now hold free cells: those of partly known goals are unknown
        # (a whole field stays whole: the changed region is walled off from its goal)
        opened = (self._template == _UNKNOWN_TILE)[None, :] & (self._table[: self._size] == _UNREACHABLE_TILE)
        opened &= ~self._complete[: self._size, None]
        self._table[: self._size][opened] = _UNKNOWN_TILE
        self._heuristics.clear()

    # ------------------------------------------------------------------ slots
    def _add(self, missing: np.ndarray, keep: np.ndarray) -> None:
        row_bytes = self._table.itemsize * self._table.shape[1] + 8 + 1 + 8  # table, goal, complete, last read
        grow_by = max(0, self._size + len(missing) - len(self._goal_of)) * row_bytes
        if self._size + len(missing) > self.max_fields or (grow_by and self.nbytes + grow_by > self.max_bytes):
            self._compact(keep)  # drop the goals this request does not name (lifelong runs stay bounded)
        start, needed = self._size, self._size + len(missing)
        if needed > len(self._goal_of):
            room = max(needed, min(2 * len(self._goal_of), self.max_fields, (self.max_bytes - self.nbytes) // row_bytes))
            grow = room - len(self._goal_of)
            self._goal_of = np.concatenate([self._goal_of, np.zeros(grow, dtype=np.int64)])
            self._table = np.concatenate([self._table, np.zeros((grow, self._table.shape[1]), dtype=np.int32)])
            self._complete = np.concatenate([self._complete, np.zeros(grow, dtype=bool)])
            self._last_read = np.concatenate([self._last_read, np.zeros(grow, dtype=np.int64)])
        self._goal_of[start:needed] = missing
        self._table[start:needed] = self._template
        self._complete[start:needed] = False
        self._last_read[start:needed] = self._tick
        self._owned.extend(np.zeros(0, dtype=np.int64) for _ in missing)
        self._slot_map[missing] = np.arange(start, needed)
        self._size = needed
        if not self._lazy:  # whole fields: computed now, batched
            self._fill_whole(np.arange(start, needed))

    def _compact(self, keep: np.ndarray) -> None:
        """Drop every goal not in ``keep`` (flat cells), packing the rest to the front."""
        keep = np.unique(keep)
        kept_flat = keep[self._slot_map[keep] >= 0]
        kept = self._slot_map[kept_flat]
        for slot in np.setdiff1d(np.arange(self._size), kept):
            self._give_back(int(slot))
        n = len(kept)
        self._goal_of[:n], self._table[:n] = self._goal_of[kept], self._table[kept]
        self._complete[:n], self._last_read[:n] = self._complete[kept], self._last_read[kept]
        self._owned = [self._owned[s] for s in kept]
        self._slot_map.fill(-1)
        self._slot_map[kept_flat] = np.arange(n)
        self._size = n
        self._heuristics.clear()
        self._recent_slots.clear()
        self._recent_whole.clear()

    # ------------------------------------------------------------------ tiles
    def _give_back(self, slot: int) -> None:
        self._recent_whole.clear()  # (every change of a field's tiles passes here: stored, given back)
        owned = self._owned[slot]
        if len(owned):
            self._free.append(owned)
            self._free_count += len(owned)
        self._owned[slot] = owned[:0]
        self._table[slot] = self._template
        self._complete[slot] = False
        self._heuristics.pop(slot, None)

    def _take(self, count: int, reading: np.ndarray) -> np.ndarray:
        """``count`` pool tiles: given-back ones first, then new room within the bound; past it, the
        tiles of the goals read longest ago (not those of ``reading``) are given back, and only then
        does the pool grow past the bound."""
        tile_bytes = self._tile_cells * 4
        bound = max(2, self._tile_bound())
        if self._free_count < count and self._pool_used + count - self._free_count > bound:
            others = np.setdiff1d(np.flatnonzero([len(o) > 0 for o in self._owned]), reading)
            for slot in others[np.argsort(self._last_read[others], kind="stable")]:
                if self._free_count >= count or self._pool_used + count - self._free_count <= bound:
                    break
                self._give_back(int(slot))
        taken = []
        while count and self._free:
            run = self._free.pop()
            taken.append(run[:count])
            if len(run) > count:
                self._free.append(run[count:])
            self._free_count -= len(taken[-1])
            count -= len(taken[-1])
        if count:
            needed = self._pool_used + count
            if needed > len(self._pool):
                room = max(needed, min(2 * len(self._pool), bound) if len(self._pool) < bound else 2 * len(self._pool))
                if room * tile_bytes > _RESERVE_FROM:  # reserve up to the bound at once: the pages are
                    room = max(room, bound)  # only taken when first written, and no growth copies them again
                grown = np.empty((room, self._tile_cells), dtype=np.int32)
                grown[: self._pool_used] = self._pool[: self._pool_used]
                self._pool = grown
            taken.append(np.arange(self._pool_used, needed))
            self._pool_used = needed
        return np.concatenate(taken) if taken else np.zeros(0, dtype=np.int64)

    def _store(self, slot: int, tiles: np.ndarray, values: np.ndarray, complete: bool, reading: np.ndarray) -> None:
        """Make ``values`` ``(T, cells of a tile)`` the known tiles ``tiles`` of ``slot`` (replacing what it had)."""
        self._give_back(slot)
        ids = self._take(len(tiles), reading)
        self._pool[ids] = values
        row = self._template.copy()
        if complete:
            row[row == _UNKNOWN_TILE] = _UNREACHABLE_TILE
        row[tiles] = ids
        self._table[slot] = row
        self._owned[slot] = ids
        self._complete[slot] = complete

    def _run(self, slot: int, anchors: np.ndarray, worker: int) -> tuple[np.ndarray, np.ndarray, bool]:
        """One compiled search for ``slot`` towards ``anchors`` (tiled cells; none: the whole field) on
        ``worker``'s scratch: ``(tiles, values (T, 1024), complete)``. Touches nothing shared."""
        dist, stamp = self._scratch[worker]
        if self._generation[worker] >= 2**32 - 3:
            stamp.fill(0)
            self._generation[worker] = 1
        generation = self._generation[worker]
        self._generation[worker] += 2
        goal = int(self._goal_cells(np.array([slot]))[0])
        complete, reached = _bfs.search(self._blocked_bytes, self._tiles_wide, goal, anchors, self.margin, dist, stamp, generation)
        tiles = np.frombuffer(reached, dtype=np.int32)
        settled = stamp.reshape(-1, self._tile_cells)[tiles] == generation + 1
        values = np.where(settled, dist.reshape(-1, self._tile_cells)[tiles], UNREACHABLE if complete else _UNKNOWN)
        values[self._blocked[tiles]] = UNREACHABLE
        return tiles, values, complete

    def _search(self, jobs: list[tuple[int, np.ndarray]], reading: np.ndarray) -> None:
        """Run the searches of ``jobs`` ``(slot, anchors)``, ``threads`` at a time, and store each result."""
        cells = self._blocked.size
        while len(self._scratch) < min(self.threads, len(jobs)):  # made here, before any thread reads them
            self._scratch.append((np.empty(cells, dtype=np.int32), np.zeros(cells, dtype=np.uint32)))
            self._generation.append(1)
        for first in range(0, len(jobs), self.threads):
            batch = jobs[first : first + self.threads]
            if len(batch) == 1:
                results = [self._run(*batch[0], 0)]
            else:
                if self._pool_of_threads is None:
                    self._pool_of_threads = ThreadPoolExecutor(self.threads, thread_name_prefix="scrimp-distance")
                results = list(self._pool_of_threads.map(lambda job: self._run(*job[1], job[0]), enumerate(batch)))
            for (slot, anchors), (tiles, values, complete) in zip(batch, results):
                budget = self._tile_budget()
                if len(anchors) and len(tiles) > budget:  # keep the tiles nearest the readers: the rest is searched again if read
                    near = np.unique(anchors >> 10)
                    ring = np.maximum(np.abs(tiles[:, None] // self._tiles_wide - near[None, :] // self._tiles_wide),
                                      np.abs(tiles[:, None] % self._tiles_wide - near[None, :] % self._tiles_wide)).min(axis=1)
                    kept = np.argsort(ring, kind="stable")[:budget]
                    tiles, values, complete = tiles[kept], values[kept], False
                self._store(slot, tiles, values, complete, reading)
                self.computed += 1

    def _tile_bound(self) -> int:
        """How many tiles the bound leaves room for, after the tables and the scratch."""
        tile_bytes = self._tile_cells * 4
        return (self.max_bytes - (self.nbytes - self._pool_used * tile_bytes)) // tile_bytes

    def _tile_budget(self) -> int:
        """Tiles one goal of a large map may keep: an equal share of the bound among the goals held."""
        return max(_MIN_TILES, self._tile_bound() // max(1, self._size))

    def _fill(self, slots: np.ndarray, tiles: np.ndarray, inner: np.ndarray) -> None:
        """Compute the missing distances of the cells ``(tiles, inner)`` of ``slots`` (one search a goal)."""
        free = ~self._blocked[tiles, inner]
        slots, cells = slots[free], tiles[free] * self._tile_cells + inner[free]
        if not len(slots):
            return
        reading = np.unique(slots)
        if not self._lazy:
            self._fill_whole(reading)
            return
        order = np.argsort(slots, kind="stable")
        slots, cells = slots[order], cells[order]
        starts = np.flatnonzero(np.r_[True, slots[1:] != slots[:-1]])
        self._search([(int(slots[a]), np.unique(cells[a:b])) for a, b in zip(starts, np.r_[starts[1:], len(slots)])], reading)

    def _make_complete(self, slot: int) -> None:
        if not self._complete[slot]:
            self._fill_whole(np.array([slot]))

    def _fill_whole(self, slots: np.ndarray) -> None:
        """Whole fields for ``slots``: one BFS each (compiled, or the numpy one batched over all of them)."""
        if self._lazy:
            self._search([(int(slot), np.zeros(0, dtype=np.int64)) for slot in slots], slots)
            return
        # the searches write straight into the pool (one tile a goal), all its room taken at once: a field's
        # memory is touched once (a fresh page costs more to touch than a search writes to it: measured on a
        # 320x320 warehouse, 2.1 ms a field into fresh memory, 0.5 ms into memory written before)
        slots = np.asarray(slots, dtype=np.int64)
        for slot in slots.tolist():
            self._give_back(slot)
        ids = self._take(len(slots), slots)
        goals, blocked = self._goal_cells(slots), self._blocked.reshape(self._span)
        breaks = np.flatnonzero(np.diff(ids) != 1) + 1  # runs of consecutive pool tiles
        for first, last in zip(np.r_[0, breaks], np.r_[breaks, len(ids)]):
            run = self._pool[ids[first] : ids[last - 1] + 1]
            bfs_fields(blocked, goals[first:last], out=run.reshape(last - first, *self._span))
        self._table[slots, 0] = ids
        for slot, tile in zip(slots.tolist(), ids.tolist()):
            self._owned[slot] = np.array([tile], dtype=np.int64)
        self._complete[slots] = True
        self.computed += len(slots)


def path_length_avoiding(
    graph: FreeCellGraph, heuristic: np.ndarray | list[int], start: tuple[int, int], blocked: tuple[int, int], bound: int
) -> int | None:
    """Shortest path length from ``start`` to the goal of ``heuristic`` with the cell ``blocked`` removed.

    A* whose heuristic is the goal's own distance field over the compact free-cell ids
    (``DistanceCache.heuristic_field``): the exact distance without the blocked cell, admissible and
    consistent for the blocked problem, and exact wherever the block does not matter, so the search
    walks straight down an unaffected shortest path). Returns ``None`` when the goal cannot be reached
    within ``bound`` moves. Given the field as an array, the compiled extension runs the search (the
    same lengths: a shortest length does not depend on the order of equal-f cells); given a list, or
    without the extension, the Python form (``_avoiding_in_python``).
    """
    index = graph.index
    start_id = int(index[start])
    blocked_id = int(index[blocked])
    if start_id == graph.num_cells or start_id == blocked_id:
        return None
    return _avoiding(graph, heuristic, start_id, blocked_id, int(bound))


def blocking_on_whole_fields(distances: DistanceCache, slots: np.ndarray, positions: np.ndarray, walkers: np.ndarray, blockers: np.ndarray,
                             threshold: int) -> np.ndarray | None:
    """``rewards.blocking_counts``' counts for the agents ``blockers`` of a team whose goals are ``slots``
    and whose cells are ``positions (N, 2)``, against its agents ``walkers`` (indices): one call of the
    extension over the whole fields in place (``_bfs.blocking``), or ``None`` where it is not built, the
    map keeps partial fields or the threshold is outside ``0..2**30``."""
    whole = distances.whole_fields(slots) if _bfs is not None and 0 <= threshold <= 1 << 30 else None
    if whole is None:
        return None
    pool, offsets, (height, width), border = whole
    counts = np.zeros(len(blockers), dtype=np.int64)
    flat = (positions[:, 0] + border) * width + (positions[:, 1] + border)  # (N,) cells of the bordered layout
    _bfs.blocking(pool, width, height * width, offsets[walkers], flat[walkers], flat[blockers], int(threshold), counts)
    return counts


def lengths_avoiding(distances: DistanceCache, slots: np.ndarray, starts: np.ndarray, blocked: np.ndarray, bounds: np.ndarray) -> np.ndarray:
    """``path_length_avoiding`` for many ``(goal slot, start cell, blocked cell, bound)`` at once:
    ``(P,)`` int64 lengths, -1 where the goal is cut off or farther than the bound. With the extension
    every search runs in one call (``_bfs.avoiding_many``), else one Python A* each."""
    graph = distances.graph
    k = graph.num_cells
    if _bfs is not None and len(starts):  # every search in one call of the extension
        goals, which = np.unique(np.asarray(slots, dtype=np.int64), return_inverse=True)
        out = np.empty(len(starts), dtype=np.int64)
        best, stamp, generation = graph.scratch(len(starts))
        _bfs.avoiding_many(graph.neighbours, [distances.heuristic_field(int(g)) for g in goals], np.ascontiguousarray(which.ravel(), dtype=np.int64),
                           np.ascontiguousarray(graph.index[starts[:, 0], starts[:, 1]]), np.ascontiguousarray(graph.index[blocked[:, 0], blocked[:, 1]]),
                           np.ascontiguousarray(bounds, dtype=np.int64), best, stamp, generation, out)
        return out
    start_ids = graph.index[starts[:, 0], starts[:, 1]].tolist()
    blocked_ids = graph.index[blocked[:, 0], blocked[:, 1]].tolist()
    out = np.full(len(start_ids), -1, dtype=np.int64)
    fields: dict[int, list[int]] = {}  # per goal, as a list once
    for p, (slot, start, block, bound) in enumerate(zip(np.asarray(slots).tolist(), start_ids, blocked_ids, np.asarray(bounds).tolist())):
        if start == k or start == block:
            continue
        if slot not in fields:
            fields[slot] = distances.heuristic(slot)
        length = _avoiding(graph, fields[slot], start, block, bound)
        if length is not None:
            out[p] = length
    return out


def _avoiding(graph: FreeCellGraph, heuristic: np.ndarray | list[int], start_id: int, blocked_id: int, bound: int) -> int | None:
    """One search of ``path_length_avoiding`` over compact ids: compiled for an array field where the
    extension is built, else the Python A*."""
    if isinstance(heuristic, np.ndarray):
        if _bfs is not None:
            best, stamp, generation = graph.scratch()
            return _bfs.avoiding(graph.neighbours, heuristic, start_id, blocked_id, bound, best, stamp, generation)
        heuristic = heuristic.tolist()
    return _avoiding_in_python(graph.adjacency(), heuristic, start_id, blocked_id, bound)


def _avoiding_in_python(adjacency: list[list[int]], heuristic: list[int], start_id: int, blocked_id: int, bound: int) -> int | None:
    """The A* of ``path_length_avoiding`` over compact ids, in Python (where the extension is not built)."""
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
