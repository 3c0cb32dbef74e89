"""Congestion-aware guidance: each agent's moves ranked by a cost map of the traffic planned against
them, instead of by plain BFS distance (what keeps a lifelong warehouse flowing).

PIBT sends every agent down its own shortest path, so two streams of agents meet head-on in a one-cell
aisle and trade places one push at a time. Guide paths that avoid meeting each other (the idea of the
traffic-flow-optimised guidance of Chen et al., AAAI 2024, and of Follower's cost map, Skrynnik et al.,
AAAI 2024) let the aisles settle into one-way lanes. ``CongestionGuidance`` does it per agent id:

- when an agent joins or gets a new goal, a Dijkstra from the goal prices each move ``u -> v`` at
  ``1 + weight * flow(v -> u)``, the number of other agents' guide paths that move the other way through
  that edge (contraflow); the result is the agent's guide field (its cost to the goal from every cell);
- its guide path is the way down that field from its cell, and its moves count into the flow that the
  agents guided after it pay against;
- an agent not seen before (a team's first step, a joiner) waits its turn: as many of them get their
  fields a step, in the order they came, as search ``joiner_cells`` (2**19) cells together (554 a step on
  a 40x40 warehouse, 91 on 100x100, 9 on 320x320), so that a thousand agents do not stall one step (until
  then it is ranked by BFS distance); a new goal of a known agent is guided at once;
- after ``refresh_steps`` (16) steps with the same goal an agent's field and path are searched again from
  where it stands, against the traffic planned then; as many agents a step as search ``refresh_cells``
  (2**18) cells together, the longest unrefreshed first (276 a step on a 40x40 warehouse, 45 on 100x100),
  so that a team whose fields were all searched within a few steps of each other (its first steps, or a
  fleet given new goals at once) does not search them all again in the same few steps 16 steps on, and
  again 16 after that (measured, 1,000 agents on a 100x100 warehouse all given new goals at one step:
  16 steps later one step of 304.7 ms searching all 1,000 again without the budget, against 45 fields
  and 72.6-75.1 ms a step with it; over the 256 steps of ``benchmarks/bench_lifelong_scale.py`` 18% fewer
  fields, 8.79 arrivals a step against 8.86);
- each step the moves an agent has made along its path leave the flow; an agent pushed off its path
  keeps its field (it still says which neighbour is nearer the goal around the traffic), and its path
  leaves the flow when it gets a new goal or leaves the team.

``costs(ids, cells)`` gives each agent's guide cost at the cell of each of its five actions; the
candidate order ``"guided"`` (``pibt.closer_first`` on these costs instead of BFS distances) and the
reference ``pibt-guided`` of ``scrimp-eval --lifelong`` rank by it. The fields are float32, one row of
``K + 1`` per agent (K free cells); past ``max_bytes`` the agents that find no room are ranked by BFS
distance (``guided`` says which). The Dijkstra and the path are compiled (``_guide``, optional; the Python
forms give the same fields and paths, ``tests/test_guidance.py``; with a whole weight the compiled search
orders cells in Dial's buckets, 2.9x faster than its heap on the 100x100 warehouse: 0.16 against 0.48 ms).

Measured (``scrimp-eval --lifelong``, 256 steps, held-out seed 1, 16 instances a set: the README's lifelong
table): PIBT with this order and swaps for stuck agents (the reference ``pibt-guided``) delivers 9-77% more
arrivals a step than PIBT by distance on every default lifelong set. ``weight`` 1 was chosen on 4
instances (seed 0) a set: on the warehouse 40x40 with 192 agents 4.43 with 1, 4.50 with 0.5 and 4.29 with 2;
on the 21x21 mazes with 64 1.27 with 1 and 1.12 with 0.5; a vertex cost of 0.5 a planned path on top lost
on the warehouse with 128 (3.23 against 3.31).
"""

from __future__ import annotations

import heapq

import numpy as np

from ..errors import ScrimpError
from ..world.distance import UNREACHABLE, DistanceCache
from ..world.rules import ACTION_DELTAS

try:
    from . import _guide
except ImportError:  # built without a C compiler: the Python forms
    _guide = None

CONTRAFLOW_WEIGHT = 1.0  # the price of one guide path planned the other way through an edge, in steps
DEFAULT_GUIDANCE_BYTES = 1 << 30  # the bound of the guide fields' memory
JOINER_CELLS = 1 << 19  # the cells searched a step for agents not seen before (new goals of known agents get theirs at once)
REFRESH_STEPS = 16  # an agent's field is searched again after this many steps with the same goal (the traffic has moved on)
REFRESH_CELLS = 1 << 18  # the cells searched a step for those fields searched again (the longest unrefreshed first)


def guide_field(neighbours: np.ndarray, flow: np.ndarray, goal: int, weight: float, compiled: bool = True) -> np.ndarray:
    """``(K + 1,)`` float32: every cell's guide cost to ``goal`` (module docstring), +inf where unreachable
    and at the sentinel K; ``neighbours (K, 4)`` int64, ``flow (K + 1, 4)`` int32."""
    k = len(neighbours)
    if not 0 <= int(goal) < k:
        raise ScrimpError(f"goal {goal} is not a cell of the graph ({k} cells)")
    out = np.empty(k + 1, dtype=np.float32)
    if compiled and _guide is not None:
        _guide.field(np.ascontiguousarray(neighbours, dtype=np.int64), np.ascontiguousarray(flow, dtype=np.int32), int(goal), float(weight), out)
        return out
    best = [float("inf")] * (k + 1)
    best[int(goal)] = 0.0
    heap = [(0.0, int(goal))]
    near, traffic = neighbours.tolist(), flow.tolist()
    while heap:
        key, v = heapq.heappop(heap)
        if key > best[v]:
            continue
        for d, u in enumerate(near[v]):
            if u >= k:
                continue
            step = key + 1.0 + weight * float(traffic[v][d])
            if step < best[u]:
                best[u] = step
                heapq.heappush(heap, (step, u))
    out[:] = best
    return out


def guide_path(neighbours: np.ndarray, costs: np.ndarray, start: int, compiled: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """``(cells, directions)``: the way down ``costs`` from ``start``, each step to the neighbour of least cost
    (the first in direction order among equal ones) while it is below the cell's own."""
    k = len(neighbours)
    if not 0 <= int(start) < k:
        raise ScrimpError(f"start {start} is not a cell of the graph ({k} cells)")
    if compiled and _guide is not None:
        cells, directions = np.empty(k, dtype=np.int64), np.empty(k, dtype=np.int64)
        length = _guide.path(np.ascontiguousarray(neighbours, dtype=np.int64), np.ascontiguousarray(costs, dtype=np.float32), int(start), cells, directions)
        return cells[:length].copy(), directions[:length].copy()
    cells, directions, u = [], [], int(start)
    while len(cells) < k:
        best, here = -1, costs[u]
        for d in range(4):
            v = int(neighbours[u, d])
            if v < k and costs[v] < here:
                best, here = d, costs[v]
        if best < 0:
            break
        cells.append(u)
        directions.append(best)
        u = int(neighbours[u, best])
    return np.array(cells, dtype=np.int64), np.array(directions, dtype=np.int64)


def _whole(name: str, value, optional: bool = False) -> int | None:
    """``value`` as a whole number >= 1 (or None where ``optional``), else a ``ScrimpError`` naming ``name``."""
    if value is None and optional:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ScrimpError(f"{name} must be {'None or ' if optional else ''}an integer >= 1, got {value!r}")
    return int(value)


class _Guide:
    """One agent's guide: its goal, its row of the field pool, its path and how far along it the agent is."""

    __slots__ = ("goal", "row", "cells", "directions", "at", "age")

    def __init__(self, goal: int, row: int, cells: list[int], directions: list[int]) -> None:
        self.goal, self.row, self.cells, self.directions, self.at = goal, row, cells, directions, 0  # (lists: read one cell at a time)
        self.age = 0  # steps since its field was searched


class CongestionGuidance:
    """The guide fields of a team, kept by agent id across steps (module docstring)."""

    def __init__(self, distances: DistanceCache, weight: float = CONTRAFLOW_WEIGHT, max_bytes: int | None = None, compiled: bool = True,
                 joiner_cells: int = JOINER_CELLS, refresh_steps: int | None = REFRESH_STEPS,
                 refresh_cells: int | None = REFRESH_CELLS) -> None:
        if not (isinstance(weight, (int, float)) and not isinstance(weight, bool) and np.isfinite(weight) and weight >= 0):
            raise ScrimpError(f"the contraflow weight must be a finite number >= 0, got {weight!r}")
        self.distances = distances
        graph = distances.graph
        self.neighbours = graph.neighbours
        self.num_cells = graph.num_cells
        self.weight = float(weight)
        self.max_bytes = DEFAULT_GUIDANCE_BYTES if max_bytes is None else int(max_bytes)
        self.joiners_per_step = self._fields_a_step(_whole("joiner_cells", joiner_cells))  # for agents not seen before
        self.refresh_steps = _whole("refresh_steps", refresh_steps, optional=True)
        # fields searched again a step (None: every one that is due)
        self.refreshes_per_step = self._fields_a_step(_whole("refresh_cells", refresh_cells, optional=True))
        self.compiled = compiled
        self.flow = np.zeros((self.num_cells + 1, 4), dtype=np.int32)  # guide paths leaving each cell in each direction
        self.pool = np.empty((0, self.num_cells + 1), dtype=np.float32)
        self._free: list[int] = []
        self._guides: dict[int, _Guide] = {}
        self._waiting: dict[int, None] = {}  # agents not seen before, in the order they came, without a field yet
        self.computed = 0  # guide fields computed so far (tests, benchmarks)

    def __len__(self) -> int:
        return len(self._guides)

    def _fields_a_step(self, cells: int | None) -> int | None:
        """How many guide fields a budget of ``cells`` searched cells a step allows on this map (at least one)."""
        return None if cells is None else max(1, cells // (self.num_cells + 1))

    def reset(self) -> None:
        """Forget every agent's guide."""
        self.flow[:] = 0
        self._guides.clear()
        self._waiting.clear()
        self._free = list(range(len(self.pool)))

    def forget(self, ids: np.ndarray) -> None:
        """Forget the guides of ``ids`` (their planned moves leave the flow): seen next, they are joiners again."""
        for agent in np.asarray(ids, dtype=np.int64).reshape(-1).tolist():
            if agent in self._guides:
                self._drop(agent)

    def update(self, ids: np.ndarray, cells: np.ndarray, goals: np.ndarray) -> None:
        """Bring the guides to this step: agents gone are forgotten and the others' walked moves leave the
        flow; then new agents and new goals get a guide, in the order of ``ids``."""
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        index = self.distances.graph.index
        cells, goals = np.asarray(cells, dtype=np.int64).reshape(-1, 2), np.asarray(goals, dtype=np.int64).reshape(-1, 2)
        here, goal = index[cells[:, 0], cells[:, 1]], index[goals[:, 0], goals[:, 1]]
        if (here >= self.num_cells).any() or (goal >= self.num_cells).any():
            raise ScrimpError("guidance: every cell and goal must be a free cell of the map")
        present = set(ids.tolist())
        for agent in [a for a in self._guides if a not in present]:
            self._drop(agent)
        refreshing = self._refreshing(ids, goal)
        walked_cells: list[int] = []
        walked_directions: list[int] = []
        fresh = []
        for agent, cell, target in zip(ids.tolist(), here.tolist(), goal.tolist()):
            guide = self._guides.get(agent)
            if guide is None:  # a joiner: ranked by distance until its turn
                self._guides[agent] = _Guide(target, -1, [], [])
                self._waiting[agent] = None
                continue
            guide.age += 1
            if guide.goal != target or agent in refreshing:
                self._waiting.pop(agent, None)
                fresh.append((agent, cell, target))
                continue
            path, at = guide.cells, guide.at
            if at >= len(path) or path[at] == cell:
                continue
            if at + 1 < len(path) and path[at + 1] == cell:
                reached = at + 1  # the common step: one move along
            elif cell == target:
                reached = len(path)
            else:
                try:
                    reached = path.index(cell, at)
                except ValueError:
                    continue  # off the path: its moves stay planned
            walked_cells += path[at:reached]
            walked_directions += guide.directions[at:reached]
            guide.at = reached
        if walked_cells:
            np.subtract.at(self.flow, (walked_cells, walked_directions), 1)
        turn = list(self._waiting)[: self.joiners_per_step]
        if turn:
            where = dict(zip(ids.tolist(), zip(here.tolist(), goal.tolist())))
            fresh += [(agent, *where[agent]) for agent in turn]
            for agent in turn:
                del self._waiting[agent]
        for agent, cell, target in fresh:
            self._drop(agent)
            self._guide(agent, cell, target)

    def _refreshing(self, ids: np.ndarray, goal: np.ndarray) -> set[int]:
        """The agents whose fields are searched again this step: those with a field and the same goal for
        ``refresh_steps`` steps (counting this one), the longest unrefreshed first, then in the order of
        ``ids``, at most ``refreshes_per_step``."""
        if self.refresh_steps is None:
            return set()
        due = []
        for k, (agent, target) in enumerate(zip(ids.tolist(), goal.tolist())):
            guide = self._guides.get(agent)
            if guide is not None and guide.row >= 0 and guide.goal == target and guide.age + 1 >= self.refresh_steps:
                due.append((-guide.age, k, agent))
        if self.refreshes_per_step is not None and len(due) > self.refreshes_per_step:
            due = sorted(due)[: self.refreshes_per_step]
        return {agent for *_, agent in due}

    def guided(self, ids: np.ndarray) -> np.ndarray:
        """``(N,)`` bool: the agents that have a guide field (the others are ranked by BFS distance)."""
        return np.array([self._guides.get(a) is not None and self._guides[a].row >= 0 for a in np.asarray(ids).tolist()], dtype=bool)

    def step_costs(self, ids: np.ndarray, cells: np.ndarray, goals: np.ndarray) -> np.ndarray:
        """This step's guide costs (``costs``), once the guides are brought to the team's cells (``update``)."""
        self.update(ids, cells, goals)
        return self.costs(ids, cells, goals)

    def costs(self, ids: np.ndarray, cells: np.ndarray, goals: np.ndarray) -> np.ndarray:
        """``(N, 5)`` float64: each agent's guide cost at the cell of each action (``UNREACHABLE`` off the map,
        into obstacles and where the goal cannot be reached); BFS distance for an agent without a field."""
        cells = np.asarray(cells, dtype=np.int64).reshape(-1, 2)
        graph = self.distances.graph
        around = cells[:, None, :] + ACTION_DELTAS[None]
        nxt = graph.bordered_index[around[..., 0] + 1, around[..., 1] + 1]  # (N, 5), K where blocked or off the map
        rows = np.array([self._guides[a].row if a in self._guides else -1 for a in np.asarray(ids).tolist()], dtype=np.int64)
        out = np.full(nxt.shape, float(UNREACHABLE))
        have = rows >= 0
        if have.any():
            values = self.pool[rows[have][:, None], nxt[have]].astype(np.float64)
            out[have] = np.where(np.isfinite(values), values, float(UNREACHABLE))
        if not have.all():
            slots = self.distances.slots(np.asarray(goals, dtype=np.int64).reshape(-1, 2)[~have])
            out[~have] = self.distances.at(slots[:, None], around[~have][..., 0], around[~have][..., 1]).astype(np.float64)
        return out

    # ------------------------------------------------------------------ one agent
    def _row(self) -> int:
        if self._free:
            return self._free.pop()
        rows = len(self.pool)
        grown = max(8, 2 * rows)
        if grown * self.pool.shape[1] * 4 > self.max_bytes:
            grown = self.max_bytes // (self.pool.shape[1] * 4)
            if grown <= rows:
                return -1  # no room: ranked by distance
        pool = np.empty((grown, self.pool.shape[1]), dtype=np.float32)
        pool[:rows] = self.pool
        self.pool = pool
        self._free = list(range(grown - 1, rows, -1))
        return rows

    def _guide(self, agent: int, cell: int, goal: int) -> None:
        row = self._row()
        if row < 0:
            self._guides[agent] = _Guide(goal, -1, [], [])
            return
        self.pool[row] = guide_field(self.neighbours, self.flow, goal, self.weight, self.compiled)
        self.computed += 1
        path, directions = guide_path(self.neighbours, self.pool[row], cell, self.compiled)
        np.add.at(self.flow, (path, directions), 1)
        self._guides[agent] = _Guide(goal, row, path.tolist(), directions.tolist())

    def _drop(self, agent: int) -> None:
        guide = self._guides.pop(agent)
        self._waiting.pop(agent, None)
        if guide.at < len(guide.cells):
            np.subtract.at(self.flow, (guide.cells[guide.at:], guide.directions[guide.at:]), 1)
        if guide.row >= 0:
            self._free.append(guide.row)


__all__ = ["CONTRAFLOW_WEIGHT", "REFRESH_CELLS", "CongestionGuidance", "guide_field", "guide_path"]
