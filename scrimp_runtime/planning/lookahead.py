"""A real-time LaCAM over a team's joint configurations, kept across steps (``Planner``'s ``tie_break="lacam"``).

PIBT decides one joint move and never looks back, so two agents that must trade places in a dead end
(both would first have to back out) circle forever. LaCAM (Okumura, AAAI 2023) searches the graph of
joint configurations depth first, with PIBT as the generator of each successor and a lazy tree of
low-level constraints ("agent i goes to cell v") per configuration, so that every successor is
eventually generated: it is complete. Real-Time LaCAM (Liang, Veerapaneni et al., SoCS 2025) keeps that
search across steps under a per-step budget and executes one step of it at a time; it stays complete.

``RealTimeLaCAM.step`` does that for one team:

1. it expands the search by up to ``node_budget`` configurations (and ``ms_budget`` milliseconds) from
   where the depth-first search stands (PIBT as the generator:
   ``pibt.joint_move`` without rotations, candidates by ``pibt.CandidateOrder``; compiled, where the
   extension is built, as ``_pibt.lacam_successor``: the same step and checks, equal moves);
2. until the search has met the goal configuration, the team heads for the explored configuration with
   the smallest sum of distances to the goals, one tree edge a step: down to a child, or up to the
   parent (the reverse of a joint move the search generated: no vertex conflict, no swap, no rotation);
3. once it has, the team takes the first step of the shortest known way there, and the search goes on
   refining it as LaCAM* (Okumura, IJCAI 2023) does: every joint move generated is an edge of the
   explored graph (the reverse too), a configuration met again rewires the steps from the root and to
   the goals through the new edge, and a node whose steps from the root plus its farthest agent's
   distance cannot beat the known way is pruned; it stops when the known way from the team's
   configuration is as short as its farthest agent's own distance.

Every configuration the agents stand on is a node of the search, so the agents follow it: when it backs
off from a dead end, so do they. The explored configurations are kept between steps and forgotten when
the team's configuration is not the one the last step returned, or its goals change (a new search from
there). A node's PIBT draws are keyed by the step it would be reached at (the step of the search's root
plus its depth when created), as PIBT's are by the step: on an open map the lookahead's first plan is
then plain PIBT's episode (64/40/0%: EL 57.2 both; keyed by the root's step, 69.8).

Candidate order: the configuration the team stands on, when the search first generates its successors,
ranks each agent's cells by ``preference`` (the SCRIMP policy, as the shield does); every deeper
configuration by distance. Measured with the bundled model on 10 instances each of five sets (seeds no
other measurement uses; SR and EL of solved episodes): the search meets the goal configuration within the
first 0-3 steps on all of them, so the order of deeper configurations shapes the first plan and the
refinement does the rest. The policy's order at the team's configuration does not matter measurably
either: with distance order there too (no policy at all, the same priorities) the paper's 32/30x30/30%,
64/40x40/30% and 128/40x40/30% sets (100 instances each) gave the same SR and EL 51.59, 73.23 and 86.37
against the policy's 51.65, 73.57 and 87.27. What shortens the lookahead's episodes against a search
seeded with PIBT's own priorities is the priority rule of ``Planner`` (each agent's distance to its goal
seeds the search's priorities), which ``solve_reference`` uses too. Tried and not kept: re-ranking the team's configuration by the fresh policy at
every step (no change on any set: after the goal is met the search rarely generates from there);
the policy on hypothetical observations at the children of the team's configuration (the team's
recurrent state and messages carried one step; same SR, EL mixed: warehouse/96 93.9 against 99.5,
random 40x40 30%/128 94.2 against 91.4, a forward pass more per step, and not computable by the Zenoh
agents, which do not hold each other's recurrent state); the policy on hypothetical observations at every
configuration until the goal is met (a policy rollout inside the search: SR 0.3, 0.0, 0.0, 1.0, 0.0 on
19x19 mazes/24, the warehouse/96, 32x32 mazes/64, 40x40 0%/64 and 30%/128, where distance order solves
all but one, at 4-15x the CPU: a sampled policy frozen per configuration stalls the search a cell or two
from the goals); searching the policy's own next configuration first at every step and heading for
progress below it (97% against 100% at 64/40/15%, three times the CPU at 128/40/30%); retrying a
configuration's remaining constraints when the team revisits it (no effect).

PIBT generates successors with LaCAM*'s swap operation (``pibt.SwapRule``, ``swap=True``): without it
the search backs off too rarely to matter in corridors (``benchmarks/bench_lookahead.py``).

``Planner(tie_break="lacam")`` settles with it (``Planner._lookahead``; the Zenoh agents alike), and
``solve`` runs the search offline by distance alone (the expert's LaCAM, ``training/expert/lacam.py``), and
``solve_reference`` is that search for ``scrimp-eval --reference lacam``, the floor of
the learned order. Measured figures: the README (settling modes) and ``docs/evaluation/`` (``lacam-paper-*``,
``families-lacam.json``, ``bench-lookahead.json``).
"""

from __future__ import annotations

import gc
import time
from collections import deque

import numpy as np

from ..world.distance import DistanceCache
from .pibt import CandidateOrder, SwapRule, apply_constraints, decision_order, deep_recursion, joint_move, next_priorities, priority_fractions
from .pibt import COMPILED_MAX_AGENTS, _pibt  # the compiled successor (_pibt.lacam_successor; None: built without a C compiler)

COMPILED_MAX_FIELD_ENTRIES = 1 << 26  # the compiled swap rule holds N*K distances (int32); past this the Python form

DEFAULT_NODE_BUDGET = 64  # configurations expanded per step
DEFAULT_MS_BUDGET = 50.0  # and at most this long


_FAR = 1 << 60  # the distance to the goal configuration of a node the search has not connected to it


class _Node:
    """A configuration of the search: its parent, its PIBT priorities and decision order, its lazy tree of
    low-level constraints (``(parent, agent, cell, depth)`` tuples; None is the root: no constraint), its
    neighbours in the explored graph (every joint move generated from or into it: each is reversible), its
    steps from the search's root (``g``, along ``parent``) and to the goal configuration (``to_goal``), and its
    two heuristics: the sum (``cost``) and the largest (``h``) of the agents' distances to their goals."""

    __slots__ = ("config", "parent", "priority", "order", "tree", "ranked", "cost", "h", "neighbours", "g", "to_goal", "depth")

    def __init__(self, config: tuple[int, ...], parent, priority: np.ndarray, agent_ids: np.ndarray, cost: tuple[int, int]) -> None:
        self.config, self.parent, self.priority = config, parent, priority
        self.cost, self.h = cost
        self.order = decision_order(priority, agent_ids)
        self.tree: deque = deque([None])
        self.ranked = None  # (candidates, occupant), made when the search first generates a successor of it
        self.neighbours: list[_Node] = []
        self.g = 0 if parent is None else parent.g + 1
        self.depth = self.g  # (g as created: it keys the node's PIBT draws, as the step it would be reached at keys PIBT's)
        self.to_goal = _FAR


class RealTimeLaCAM:
    """The search of one team (agents in a fixed order, cells as compact ids of ``distances.graph``)."""

    def __init__(self, distances: DistanceCache, goals: np.ndarray, *, seed: int, agent_ids: np.ndarray | None = None,
                 node_budget: int = DEFAULT_NODE_BUDGET, ms_budget: float | None = DEFAULT_MS_BUDGET, swap: bool = True,
                 fixed: np.ndarray | None = None) -> None:
        if not isinstance(node_budget, (int, np.integer)) or node_budget < 1:
            raise ValueError(f"node_budget must be an integer >= 1, got {node_budget!r}")
        if ms_budget is not None and not ms_budget > 0:
            raise ValueError(f"ms_budget must be > 0 ms or None, got {ms_budget!r}")
        self.distances = distances
        self.goals = np.asarray(goals, dtype=np.int64).reshape(-1, 2)
        graph = distances.graph
        self.goal_ids = graph.index[self.goals[:, 0], self.goals[:, 1]]
        self.goal_config = tuple(int(v) for v in self.goal_ids)
        n = len(self.goals)
        self.ids = np.arange(n, dtype=np.int64) if agent_ids is None else np.asarray(agent_ids, dtype=np.int64)
        self.seed, self.node_budget, self.ms_budget = seed, int(node_budget), ms_budget
        self.ranking = CandidateOrder(distances, self.goals, seed, self.ids)
        self.fractions = priority_fractions(seed, self.ids)
        self.explored: dict[tuple[int, ...], _Node] = {}
        self.stack: list[_Node] = []
        self.current: _Node | None = None
        self.found: _Node | None = None
        self.best: _Node | None = None  # the explored configuration nearest the goals (sum of distances), the aim until found
        self.expanded = 0  # configurations generated since the search began (for tests and reports)
        # rows that never move (a Zenoh agent's blocked cells): constrained to their cell in every successor
        self.fixed = [] if fixed is None else [int(k) for k in np.flatnonzero(np.asarray(fixed, dtype=bool))]
        self._fixed_set = frozenset(self.fixed)
        self.adjacency = graph.adjacency()  # (the graph's, kept: up, down, left, right)
        self.swap = SwapRule(self.adjacency, self.goal_ids.tolist(), self._field) if swap else None
        # the compiled successor (_generate), where it is built: the graph's neighbours, the occupant and reservation
        # tables it fills and clears, and (the swap rule) every agent's distances over the cells, made on first use
        k = graph.num_cells
        self._compiled = _pibt is not None and n <= COMPILED_MAX_AGENTS and (not swap or n * k <= COMPILED_MAX_FIELD_ENTRIES)
        if self._compiled:
            self._neighbours = graph.neighbours
            self._occupant, self._reserved = np.full(k + 1, -1, dtype=np.int64), np.full(k + 1, -1, dtype=np.int64)
            self._fields = None if swap else np.zeros(0, dtype=np.int32)

    # ------------------------------------------------------------------ the search
    def _reset(self, config: tuple[int, ...], priorities: np.ndarray, step: int) -> None:
        self.origin = step
        root = _Node(config, None, np.asarray(priorities, dtype=np.float64), self.ids, self._cost(config))
        self.explored, self.stack, self.current, self.found, self.best = {config: root}, [root], root, None, root
        if config == self.goal_config:
            self._reach_goal(root)

    def _expand(self, preference: np.ndarray | None, deadline: float | None) -> None:
        for count in range(self.node_budget):
            if not self.stack:
                return
            if self.found is not None and self.current.to_goal <= self.current.h:
                return  # the way to the goals is as short as the farthest agent's own: nothing left to refine
            if deadline is not None and count and time.perf_counter() > deadline:
                return
            node = self.stack[-1]
            if not node.tree or (self.found is not None and node.g + node.h >= self.found.g):
                self.stack.pop()  # exhausted, or no shorter way to the goals passes through it (LaCAM*'s pruning)
                continue
            low = node.tree.popleft()
            depth = 0 if low is None else low[3]
            if depth < len(node.config):
                agent = node.order[depth]
                here = node.config[agent]
                options = [here] if agent in self._fixed_set else [here, *self.adjacency[here]]
                node.tree.extend((low, agent, cell, depth + 1) for cell in options)
            successor = self._generate(node, low, preference if node is self.current else None)
            if successor is None:
                continue
            self.expanded += 1
            known = self.explored.get(successor)
            if known is not None:
                if known is not node and known not in node.neighbours:
                    _connect(node, known)  # a new edge of the explored graph: shorter ways through it (LaCAM*'s rewiring)
                self.stack.append(known)  # a configuration met again goes back on top (LaCAM)
                continue
            on_goal = np.array(successor) == self.goal_ids
            child = _Node(successor, node, next_priorities(node.priority, on_goal, self.fractions), self.ids, self._cost(successor))
            self.explored[successor] = child
            node.neighbours.append(child)
            child.neighbours.append(node)
            if node.to_goal < _FAR:
                child.to_goal = node.to_goal + 1
            self.stack.append(child)
            if child.cost < self.best.cost:
                self.best = child
            if successor == self.goal_config:
                self._reach_goal(child)

    def _reach_goal(self, goal: _Node) -> None:
        """The search met the goal configuration: every explored node's steps to it, over the explored graph."""
        self.found = goal
        goal.to_goal = 0
        _lower(goal, "to_goal")

    def _field(self, agent: int) -> list[int]:
        """Agent ``agent``'s BFS distances to its goal over the compact cells (for the swap rule)."""
        cells = self.distances.graph.cells
        return self.distances.at(self.ranking.slots[agent], cells[:, 0], cells[:, 1]).astype(np.int64).tolist()

    def _cost(self, config: tuple[int, ...]) -> tuple[int, int]:
        """The sum and the largest of the agents' BFS distances to their goals in ``config``."""
        cells = self.distances.graph.cells[np.asarray(config, dtype=np.int64)]
        distance = self.distances.at(self.ranking.slots[:, 0], cells[:, 0], cells[:, 1]).astype(np.int64)
        return int(distance.sum()), int(distance.max(initial=0))

    def _generate(self, node: _Node, low, preference: np.ndarray | None) -> tuple[int, ...] | None:
        """PIBT's successor of ``node`` under the constraints ``low``: None when they cannot all hold."""
        n = len(node.config)
        target = [-1] * n
        for agent in self.fixed:
            target[agent] = node.config[agent]
        target = apply_constraints(low, target)
        if target is None:
            return None
        if node.ranked is None:  # its PIBT draws keyed by the step it would be reached at, as PIBT's are by the step
            here = np.array(node.config, dtype=np.int64)
            candidates, occupant = self.ranking.rank(here, self.origin + node.depth, preference)
            if self._compiled:  # the candidates padded to five with -1, the cells and the order, as arrays
                flat = []
                for row in candidates:
                    flat += row + [-1] * (5 - len(row))  # (one flat list: numpy reads it faster than a nested one)
                node.ranked = np.array(flat, dtype=np.int64), here, np.array(node.order, dtype=np.int64)
            else:
                node.ranked = candidates, occupant
        if self._compiled:  # the same step and checks in one call of the extension
            if self._fields is None:  # (N, K): what SwapRule.d reads, a few agents at a time (the reading's indices are int64)
                cells = self.distances.graph.cells
                self._fields = np.empty((n, len(cells)), dtype=np.int32)
                rows = max(1, (1 << 20) // max(len(cells), 1))
                for first in range(0, n, rows):
                    slots = self.ranking.slots[first : first + rows]
                    self._fields[first : first + rows] = self.distances.at(slots, cells[:, 0], cells[:, 1])
            candidates, here, order = node.ranked
            successor = np.array(target, dtype=np.int64)
            if not _pibt.lacam_successor(here, candidates, self.goal_ids, order, self._fields, self._neighbours, self._occupant,
                                         self._reserved, successor):
                return None
            return tuple(successor.tolist())
        candidates, occupant = node.ranked
        here = list(node.config)
        target = joint_move(here, node.order, candidates, occupant, target, rotations=False, swap=self.swap)
        if len(set(target)) < n or _has_cycle(here, target, occupant):
            return None  # a fixed agent enters the cell of one that cannot leave, or fixed agents swap or rotate
        return tuple(target)

    # ------------------------------------------------------------------ one step
    def step(self, position: np.ndarray, priorities: np.ndarray, *, step: int = 0, preference: np.ndarray | None = None) -> np.ndarray:
        """The team's next cells ``(N,)`` from ``position (N,)`` (compact ids): one step along the search.

        ``priorities`` seed a new search's PIBT order (``pibt.next_priorities`` carries them on from
        there); ``preference (N, 5)`` ranks the candidates of the configuration the team stands on when
        the search first generates its successors; ``step`` keys the draws of a new search's root (a node
        created at depth d below it draws as step ``step + d``)."""
        config = tuple(int(v) for v in position)
        if self.current is None or config != self.current.config:
            self._reset(config, priorities, step)
        deadline = None if self.ms_budget is None else time.perf_counter() + self.ms_budget / 1000.0
        collecting = gc.isenabled()
        gc.disable()  # a full collection over a large explored graph (or the caller's heap) would overrun the budget; it runs after
        try:
            with deep_recursion(len(config)):
                self._expand(preference, deadline)
        finally:
            if collecting:
                gc.enable()
        if self.found is not None:  # the first step of the shortest known way to the goals
            self.current = min(self.current.neighbours, key=_steps_to_goal, default=self.current) if self.current.to_goal else self.current
        else:
            self.current = self._toward(self.current, self.best)
        return np.array(self.current.config, dtype=np.int64)

    @staticmethod
    def _toward(current: _Node, aim: _Node) -> _Node:
        """The neighbour of ``current`` on the tree path to ``aim``: a child when ``current`` is an ancestor of it, else the parent."""
        if aim is current:
            return current
        node = aim
        while node.parent is not None and node.parent is not current:
            node = node.parent
        if node.parent is current:
            return node
        return current.parent if current.parent is not None else current


def _steps_to_goal(node: _Node) -> int:
    return node.to_goal


def _connect(a: _Node, b: _Node) -> None:
    """An edge between two explored configurations: each one's steps from the root and to the goals may
    shorten through it, and so may those of the nodes beyond (a shorter parent for ``g``)."""
    a.neighbours.append(b)
    b.neighbours.append(a)
    for near, far in ((a, b), (b, a)):
        if near.g + 1 < far.g:
            far.g, far.parent = near.g + 1, near
            _lower(far, "g")
        if near.to_goal + 1 < far.to_goal:
            far.to_goal = near.to_goal + 1
            _lower(far, "to_goal")


def _lower(start: _Node, field: str) -> None:
    """Breadth first from ``start``: each neighbour's ``field`` (steps from the root, ``g``, whose parent then
    changes too, or to the goals, ``to_goal``) down to one more than its neighbour's where that is lower."""
    queue = deque([start])
    rooted = field == "g"
    while queue:
        node = queue.popleft()
        step = getattr(node, field) + 1
        for other in node.neighbours:
            if step < getattr(other, field):
                setattr(other, field, step)
                if rooted:
                    other.parent = node
                queue.append(other)


def _has_cycle(here: list[int], target: list[int], occupant: list[int]) -> bool:
    """Does some agent move into a cell whose chain of moving occupants leads back to it (a swap, a rotation)?"""
    state = [0] * len(here)  # 0 not seen, 1 on the chain being walked, 2 done
    for start in range(len(here)):
        agent, chain = start, []
        while state[agent] == 0 and target[agent] != here[agent]:
            state[agent] = 1
            chain.append(agent)
            ahead = occupant[target[agent]]
            if ahead < 0:
                break
            if state[ahead] == 1:
                return True
            agent = ahead
        for member in chain:
            state[member] = 2
    return False


def solve(distances: DistanceCache, starts: np.ndarray, goals: np.ndarray, max_steps: int, *, seed: int = 0,
          deadline: float | None = None, node_budget: int = DEFAULT_NODE_BUDGET) -> tuple[np.ndarray, str]:
    """The search offline, by distance alone: the team starts at ``starts`` and follows it one step per
    ``node_budget`` configurations expanded, as the lookahead does online, until it stands on ``goals``
    (both ``(N, 2)`` cells). The search's first PIBT priorities are each agent's distance to its goal, as
    ``pibt.own_priorities("distance")`` gives them to ``Planner``'s search.

    Returns ``(ids, outcome)``: the configurations walked, ``(T + 1, N)`` compact ids of
    ``distances.graph``, and ``"solved"``; ``"gave up"`` (not there after ``max_steps`` steps: a plan
    may exist); ``"timed out"`` (past ``deadline``, a ``time.perf_counter()`` value); or ``"unsolvable"``
    (the search explored every configuration reachable from the starts and never met the goals: a proof).
    """
    graph = distances.graph
    n = len(starts)
    search = RealTimeLaCAM(distances, goals, seed=seed, node_budget=node_budget, ms_budget=None)
    position = graph.index[starts[:, 0], starts[:, 1]]
    goal = graph.index[goals[:, 0], goals[:, 1]]
    priorities = distances.distances(goals, starts).astype(np.float64) + priority_fractions(seed, np.arange(n))
    history = [position]
    outcome = "solved"
    while not (position == goal).all():
        if len(history) > max_steps:
            outcome = "gave up"
            break
        if deadline is not None and time.perf_counter() > deadline:
            outcome = "timed out"
            break
        position = search.step(position, priorities, step=len(history) - 1)
        if search.found is None and not search.stack:
            outcome = "unsolvable"  # every configuration reachable was explored
            break
        history.append(position)
    return np.stack(history), outcome


def solve_reference(instance, max_steps: int) -> tuple[np.ndarray, bool]:
    """The lookahead with candidates by distance alone (no model) as a reference planner of ``scrimp-eval``
    (``--reference lacam``): ``(paths (T + 1, N, 2), solved)`` of ``solve`` (``DEFAULT_NODE_BUDGET``
    configurations a step, no time budget, seed 0), the budget and the priority rule ``Planner`` uses by
    default. The floor a learned order must beat: the same settling without the policy."""
    distances = DistanceCache(instance.grid)
    ids, outcome = solve(distances, instance.starts, instance.goals, max_steps)
    return distances.graph.cells[ids], outcome == "solved"


__all__ = ["DEFAULT_MS_BUDGET", "DEFAULT_NODE_BUDGET", "RealTimeLaCAM", "solve", "solve_reference"]
