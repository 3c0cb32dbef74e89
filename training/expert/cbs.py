"""Conflict-Based Search (Sharon et al. 2015) and its bounded-suboptimal variant ECBS (Barer et al. 2014).

The high level searches a tree of constraint sets. A node holds one path per agent (each the best its
agent has under the node's constraints), the sum of their costs and the conflicts between them. Expanding
a node picks one conflict and makes two children, each forbidding the conflict to one of the two agents
and replanning that agent with the space-time low level (``low_level.space_time_search``).

- CBS (``w = 1``): nodes are taken in order of cost, ties to the fewest conflicts; the conflict to split
  is a cardinal one if any (both children must cost more), else a semi-cardinal one, else the earliest
  (ICBS, Boyarski et al. 2015), and the low level prefers, among optimal paths, the one with the fewest
  conflicts with the other agents. The first conflict-free node is an optimal solution.
- ECBS (``1 < w <= 2``): focal search at both levels. The low level returns a path within ``w`` of its
  own lower bound; the high level takes, among the nodes whose cost is within ``w`` times the smallest
  lower bound, the one with the fewest conflicts. A solution's sum of costs is within ``w`` of optimal.

Constraints are stored as a chain: each node keeps only the constraint it added and its parent.
"""

from __future__ import annotations

import heapq
import itertools
from dataclasses import dataclass

import numpy as np

from .conflicts import EDGE, VERTEX, Conflicts, find_conflicts, mdd_singletons
from .low_level import AgentConstraints, ConflictTable, space_time_search
from .problem import Problem

MAX_CLASSIFIED = 64  # conflicts whose cardinality is checked per expansion (the earliest ones)


class Node:
    __slots__ = ("parent", "agent", "constraint", "paths", "costs", "bounds", "cost", "lower_bound", "conflicts", "singletons", "depth")

    def __init__(self, parent, agent, constraint, paths, costs, bounds, conflicts: Conflicts, singletons) -> None:
        self.parent = parent
        self.agent = agent  # the agent constrained at this node (-1 at the root)
        self.constraint = constraint  # (kind, t, a, b): vertex a at t, or edge a -> b between t and t + 1
        self.paths = paths
        self.costs = costs
        self.bounds = bounds
        self.cost = sum(costs)
        self.lower_bound = sum(bounds)
        self.conflicts = conflicts
        self.singletons = singletons  # agent -> MDD singleton array (CBS only), inherited lazily
        self.depth = 0 if parent is None else parent.depth + 1


@dataclass
class SearchOutcome:
    """What the high level ended with: the paths (compact ids) when solved, and its effort."""

    paths: list[list[int]] | None
    expanded: int
    generated: int
    reason: str | None = None


def constraints_of(node: Node, agent: int, num_cells: int, goal: int) -> AgentConstraints:
    """All constraints on ``agent`` along the chain from ``node`` to the root."""
    k = num_cells
    out = AgentConstraints()
    while node is not None:
        if node.agent == agent:
            kind, t, a, b = node.constraint
            if kind == VERTEX:
                out.vertex.add(t * k + a)
                out.vertex_list.append((t, a))
                if a == goal and t > out.goal_block:
                    out.goal_block = t
            else:
                out.edge.add((t * k + a) * k + b)
        node = node.parent
    return out


class ConflictBasedSearch:
    """One CBS / ECBS search on a ``Problem``; ``solve()`` runs it until solved, stuck or out of time."""

    def __init__(self, problem: Problem, horizon: int, suboptimality: float = 1.0) -> None:
        self.problem = problem
        self.horizon = horizon
        self.w = suboptimality
        self.classify = suboptimality == 1.0  # cardinality needs optimal paths
        self.expanded = 0
        self.generated = 0
        self._start_fields: np.ndarray | None = None

    # ------------------------------------------------------------------ the high level
    def solve(self) -> SearchOutcome:
        problem = self.problem
        root = self._root()
        if root is None:
            return SearchOutcome(None, 0, 0, f"an agent has no path within the horizon of {self.horizon} steps")
        self.generated = 1
        counter = itertools.count()
        lower_heap: list[tuple[float, int, Node]] = []  # (lower bound, id, node): smallest open bound
        focal: list[tuple[int, int, int, Node]] = []  # (conflicts, cost, -id, node) within w * best bound
        pending: list[tuple[int, int, Node]] = []  # (cost, id, node): open, above the focal bound
        closed: set[int] = set()

        def push(node: Node) -> None:
            number = next(counter)
            heapq.heappush(lower_heap, (node.lower_bound, number, node))
            if node.cost <= bound + 1e-9:
                heapq.heappush(focal, (len(node.conflicts), node.cost, -number, node))
            else:
                heapq.heappush(pending, (node.cost, number, node))

        best_bound = root.lower_bound
        bound = self.w * best_bound
        push(root)
        while True:
            problem.check_time()
            # the smallest lower bound among open nodes, and the focal bound it gives
            while lower_heap and lower_heap[0][1] in closed:
                heapq.heappop(lower_heap)
            if not lower_heap:
                return SearchOutcome(None, self.expanded, self.generated, f"no solution within the horizon of {self.horizon} steps")
            if lower_heap[0][0] > best_bound:
                best_bound = lower_heap[0][0]
                bound = self.w * best_bound
                while pending and pending[0][0] <= bound + 1e-9:
                    cost, number, node = heapq.heappop(pending)
                    if number not in closed:
                        heapq.heappush(focal, (len(node.conflicts), cost, -number, node))
            while focal and -focal[0][2] in closed:
                heapq.heappop(focal)
            if not focal:  # cannot happen: the node of the smallest bound has cost <= w * bound
                raise AssertionError("CBS: focal list empty while open nodes remain")
            _, _, negative, node = heapq.heappop(focal)
            closed.add(-negative)
            if not len(node.conflicts):
                return SearchOutcome(node.paths, self.expanded, self.generated)
            self.expanded += 1
            for child in self._expand(node):
                self.generated += 1
                push(child)

    def _root(self) -> Node | None:
        problem = self.problem
        n = problem.num_agents
        table = ConflictTable([], problem.num_cells)
        paths: list[list[int]] = []
        costs: list[int] = []
        bounds: list[int] = []
        empty = AgentConstraints()
        for agent in range(n):
            found = space_time_search(problem, agent, empty, table, self.horizon, self.w)
            if found is None:
                return None
            path, lower, _ = found
            paths.append(path)
            costs.append(len(path) - 1)
            bounds.append(lower)
            table.add(path)
        return Node(None, -1, None, paths, costs, bounds, find_conflicts(paths, problem.num_cells), {})

    def _expand(self, node: Node) -> list[Node]:
        problem = self.problem
        k = problem.num_cells
        t, kind, i, j, a, b = self._choose_conflict(node)
        if kind == VERTEX:
            splits = ((i, (VERTEX, t, a, -1)), (j, (VERTEX, t, a, -1)))
        else:  # i moves a -> b and j moves b -> a between t and t + 1
            splits = ((i, (EDGE, t, a, b)), (j, (EDGE, t, b, a)))
        table = ConflictTable(node.paths, k)
        children = []
        for agent, constraint in splits:
            child = Node.__new__(Node)
            child.parent, child.agent, child.constraint = node, agent, constraint
            constraints = constraints_of(child, agent, k, int(problem.goals[agent]))
            table.remove(node.paths[agent])
            found = space_time_search(
                problem, agent, constraints, table, self.horizon, self.w, lower_bound_hint=node.bounds[agent]
            )
            table.add(node.paths[agent])
            if found is None:
                continue
            path, lower, _ = found
            paths = list(node.paths)
            paths[agent] = path
            costs = list(node.costs)
            costs[agent] = len(path) - 1
            bounds = list(node.bounds)
            bounds[agent] = lower
            singletons = dict(node.singletons)
            singletons.pop(agent, None)
            child.__init__(node, agent, constraint, paths, costs, bounds, find_conflicts(paths, k), singletons)
            children.append(child)
        return children

    # ------------------------------------------------------------------ which conflict to split
    def _choose_conflict(self, node: Node) -> tuple[int, int, int, int, int, int]:
        conflicts = node.conflicts
        if not self.classify:
            return conflicts.get(0)
        best, best_rank = 0, -1
        for index in range(min(len(conflicts), MAX_CLASSIFIED)):
            t, kind, i, j, a, b = conflicts.get(index)
            if kind == VERTEX:
                rank = self._forced(node, i, t, a) + self._forced(node, j, t, a)
            else:
                rank = int(self._forced(node, i, t, a) and self._forced(node, i, t + 1, b)) + int(
                    self._forced(node, j, t, b) and self._forced(node, j, t + 1, a)
                )
            if rank > best_rank:
                best, best_rank = index, rank
                if rank == 2:
                    break  # the earliest cardinal conflict
        return conflicts.get(best)

    def _forced(self, node: Node, agent: int, t: int, cell: int) -> bool:
        """Every optimal path of ``agent`` under the node's constraints is in ``cell`` at ``t``."""
        cost = node.costs[agent]
        if t >= cost:
            return cell == int(self.problem.goals[agent])  # parked on its goal: moving away costs more
        singletons = node.singletons.get(agent)
        if singletons is None:
            singletons = node.singletons[agent] = self._singletons(node, agent)
        return int(singletons[t]) == cell

    def _singletons(self, node: Node, agent: int) -> np.ndarray:
        problem = self.problem
        if self._start_fields is None:
            cells = problem.cells_of(problem.starts)
            slots = problem.distances.slots(cells)
            p = problem.distances.padding
            graph_cells = problem.graph.cells
            fields = problem.distances.padded[slots[:, None], graph_cells[None, :, 0] + p, graph_cells[None, :, 1] + p].astype(np.int64)
            fields[fields >= np.iinfo(np.int32).max] = 1 << 40
            self._start_fields = np.concatenate([fields, np.full((len(fields), 1), 1 << 40, dtype=np.int64)], axis=1)
        goal = int(problem.goals[agent])
        constraints = constraints_of(node, agent, problem.num_cells, goal)
        return mdd_singletons(
            problem.neighbours,
            self._start_fields[agent],
            problem.h_arrays[agent],
            int(problem.starts[agent]),
            goal,
            node.costs[agent],
            constraints.vertex_list,
        )
