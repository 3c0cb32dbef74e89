"""PIBT: Priority Inheritance with Backtracking (Okumura et al. 2019, 2022), the expert's fallback.

Each step, agents decide in order of priority. An agent takes the best free candidate among staying and
its moves (by BFS distance to its goal, then preferring a cell no agent stands on now, then a keyed
random draw); when that cell holds an agent that has not decided yet, the agent lends it its priority
and that agent must move out first (recursively); if it cannot, the first agent tries its next
candidate. An agent never moves into the cell of an agent that moves into its own cell (a swap; in plain
PIBT that is the agent that pushed it), and a cell is taken by at most one agent, so the joint move has
neither vertex nor swap conflicts. Chains of
agents following each other and rotations of three or more agents come out of it naturally, as the
world's rules allow.

Priority grows by one each step an agent is off its goal and falls back to its (keyed, distinct)
fraction when it is on it, so an agent that has waited long enough eventually gets through.
"""

from __future__ import annotations

import sys
from contextlib import contextmanager

import numpy as np

from scrimp_runtime.world.distance import UNREACHABLE
from scrimp_runtime.world.keyed_random import keyed_uniform, keyed_uniforms
from scrimp_runtime.world.rules import ACTION_DELTAS, NUM_ACTIONS, STAY

from .problem import Problem

EXPERT_STREAM = 101  # the key word of the expert's draws (distinct from scrimp_runtime's Stream values)


class CandidateOrder:
    """Each agent's next cells (stay and its free moves) in order of preference, for all agents at once.

    By BFS distance to the goal, then a cell that no agent stands on now (staying counts as free), then
    a keyed draw of ``(seed, agent, step, action)``; vectorized with numpy over agents.
    """

    def __init__(self, problem: Problem, seed: int) -> None:
        k = problem.num_cells
        self.num_cells = k
        self.distances = problem.distances
        self.slots = self.distances.slots(problem.goal_cells)[:, None]  # (N, 1): read right away in rank()
        self.index = np.pad(problem.graph.index, 1, constant_values=k)  # compact id of each cell, K off the map
        self.cells = problem.graph.cells
        self.seed = seed
        self.agents = np.arange(problem.num_agents)
        self._occupant = np.full(k + 1, -1, dtype=np.int64)

    def rank(self, position: np.ndarray, step: int) -> tuple[list[list[int]], list[int]]:
        """``(candidates, occupant)``: per agent its ranked next cells; per cell (and the sentinel) its agent or -1."""
        occupant = self._occupant
        occupant[position] = self.agents
        here = self.cells[position]  # (N, 2)
        wanted = here[:, None, :] + ACTION_DELTAS[None, :, :]  # (N, 5, 2), at most one cell off the map
        pad = self.distances.padding
        distance = self.distances.padded[self.slots, wanted[..., 0] + pad, wanted[..., 1] + pad].astype(np.int64)
        ids = self.index[wanted[..., 0] + 1, wanted[..., 1] + 1]  # (N, 5), K where blocked or off the map
        occupied = occupant[ids] >= 0
        occupied[:, STAY] = False
        draws = keyed_uniforms(NUM_ACTIONS, self.seed, EXPERT_STREAM, self.agents, step)  # (N, 5)
        order = np.lexsort((draws, occupied, distance), axis=-1)
        ranked = np.take_along_axis(ids, order, axis=1)
        usable = np.take_along_axis(distance, order, axis=1) < int(UNREACHABLE)
        ranked = np.where(usable, ranked, -1).tolist()
        occupant_list = occupant.tolist()
        occupant[position] = -1
        return [[cell for cell in row if cell >= 0] for row in ranked], occupant_list


@contextmanager
def deep_recursion(num_agents: int):
    """Priority inheritance recurses up to once per agent: make room for it, then put the limit back."""
    limit = sys.getrecursionlimit()
    sys.setrecursionlimit(max(limit, 4 * num_agents + 200))
    try:
        yield
    finally:
        sys.setrecursionlimit(limit)


def joint_move(here: list[int], order: list[int], candidates: list[list[int]], occupant: list[int], target: list[int]) -> list[int]:
    """One PIBT step: fill every ``target[agent] == -1`` (in ``order``), around the targets already set.

    ``target`` may come with some agents' next cells fixed (LaCAM's constraints); PIBT never moves
    them and never swaps with them. Without fixed targets the result is always conflict-free; with
    them the caller must check it (a fixed agent may enter the cell of an agent that cannot leave).
    """
    reserved = {cell: agent for agent, cell in enumerate(target) if cell >= 0}
    for agent in order:
        if target[agent] < 0:
            _decide(agent, here, target, occupant, reserved, candidates)
    return target


def pibt(problem: Problem, max_steps: int, seed: int) -> tuple[np.ndarray, bool]:
    """Run PIBT from the problem's starts: ``(T + 1, N)`` compact ids and whether all ended on goal.

    Stops at the first step where every agent is on its goal, or after ``max_steps`` steps.
    """
    n = problem.num_agents
    goals = problem.goals
    ranking = CandidateOrder(problem, seed)
    fraction = keyed_uniform(seed, EXPERT_STREAM, np.arange(n), -1)  # distinct tie-break of equal priorities
    priority = fraction.copy()
    position = problem.starts.copy()
    history = [position]
    with deep_recursion(n):
        solved = bool((position == goals).all())
        step = 0
        while not solved and step < max_steps:
            priority = np.where(position != goals, priority + 1.0, fraction)
            order = np.argsort(-priority, kind="stable").tolist()
            candidates, occupant = ranking.rank(position, step)
            target = joint_move(position.tolist(), order, candidates, occupant, [-1] * n)
            position = np.array(target, dtype=np.int64)
            history.append(position)
            step += 1
            solved = bool((position == goals).all())
    return np.stack(history), solved


def _decide(agent: int, here: list[int], target: list[int], occupant: list[int], reserved: dict[int, int], candidates: list[list[int]]) -> bool:
    """Choose ``agent``'s next cell; ``False`` (and it stays) when every candidate is taken or blocked."""
    mine = here[agent]
    for cell in candidates[agent]:
        if cell in reserved:
            continue
        other = occupant[cell]
        if other >= 0 and other != agent and target[other] == mine:  # that agent moves into our cell: a swap
            continue
        reserved[cell] = agent
        target[agent] = cell
        if other >= 0 and other != agent and target[other] < 0 and not _decide(other, here, target, occupant, reserved, candidates):
            continue  # it could not leave: it stays on ``cell`` (and holds it), try the next
        return True
    target[agent] = mine
    reserved[mine] = agent
    return False
