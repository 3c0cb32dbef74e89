"""Conflict-Based Search (Sharon et al. 2015) and its bounded-suboptimal variant ECBS (Barer et al. 2014).

The high level searches a tree of constraint sets. A node holds one path per agent (each the best its
agent has under the node's constraints), the sum of their costs and the conflicts between them. Expanding
a node picks one conflict and makes two children, each forbidding the conflict to one of the two agents
and replanning that agent with the space-time low level (``low_level.space_time_search``).

CBS (``w = 1``) uses the improvements that matter most (Boyarski et al. 2015, Felner et al. 2018,
Li et al. 2021):

- conflict selection: a cardinal conflict (both children must cost more) before a semi-cardinal one
  before the rest, the earliest first, from the agents' MDD widths (``conflicts.mdd_singletons``);
- the CG heuristic: the minimum vertex cover of the graph of cardinal conflicts is an admissible
  estimate of how much the cost must still grow; nodes are taken in order of cost + heuristic;
- bypass: a child that keeps the cost and has fewer conflicts replaces its parent instead of branching;
- target reasoning: a conflict with an agent that already sits on its goal splits on whether that agent
  ends after the conflict (child 1) or the other agent never enters that goal from then on (child 2);
- the low level prefers, among optimal paths, one with the fewest conflicts with the other agents, and
  ties between nodes go to the fewest conflicts.

The first conflict-free node taken is an optimal solution. ECBS (``1 < w <= 2``) uses focal search at
both levels: the low level returns a path within ``w`` of its own lower bound; the high level takes,
among the nodes whose cost is within ``w`` times the smallest lower bound, the one with the fewest
conflicts. A solution's sum of costs is then within ``w`` of optimal.

Constraints are stored as a chain: each node keeps only the constraints it added and its parent.
"""

from __future__ import annotations

import heapq
import itertools
from dataclasses import dataclass

import numpy as np

from .conflicts import EDGE, VERTEX, Conflicts, find_conflicts, mdd_singletons
from .low_level import AgentConstraints, ConflictTable, space_time_search
from .problem import Problem

# constraint kinds besides conflicts.VERTEX (not in cell a at t) and conflicts.EDGE (no move a -> b at t)
FINISH_AFTER = 2  # the agent's path ends after t
FINISH_BY = 3  # the agent's path ends at t or before
BLOCK_FROM = 4  # the agent is not in cell a at any time >= t

MAX_CLASSIFIED = 64  # conflicts whose cardinality is checked per node (the earliest ones)
MAX_EXACT_COVER = 16  # agents in the cardinal conflict graph up to which its vertex cover is exact

NOT_CARDINAL, SEMI_CARDINAL, CARDINAL = 0, 1, 2


class Node:
    """A high-level node: ``constraints`` it adds (``(agent, kind, t, a, b)``), paths, costs, conflicts."""

    __slots__ = (
        "bounds",
        "conflicts",
        "constraints",
        "cost",
        "costs",
        "heuristic",
        "lower_bound",
        "parent",
        "paths",
        "ranks",
        "singletons",
    )

    def __init__(self, parent, constraints, paths, costs, bounds, singletons) -> None:
        self.parent = parent
        self.constraints = constraints
        self.paths = paths
        self.costs = costs
        self.bounds = bounds
        self.cost = sum(costs)
        self.lower_bound = sum(bounds)
        self.singletons = singletons  # agent -> MDD singleton array (CBS only), inherited from the parent
        self.conflicts: Conflicts | None = None
        self.ranks: list[int] = []
        self.heuristic = 0

    @property
    def num_conflicts(self) -> int:
        return len(self.conflicts)


@dataclass
class SearchOutcome:
    """What the high level ended with: the paths (compact ids) when solved, and its effort.

    ``paths`` is ``None`` only when no solution within the horizon exists (``reason`` says why): the
    splits keep every solution in one of the children, so running out of nodes is a proof.
    """

    paths: list[list[int]] | None
    expanded: int
    generated: int
    reason: str | None = None


def constraints_of(node: Node | None, agent: int, num_cells: int, goal: int, cost: int | None = None) -> AgentConstraints:
    """All constraints on ``agent`` along the chain from ``node`` to the root.

    With ``cost``, ``vertex_list`` also lists the times ``t..cost`` of each ``BLOCK_FROM`` (for the MDD).
    """
    k = num_cells
    out = AgentConstraints()
    while node is not None:
        for owner, kind, t, a, b in node.constraints:
            if owner != agent:
                continue
            if kind == VERTEX:
                out.vertex.add(t * k + a)
                out.vertex_list.append((t, a))
                if a == goal and t > out.finish_after:
                    out.finish_after = t
            elif kind == EDGE:
                out.edge.add((t * k + a) * k + b)
            elif kind == FINISH_AFTER:
                out.finish_after = max(out.finish_after, t)
            elif kind == FINISH_BY:
                out.finish_by = t if out.finish_by is None else min(out.finish_by, t)
            else:  # BLOCK_FROM
                out.block_from[a] = min(out.block_from.get(a, t), t)
        node = node.parent
    if cost is not None:
        for cell, t in out.block_from.items():
            out.vertex_list.extend((step, cell) for step in range(t, cost + 1))
    return out


def minimum_vertex_cover(edges: set[tuple[int, int]]) -> int:
    """Size of a minimum vertex cover of a small graph (exact), or a maximal matching's size (a bound).

    Both are lower bounds on the vertex cover, which is what an admissible heuristic needs.
    """
    if not edges:
        return 0
    vertices = {v for edge in edges for v in edge}
    if len(vertices) > MAX_EXACT_COVER:
        used: set[int] = set()
        matching = 0
        for a, b in sorted(edges):
            if a not in used and b not in used:
                used.update((a, b))
                matching += 1
        return matching
    adjacency: dict[int, set[int]] = {v: set() for v in vertices}
    for a, b in edges:
        adjacency[a].add(b)
        adjacency[b].add(a)

    def cover(adj: dict[int, set[int]], limit: int) -> int:
        # the size of a minimum cover, or anything >= limit when it is at least limit
        v = max(adj, key=lambda x: len(adj[x]), default=None)
        if v is None or not adj[v]:
            return 0
        if limit <= 0:
            return 1
        best = limit
        # take v into the cover
        rest = {x: n - {v} for x, n in adj.items() if x != v}
        best = min(best, 1 + cover({x: n for x, n in rest.items() if n}, best - 1))
        # or take all its neighbours
        neighbours = adj[v]
        if len(neighbours) < best:
            rest = {x: n - neighbours for x, n in adj.items() if x != v and x not in neighbours}
            best = min(best, len(neighbours) + cover({x: n for x, n in rest.items() if n}, best - len(neighbours)))
        return best

    return cover(adjacency, len(vertices))


class ConflictBasedSearch:
    """One CBS / ECBS search on a ``Problem``; ``solve()`` runs it until solved, stuck or out of time."""

    def __init__(
        self,
        problem: Problem,
        horizon: int,
        suboptimality: float = 1.0,
        target_reasoning: bool = True,
        bypass: bool = True,
        heuristic: bool = True,
    ) -> None:
        self.problem = problem
        self.horizon = horizon
        self.w = suboptimality
        self.optimal = suboptimality == 1.0  # cardinality, the CG heuristic and bypass need optimal paths
        self.target_reasoning = target_reasoning
        self.bypass = bypass and self.optimal
        self.use_heuristic = heuristic and self.optimal
        self.expanded = 0
        self.generated = 0

    # ------------------------------------------------------------------ the high level
    def solve(self) -> SearchOutcome:
        problem = self.problem
        root = self._root()
        if root is None:
            return SearchOutcome(None, 0, 0, f"an agent has no path within the horizon of {self.horizon} steps")
        self.generated = 1
        counter = itertools.count()
        # CBS: nodes by cost + heuristic, ties by fewest conflicts (focal = the nodes of the smallest key)
        # ECBS: focal = nodes with cost <= w * smallest lower bound, by fewest conflicts
        lower_heap: list[tuple[float, int, Node]] = []  # (key, id, node): the smallest open key
        focal: list[tuple[int, int, int, Node]] = []  # (conflicts, cost, -id, node)
        pending: list[tuple[float, int, Node]] = []  # (focal key, id, node): open, above the focal bound
        closed: set[int] = set()

        def keys(node: Node) -> tuple[float, float]:
            if self.optimal:
                return node.cost + node.heuristic, node.cost + node.heuristic
            return node.lower_bound, node.cost

        def push(node: Node) -> None:
            number = next(counter)
            low, focal_key = keys(node)
            heapq.heappush(lower_heap, (low, number, node))
            if focal_key <= bound + 1e-9:
                heapq.heappush(focal, (node.num_conflicts, node.cost, -number, node))
            else:
                heapq.heappush(pending, (focal_key, number, node))

        best_bound = keys(root)[0]
        bound = self.w * best_bound
        push(root)
        while True:
            problem.check_time()
            # the smallest key among open nodes, and the focal bound it gives
            while lower_heap and lower_heap[0][1] in closed:
                heapq.heappop(lower_heap)
            if not lower_heap:
                return SearchOutcome(None, self.expanded, self.generated, f"{'cbs' if self.optimal else 'ecbs'} ran out of nodes: no solution within the horizon of {self.horizon} steps exists")
            if lower_heap[0][0] > best_bound:
                best_bound = lower_heap[0][0]
                bound = self.w * best_bound
                while pending and pending[0][0] <= bound + 1e-9:
                    _, number, node = heapq.heappop(pending)
                    if number not in closed:
                        heapq.heappush(focal, (node.num_conflicts, node.cost, -number, node))
            while focal and -focal[0][2] in closed:
                heapq.heappop(focal)
            if not focal:  # cannot happen: the node of the smallest key is within the bound
                raise AssertionError("CBS: focal list empty while open nodes remain")
            _, _, negative, node = heapq.heappop(focal)
            closed.add(-negative)
            if not node.num_conflicts:
                return SearchOutcome(node.paths, self.expanded, self.generated)
            self.expanded += 1
            for child in self._expand(node):
                self.generated += 1
                push(child)

    def _root(self) -> Node | None:
        problem = self.problem
        table = ConflictTable([], problem.num_cells)
        paths: list[list[int]] = []
        bounds: list[int] = []
        empty = AgentConstraints()
        for agent in range(problem.num_agents):
            problem.check_time()
            found = space_time_search(problem, agent, empty, table, self.horizon, self.w)
            if found is None:
                return None
            path, lower, _ = found
            paths.append(path)
            bounds.append(lower)
            table.add(path)
        root = Node(None, (), paths, [len(p) - 1 for p in paths], bounds, {})
        self._evaluate(root)
        return root

    def _expand(self, node: Node) -> list[Node]:
        problem = self.problem
        k = problem.num_cells
        t, kind, i, j, a, b = self._choose_conflict(node)
        costs = node.costs
        goals = problem.goals
        if kind == VERTEX and self.target_reasoning and (t >= costs[i] or t >= costs[j]):
            # target conflict: ``parked`` sits on its goal ``a`` from costs[parked] on; ``other`` enters it at t
            parked, other = (i, j) if t >= costs[i] else (j, i)
            assert a == int(goals[parked])
            splits = (
                (parked, ((parked, FINISH_AFTER, t, -1, -1),)),
                (other, ((other, BLOCK_FROM, t, a, -1), (parked, FINISH_BY, t, -1, -1))),
            )
        elif kind == VERTEX:
            splits = ((i, ((i, VERTEX, t, a, -1),)), (j, ((j, VERTEX, t, a, -1),)))
        else:  # i moves a -> b and j moves b -> a between t and t + 1
            splits = ((i, ((i, EDGE, t, a, b),)), (j, ((j, EDGE, t, b, a),)))
        table = ConflictTable(node.paths, k)
        children = []
        for agent, added in splits:
            probe = Node(node, added, node.paths, costs, node.bounds, {})
            constraints = constraints_of(probe, agent, k, int(goals[agent]))
            table.remove(node.paths[agent])
            found = space_time_search(problem, agent, constraints, table, self.horizon, self.w, lower_bound_hint=node.bounds[agent])
            table.add(node.paths[agent])
            if found is None:
                continue
            path, lower, _ = found
            paths = list(node.paths)
            paths[agent] = path
            new_costs = list(costs)
            new_costs[agent] = len(path) - 1
            bounds = list(node.bounds)
            bounds[agent] = lower
            if self.bypass and new_costs[agent] == costs[agent]:
                # bypass: the same cost and fewer conflicts; the path also satisfies the parent's constraints
                singletons = {x: s for x, s in node.singletons.items() if x != agent}
                replacement = Node(node.parent, node.constraints, paths, new_costs, bounds, singletons)
                self._evaluate(replacement)
                if replacement.num_conflicts < node.num_conflicts:
                    return [replacement]
            singletons = {x: s for x, s in node.singletons.items() if x != agent}
            child = Node(node, added, paths, new_costs, bounds, singletons)
            self._evaluate(child)
            children.append(child)
        return children

    # ------------------------------------------------------------------ conflicts, cardinality, heuristic
    def _evaluate(self, node: Node) -> None:
        """Find the node's conflicts; for CBS also rank them and compute the CG heuristic."""
        node.conflicts = conflicts = find_conflicts(node.paths, self.problem.num_cells)
        if not self.optimal or not len(conflicts):
            return
        ranks = []
        cardinal_edges: set[tuple[int, int]] = set()
        for index in range(min(len(conflicts), MAX_CLASSIFIED)):
            t, kind, i, j, a, b = conflicts.get(index)
            if kind == VERTEX:
                rank = self._forced(node, i, t, a) + self._forced(node, j, t, a)
            else:
                rank = int(self._forced(node, i, t, a) and self._forced(node, i, t + 1, b)) + int(
                    self._forced(node, j, t, b) and self._forced(node, j, t + 1, a)
                )
            ranks.append(rank)
            if rank == CARDINAL:
                cardinal_edges.add((i, j))
        node.ranks = ranks
        node.heuristic = minimum_vertex_cover(cardinal_edges) if self.use_heuristic else 0

    def _choose_conflict(self, node: Node) -> tuple[int, int, int, int, int, int]:
        """The earliest of the highest-ranked conflicts (CBS), the earliest conflict (ECBS)."""
        if not node.ranks:
            return node.conflicts.get(0)
        best = max(range(len(node.ranks)), key=lambda index: (node.ranks[index], -index))
        return node.conflicts.get(best)

    def _forced(self, node: Node, agent: int, t: int, cell: int) -> bool:
        """Every optimal path of ``agent`` under the node's constraints is in ``cell`` at ``t``."""
        cost = node.costs[agent]
        if t >= cost:
            return cell == int(self.problem.goals[agent])  # parked on its goal: leaving it costs more
        singletons = node.singletons.get(agent)
        if singletons is None:
            singletons = node.singletons[agent] = self._singletons(node, agent)
        return int(singletons[t]) == cell

    def _singletons(self, node: Node, agent: int) -> np.ndarray:
        problem = self.problem
        goal = int(problem.goals[agent])
        cost = node.costs[agent]
        constraints = constraints_of(node, agent, problem.num_cells, goal, cost=cost)
        return mdd_singletons(
            problem.neighbours,
            problem.start_field(agent),
            problem.goal_field(agent),
            int(problem.starts[agent]),
            goal,
            cost,
            constraints.vertex_list,
        )
