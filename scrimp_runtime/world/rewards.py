"""The reward table of SCRIMP, including the blocking term.

=============================  =======
move (any of up/down/left/right)  -0.3
stay on goal                       0.0
stay off goal                     -0.3
collision (obstacle, map edge, or
 an agent-agent conflict that
 stopped the agent)               -2.0
blocking, per agent blocked       -1.0
=============================  =======

No positive reward for arriving. An agent on its goal *blocks* another agent when its presence lengthens
that agent's shortest path to its goal by more than ``blocking_threshold`` (10) moves, or cuts it off.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .distance import UNREACHABLE, DistanceCache, blocking_on_whole_fields, lengths_avoiding
from .rules import STAY


@dataclass(frozen=True)
class RewardConfig:
    """The extrinsic reward of one agent-step (the paper's values): a move, staying on or off the goal,
    a collision with an obstacle or the map's edge, and each agent blocked (an agent on its goal blocks
    another when it lengthens that one's shortest path by more than ``blocking_threshold``, or cuts it
    off)."""

    move: float = -0.3
    stay_on_goal: float = 0.0
    stay_off_goal: float = -0.3
    collision: float = -2.0
    blocking: float = -1.0
    blocking_threshold: int = 10


def extrinsic_rewards(
    config: RewardConfig,
    actions: np.ndarray,
    collided: np.ndarray,
    on_goal_after: np.ndarray,
    blocked_counts: np.ndarray,
) -> np.ndarray:
    """``(N,)`` float32 rewards of one step.

    ``actions`` are the actions the agents chose, ``collided`` marks agents whose move failed (obstacle,
    edge, or stopped by a conflict), ``on_goal_after`` where agents stand after the step, and
    ``blocked_counts`` how many agents each blocks (see ``blocking_counts``).
    """
    stay = np.asarray(actions) == STAY
    reward = np.where(stay, np.where(on_goal_after, config.stay_on_goal, config.stay_off_goal), config.move)
    reward = np.where(collided, config.collision, reward)
    reward = reward + config.blocking * np.asarray(blocked_counts)
    return reward.astype(np.float32)


def blocking_counts(
    distances: DistanceCache, positions: np.ndarray, goals: np.ndarray, on_goal: np.ndarray, threshold: int = 10,
    of: np.ndarray | None = None,
) -> np.ndarray:
    """``(N,)`` int: for each agent on its goal, how many other agents it blocks (0 for the others).

    ``of`` (agent indices, optional) counts for those agents only (0 for the rest): a Zenoh agent
    needs its own count, not the team's.

    Agent ``i`` on its goal blocks agent ``j`` (off its goal) when removing ``i``'s cell from the map
    lengthens ``j``'s shortest path by more than ``threshold``, or cuts it off. Only pairs where ``i``'s
    cell can lie on a shortest path of ``j`` (``|p_j - p_i|_1 + D_j(p_i) <= D_j(p_j)``, checked
    vectorized) need a search; for those, an A* bounded at ``D_j(p_j) + threshold`` whose heuristic is
    ``j``'s own distance field decides. On maps whose fields are kept whole the extension does the
    filter and the searches in one call (``distance.blocking_on_whole_fields``), with the same counts.
    """
    positions = np.asarray(positions, dtype=np.int64)
    goals = np.asarray(goals, dtype=np.int64)
    counts = np.zeros(len(positions), dtype=np.int64)
    on_goal = np.asarray(on_goal, dtype=bool)
    if of is None:
        blockers = np.flatnonzero(on_goal)
    else:
        of = np.asarray(of, dtype=np.int64).reshape(-1)
        blockers = of[on_goal[of]]
        if len(blockers) > 1:
            blockers = np.unique(blockers)  # sorted and distinct, as the whole team's
    walkers = np.flatnonzero(~on_goal)
    if not len(blockers) or not len(walkers):
        return counts
    slots = distances.slots(goals)  # (N,): the team's goals, which the cache remembers from the step's other reads
    compiled = blocking_on_whole_fields(distances, slots, positions, walkers, blockers, threshold)
    if compiled is not None:
        counts[blockers] = compiled
        return counts
    slots = slots[walkers]
    own = distances.at(slots, positions[walkers, 0], positions[walkers, 1])  # D_j(p_j), (W,)
    at_blocker = distances.at(slots[None, :], positions[blockers, 0, None], positions[blockers, 1, None])  # (B, W)
    rows, cols = positions[:, 0], positions[:, 1]  # (a sum over an axis of two costs more than the two terms)
    manhattan = np.abs(rows[blockers, None] - rows[None, walkers]) + np.abs(cols[blockers, None] - cols[None, walkers])
    # (a walker already cut off from its goal cannot be blocked any further)
    on_path = (at_blocker != UNREACHABLE) & (own[None, :] != UNREACHABLE) & (manhattan + at_blocker <= own[None, :])
    b, w = np.nonzero(on_path)
    on_goal_of_walker = at_blocker[b, w] == 0  # sitting on j's goal: cut off
    np.add.at(counts, blockers[b[on_goal_of_walker]], 1)
    b, w = b[~on_goal_of_walker], w[~on_goal_of_walker]
    if len(b):
        lengths = lengths_avoiding(distances, slots[w], positions[walkers[w]], positions[blockers[b]], own[w].astype(np.int64) + threshold)
        np.add.at(counts, blockers[b[lengths < 0]], 1)
    return counts
