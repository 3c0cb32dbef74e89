"""LaCAM: lazy constraints addition search (Okumura 2023), an optional last resort after PIBT.

PIBT plans one joint move at a time and never looks back, so it can go round in circles. LaCAM searches
the graph of joint configurations depth first and uses PIBT to generate each successor: a high-level
node is a configuration, and each visit of it pops one low-level node, a set of "agent i moves to cell
v" constraints that grows by one agent per level, so that every successor configuration is eventually
generated. The search is complete: given time, it finds a solution when one exists (not a short one).
Revisiting a known configuration puts its node back on top of the stack, as LaCAM does.
"""

from __future__ import annotations

import random
import time
from collections import deque

import numpy as np

from scrimp_runtime.planning.pibt import (CandidateOrder, apply_constraints, decision_order, deep_recursion, joint_move, next_priorities,
                                          priority_fractions)

from .problem import Problem

_ROOT = None  # the low-level root: no constraint


class _Configuration:
    """A high-level node: one joint configuration, its parent and its low-level constraint tree."""

    __slots__ = ("config", "depth", "order", "parent", "priority", "ranked", "tree")

    def __init__(self, config: tuple[int, ...], parent, priority: np.ndarray) -> None:
        self.config = config
        self.parent = parent
        self.depth = 0 if parent is None else parent.depth + 1
        self.tree: deque = deque([_ROOT])  # low-level nodes: (parent, agent, cell, depth) or _ROOT
        self.priority = priority
        self.order = decision_order(priority)
        self.ranked = None  # (candidates, occupant) of PIBT, made on the first visit


def lacam(problem: Problem, max_steps: int, seed: int, deadline: float) -> tuple[np.ndarray | None, str, str]:
    """``(ids, outcome, why)``: a solution as ``(T + 1, N)`` compact ids and ``"solved"``, or ``None`` and
    ``"timed out"`` (the deadline), ``"gave up"`` (its plan is longer than ``max_steps``: a shorter one may
    exist) or ``"unsolvable"`` (every configuration reachable from the start was explored: a proof).
    """
    n = problem.num_agents
    goals_array = problem.goals
    goals = tuple(goals_array.tolist())
    adjacency = problem.adjacency
    ranking = CandidateOrder(problem.distances, problem.goal_cells, seed)
    shuffle = random.Random(seed).shuffle
    fraction = priority_fractions(seed, np.arange(n))
    start = tuple(problem.starts.tolist())
    first = next_priorities(fraction, problem.starts == goals_array, fraction)
    root = _Configuration(start, None, first)
    explored = {start: root}
    stack = [root]
    visits = 0
    with deep_recursion(n):
        while stack:
            visits += 1
            if visits & 63 == 0 and time.perf_counter() > deadline:
                return None, "timed out", f"lacam reached its time limit after {len(explored)} configurations"
            node = stack[-1]
            if node.config == goals:
                chain = []
                while node is not None:
                    chain.append(node.config)
                    node = node.parent
                if len(chain) - 1 > max_steps:
                    return None, "gave up", f"lacam found a plan of {len(chain) - 1} steps, longer than the horizon of {max_steps}"
                return np.array(chain[::-1], dtype=np.int64), "solved", "solved"
            if not node.tree:
                stack.pop()
                continue
            low = node.tree.popleft()
            depth = 0 if low is None else low[3]
            if depth < n:
                agent = node.order[depth]
                here = node.config[agent]
                options = [here, *adjacency[here]]
                shuffle(options)
                node.tree.extend((low, agent, cell, depth + 1) for cell in options)
            successor = _generate(node, low, ranking, n)
            if successor is None:
                continue
            known = explored.get(successor)
            if known is not None:
                stack.append(known)
                continue
            on_goal = np.array(successor) == goals_array
            child = _Configuration(successor, node, next_priorities(node.priority, on_goal, fraction))
            explored[successor] = child
            stack.append(child)
    return None, "unsolvable", "lacam: no solution exists (every configuration was explored)"


def _generate(node: _Configuration, low, ranking: CandidateOrder, n: int) -> tuple[int, ...] | None:
    """PIBT's next configuration from ``node`` under the low-level constraints ``low``, or ``None``."""
    target = apply_constraints(low, [-1] * n)
    if target is None:
        return None
    if node.ranked is None:
        node.ranked = ranking.rank(np.array(node.config, dtype=np.int64), node.depth)
    candidates, occupant = node.ranked
    here = list(node.config)
    target = joint_move(here, node.order, candidates, occupant, target)
    if len(set(target)) < n:
        return None  # a fixed agent enters the cell of one that cannot leave
    for agent, cell in enumerate(target):
        if cell != here[agent]:
            other = occupant[cell]
            if other >= 0 and target[other] == here[agent]:
                return None  # two fixed agents swap
    return tuple(target)
