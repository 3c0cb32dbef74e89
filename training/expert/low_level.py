"""The low level of CBS / ECBS: a space-time focal search for one agent under constraints.

States are ``(cell, t)`` with key ``t * K + cell``; every action (a move or a wait) costs one step, so
``g = t``. An agent stays on its goal after it arrives, so the search only finishes on the goal at a
time after the last vertex constraint on the goal (and after a ``finish_after`` constraint of target
reasoning; a ``finish_by`` constraint bounds it from above). The heuristic is the goal's BFS distance
field, raised to the earliest finishing time: ``f = max(t + h(cell), finish_after + 1)`` (admissible and
consistent, so ``f`` never decreases along a path and a state's ``f`` depends only on the state).

Focal search (Pearl and Kim 1982, as in ECBS, Barer et al. 2014): among the open states with
``f <= w * f_min`` it expands the one with the fewest conflicts with the other agents' current paths
(the conflict avoidance table), then the smallest ``f``, then the deepest. With ``w = 1`` that is A*
breaking ties on ``f`` by fewest conflicts: an optimal path with as few conflicts as optimal paths allow.
It returns the path and a lower bound on the optimal cost (the smallest open ``f`` when it stopped).
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass, field

from .problem import Problem

UNREACHABLE_H = 1 << 30  # heuristics at or above this mean "goal unreachable from here"


@dataclass
class AgentConstraints:
    """The constraints of one agent in one CBS node, keyed for O(1) membership tests.

    - ``vertex``: keys ``t * K + cell``: the agent must not be in ``cell`` at time ``t``;
    - ``edge``: keys ``(t * K + a) * K + b``: it must not move ``a -> b`` between ``t`` and ``t + 1``;
    - ``block_from``: ``cell -> t``: it must not be in ``cell`` at any time ``>= t`` (target reasoning);
    - ``finish_after``: its path must end (arrive on the goal for good) after this time, -1 if free;
      vertex constraints on the goal raise it too, since the agent stays on its goal once it ends;
    - ``finish_by``: its path must end no later than this time (``None``: no bound);
    - ``vertex_list``: ``(t, cell)`` of the vertex constraints, ``block_from`` expanded up to the
      agent's cost where used (for the MDDs).
    """

    vertex: set[int] = field(default_factory=set)
    edge: set[int] = field(default_factory=set)
    block_from: dict[int, int] = field(default_factory=dict)
    finish_after: int = -1
    finish_by: int | None = None
    vertex_list: list[tuple[int, int]] = field(default_factory=list)


class ConflictTable:
    """Where the other agents are: the conflict avoidance table of the low-level searches.

    ``vertex[t * K + cell]`` counts agents in ``cell`` at ``t`` before they park on their goal;
    ``parked[cell]`` is the time from which an agent sits on ``cell`` (its goal) for good; ``edge`` counts
    the moves ``a -> b`` made between ``t`` and ``t + 1`` by key ``(t * K + a) * K + b``. Built once per
    CBS expansion from all paths; each child removes its own agent's path, searches, and puts it back.
    """

    def __init__(self, paths: list[list[int]], num_cells: int) -> None:
        self.num_cells = num_cells
        self.vertex: dict[int, int] = {}
        self.edge: dict[int, int] = {}
        self.parked: dict[int, int] = {}
        for path in paths:
            self.add(path)

    def add(self, path: list[int]) -> None:
        k, vertex, edge = self.num_cells, self.vertex, self.edge
        last = len(path) - 1
        for t in range(last):
            cell = path[t]
            key = t * k + cell
            vertex[key] = vertex.get(key, 0) + 1
            nxt = path[t + 1]
            if nxt != cell:
                key = (t * k + cell) * k + nxt
                edge[key] = edge.get(key, 0) + 1
        self.parked[path[last]] = last

    def remove(self, path: list[int]) -> None:
        k, vertex, edge = self.num_cells, self.vertex, self.edge
        last = len(path) - 1
        for t in range(last):
            cell = path[t]
            key = t * k + cell
            count = vertex[key] - 1
            if count:
                vertex[key] = count
            else:
                del vertex[key]
            nxt = path[t + 1]
            if nxt != cell:
                key = (t * k + cell) * k + nxt
                count = edge[key] - 1
                if count:
                    edge[key] = count
                else:
                    del edge[key]
        if self.parked.get(path[last]) == last:
            del self.parked[path[last]]


def space_time_search(
    problem: Problem,
    agent: int,
    constraints: AgentConstraints,
    table: ConflictTable | None,
    horizon: int,
    w: float = 1.0,
    lower_bound_hint: int = 0,
) -> tuple[list[int], int, int] | None:
    """A path of compact cell ids ``path[0..C]`` from the agent's start to its goal, or ``None``.

    Returns ``(path, lower_bound, conflicts)``; ``None`` when no path of at most ``horizon`` steps
    satisfies the constraints. Raises ``SearchTimeout`` past the problem's deadline.
    """
    k = problem.num_cells
    start = int(problem.starts[agent])
    goal = int(problem.goals[agent])
    h = problem.heuristic(agent)
    adjacency = problem.adjacency
    vertex_cons = constraints.vertex
    edge_cons = constraints.edge
    block_from = constraints.block_from
    earliest = constraints.finish_after + 1  # the path may end (on the goal, for good) from this time
    max_f = horizon if constraints.finish_by is None else min(horizon, constraints.finish_by)
    if table is not None:
        cat_vertex, cat_edge, cat_parked = table.vertex, table.edge, table.parked
    else:
        cat_vertex, cat_edge, cat_parked = {}, {}, {}

    if start in vertex_cons or block_from.get(start, 1) == 0:  # key 0 * K + start
        return None
    # from the time every block_from is in force, the exact distance without those cells
    blocked_since = max(block_from.values()) if block_from else 1 << 62
    h_blocked = problem.heuristic_without(agent, frozenset(block_from)) if block_from else h
    h0 = h[start]
    if h0 >= UNREACHABLE_H:
        return None
    f0 = max(h0, earliest)
    if f0 > max_f:
        return None

    conflicts = {start: 0}  # key -> conflicts of the best known path to it
    parent = {start: -1}
    closed: set[int] = set()
    open_count: dict[int, int] = {f0: 1}  # f -> number of open states
    focal: list[tuple[int, int, int, int]] = [(0, f0, 0, start)]  # (conflicts, f, -t, key)
    pending: list[tuple[int, int]] = []  # (f, key) of open states above the focal bound
    f_min = f0
    bound = int(w * f_min + 1e-9)
    live = 1
    expansions = 0
    while live:
        # keep f_min (smallest open f) and the focal bound up to date
        if open_count.get(f_min, 0) == 0:
            while f_min <= max_f and open_count.get(f_min, 0) == 0:
                f_min += 1
            new_bound = int(w * f_min + 1e-9)
            if new_bound > bound:
                bound = new_bound
                while pending and pending[0][0] <= bound:
                    pf, key = heapq.heappop(pending)
                    if key not in closed:
                        heapq.heappush(focal, (conflicts[key], pf, -(key // k), key))
        if not focal:  # cannot happen while states are open (the f_min state is in focal)
            break
        c, f, negative_t, key = heapq.heappop(focal)
        if key in closed or c != conflicts[key]:
            continue
        closed.add(key)
        open_count[f] -= 1
        live -= 1
        t = -negative_t
        cell = key - t * k
        if cell == goal and t >= earliest:
            path = [cell]
            node = parent[key]
            while node >= 0:
                path.append(node % k)
                node = parent[node]
            path.reverse()
            return path, max(min(f_min, f), lower_bound_hint), c
        expansions += 1
        if expansions & 1023 == 0:
            problem.check_time()
        nt = t + 1
        if nt > max_f:
            continue
        base = nt * k
        edge_base = (t * k + cell) * k
        hs = h if nt < blocked_since else h_blocked
        for nxt in (cell, *adjacency[cell]):
            hn = hs[nxt]
            if hn >= UNREACHABLE_H:
                continue
            fn = nt + hn
            fn = max(fn, earliest)
            if fn > max_f:
                continue
            nkey = base + nxt
            if nkey in vertex_cons or nkey in closed:
                continue
            if block_from:
                blocked_at = block_from.get(nxt)
                if blocked_at is not None and nt >= blocked_at:
                    continue
            if nxt != cell and edge_base + nxt in edge_cons:
                continue
            cn = c + cat_vertex.get(nkey, 0)
            parked_at = cat_parked.get(nxt)
            if parked_at is not None and nt >= parked_at:
                cn += 1
            if nxt != cell and (t * k + nxt) * k + cell in cat_edge:
                cn += 1
            old = conflicts.get(nkey)
            if old is None:
                conflicts[nkey] = cn
                parent[nkey] = key
                open_count[fn] = open_count.get(fn, 0) + 1
                live += 1
            elif cn < old:
                conflicts[nkey] = cn
                parent[nkey] = key
            else:
                continue
            if fn <= bound:
                heapq.heappush(focal, (cn, fn, -nt, nkey))
            else:
                heapq.heappush(pending, (fn, nkey))
    return None
