"""Turning joint paths into actions, and checking every step of a plan against the world's rules.

The check is ``scrimp_runtime.world.rules.check_joint_move``, the one implementation of the rules: a plan
whose step has a vertex or swap conflict, bumps into an obstacle or does not lead to the next state
is a bug of the expert and raises ``ExpertPlanError`` (an ``AssertionError``) naming step and agents.
"""

from __future__ import annotations

import numpy as np

from scrimp_runtime.world.grid import GridMap
from scrimp_runtime.world.rules import ACTION_DELTAS, check_joint_move

# action of each unit delta, indexed by (d_row + 1) * 3 + (d_col + 1); -1 for a jump
_ACTION_OF_DELTA = np.full(9, -1, dtype=np.int64)
_ACTION_OF_DELTA[(ACTION_DELTAS[:, 0] + 1) * 3 + (ACTION_DELTAS[:, 1] + 1)] = np.arange(len(ACTION_DELTAS))


class ExpertPlanError(AssertionError):
    """A plan the expert made breaks the world's rules (a bug of the expert, never bad input)."""


def actions_from_paths(paths: np.ndarray) -> np.ndarray:
    """``(T, N)`` int64 actions of ``(T + 1, N, 2)`` joint states that move by at most one cell."""
    paths = np.asarray(paths, dtype=np.int64)
    delta = paths[1:] - paths[:-1]  # (T, N, 2)
    unit = (np.abs(delta) <= 1).all(axis=-1)
    code = np.where(unit, (delta[..., 0] + 1) * 3 + (delta[..., 1] + 1), 0)
    actions = np.where(unit, _ACTION_OF_DELTA[code], -1)
    if (actions < 0).any():
        step, agent = (int(v) for v in np.argwhere(actions < 0)[0])
        raise ExpertPlanError(
            f"step {step}: agent {agent} jumps from {tuple(paths[step, agent].tolist())} to {tuple(paths[step + 1, agent].tolist())}"
        )
    return actions


def validate_plan(grid: GridMap, paths: np.ndarray, actions: np.ndarray, solver: str) -> None:
    """Raise ``ExpertPlanError`` unless each step of the plan is a legal, conflict-free joint move."""
    for step in range(len(actions)):
        report = check_joint_move(grid, paths[step], actions[step])
        problems = []
        for group in report.vertex_groups[:3]:
            problems.append(f"vertex conflict of agents {group.tolist()} in cell {tuple(report.targets[group[0]].tolist())}")
        for i, j in report.swap_pairs[:3]:
            problems.append(f"swap conflict of agents {int(i)} and {int(j)}")
        if report.hit_obstacle.any():
            agents = np.flatnonzero(report.hit_obstacle)[:5].tolist()
            problems.append(f"agents {agents} move into an obstacle or off the map")
        if not problems and not np.array_equal(report.targets, paths[step + 1]):
            agent = int(np.argmax((report.targets != paths[step + 1]).any(axis=1)))
            problems.append(f"agent {agent} ends in {tuple(report.targets[agent].tolist())}, the plan says {tuple(paths[step + 1, agent].tolist())}")
        if problems:
            raise ExpertPlanError(f"expert bug: the {solver} plan breaks the rules at step {step}: " + "; ".join(problems))


def plan_costs(paths: np.ndarray, goals: np.ndarray) -> tuple[int, int]:
    """``(sum of costs, makespan)``: per agent, the step after which it stays on its goal (T if never)."""
    steps = len(paths) - 1
    off = (paths != goals[None]).any(axis=-1)  # (T + 1, N)
    # one past the last time each agent is off its goal; 0 if it never is, T if it ends off it
    last_off = steps - np.argmax(off[::-1], axis=0)
    arrival = np.where(off.any(axis=0), np.minimum(last_off + 1, steps), 0)
    return int(arrival.sum()), int(arrival.max()) if len(arrival) else 0
