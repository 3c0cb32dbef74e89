"""PIBT: Priority Inheritance with Backtracking (Okumura et al. 2019, 2022), the expert's fallback.

Each step, agents decide in order of priority. An agent takes the best free candidate among staying and
its moves (by BFS distance to its goal, then preferring a cell no agent stands on now, then a keyed
random draw); when that cell holds an agent that has not decided yet, the agent lends it its priority
and that agent must move out first (recursively); if it cannot, the first agent tries its next
candidate. An agent never moves into the cell of the agent that pushed it (that would be a swap), and
a cell is taken by at most one agent, so the joint move has neither vertex nor swap conflicts. Chains of
agents following each other and rotations of three or more agents come out of it naturally, as the
world's rules allow.

Priority grows by one each step an agent is off its goal and falls back to its (keyed, distinct)
fraction when it is on it, so an agent that has waited long enough eventually gets through.
"""

from __future__ import annotations

import sys

import numpy as np

from scrimp_runtime.keyed_random import keyed_uniform, keyed_uniforms

from .problem import Problem

EXPERT_STREAM = 101  # the key word of the expert's draws (distinct from scrimp_runtime's Stream values)


def pibt(problem: Problem, max_steps: int, seed: int) -> tuple[np.ndarray, bool]:
    """Run PIBT from the problem's starts: ``(T + 1, N)`` compact ids and whether all ended on goal.

    Stops at the first step where every agent is on its goal, or after ``max_steps`` steps.
    """
    n = problem.num_agents
    k = problem.num_cells
    goals = problem.goals.tolist()
    heuristics = problem.heuristics
    adjacency = problem.adjacency
    position = problem.starts.tolist()
    agents = np.arange(n)
    fraction = keyed_uniform(seed, EXPERT_STREAM, agents, -1)  # distinct tie-break of equal priorities
    priority = fraction.copy()
    history = [list(position)]
    occupant = [-1] * (k + 1)
    target = [-1] * n
    limit = sys.getrecursionlimit()
    if limit < 4 * n + 200:
        sys.setrecursionlimit(4 * n + 200)

    try:
        solved = all(p == g for p, g in zip(position, goals))
        step = 0
        while not solved and step < max_steps:
            off_goal = np.array([p != g for p, g in zip(position, goals)])
            priority = np.where(off_goal, priority + 1.0, fraction)
            order = np.argsort(-priority, kind="stable").tolist()
            draws = keyed_uniforms(5, seed, EXPERT_STREAM, agents, step).ravel().tolist()  # (N * 5)
            for agent, cell in enumerate(position):
                occupant[cell] = agent
            reserved: dict[int, int] = {}  # cell -> the agent that takes it this step
            for agent in order:
                if target[agent] < 0:
                    _decide(agent, -1, position, target, occupant, reserved, heuristics, adjacency, draws)
            for agent, cell in enumerate(position):
                occupant[cell] = -1
            position = list(target)
            for agent in range(n):
                target[agent] = -1
            history.append(list(position))
            step += 1
            solved = all(p == g for p, g in zip(position, goals))
    finally:
        sys.setrecursionlimit(limit)
    return np.array(history, dtype=np.int64), solved


def _decide(agent, pusher, position, target, occupant, reserved, heuristics, adjacency, draws) -> bool:
    """Choose ``agent``'s next cell (``pusher``: the agent whose priority it inherited, or -1)."""
    here = position[agent]
    h = heuristics[agent]
    options = [here, *adjacency[here]]
    base = agent * 5
    # by distance to goal, then a cell nobody stands on now, then the keyed draw
    keys = [(h[cell], cell != here and occupant[cell] >= 0, draws[base + slot]) for slot, cell in enumerate(options)]
    candidates = [options[slot] for slot in sorted(range(len(options)), key=keys.__getitem__)]
    pushed_from = position[pusher] if pusher >= 0 else -1
    for cell in candidates:
        if cell in reserved:
            continue
        if cell == pushed_from:  # would swap with the agent that pushed us
            continue
        reserved[cell] = agent
        target[agent] = cell
        other = occupant[cell]
        if other >= 0 and other != agent and target[other] < 0:
            if not _decide(other, agent, position, target, occupant, reserved, heuristics, adjacency, draws):
                continue  # it could not leave: it stays on ``cell`` (and holds it), try the next
        return True
    target[agent] = here
    reserved[here] = agent
    return False
