"""A non-learned reference policy: every agent steps along its BFS distance field.

Not SCRIMP, and not meant to be good: it shows the world working end to end before a trained model
exists, and gives evaluations a floor to compare against. Each agent takes an action that brings it one
step closer to its goal (a keyed random one among several), stays when on goal, and with probability
``epsilon`` takes a random move instead, which breaks some of the deadlocks of head-on encounters.
"""

from __future__ import annotations

import numpy as np

from ..world.distance import UNREACHABLE, DistanceCache
from ..world.keyed_random import Stream, keyed_uniforms
from ..world.rules import ACTION_DELTAS, NUM_ACTIONS, STAY


def greedy_actions(distances: DistanceCache, positions: np.ndarray, goals: np.ndarray, seed: int, step: int, epsilon: float = 0.1) -> np.ndarray:
    """``(N,)`` actions of the greedy distance-field policy (keyed by ``(seed, agent, step)``)."""
    positions = np.asarray(positions, dtype=np.int64)
    num = len(positions)
    slots = distances.slots(goals)
    targets = positions[:, None, :] + ACTION_DELTAS[None, 1:, :]  # (N, 4, 2): the four moves
    here = distances.at(slots, positions[:, 0], positions[:, 1])
    there = distances.at(slots[:, None], targets[..., 0], targets[..., 1])
    closer = (there == here[:, None] - 1) & (here[:, None] != UNREACHABLE)
    draws = keyed_uniforms(3, seed, int(Stream.ACTION), np.arange(num), step)
    # a keyed uniform choice among the closer moves
    count = closer.sum(axis=1)
    pick = np.minimum((draws[:, 0] * count).astype(np.int64), np.maximum(count - 1, 0))
    choice = np.argmax(np.cumsum(closer, axis=1) > pick[:, None], axis=1)
    actions = np.where(count > 0, 1 + choice, STAY)
    explore = draws[:, 1] < epsilon
    random_moves = np.minimum((draws[:, 2] * NUM_ACTIONS).astype(np.int64), NUM_ACTIONS - 1)
    return np.where(explore & (here != 0), random_moves, actions).astype(np.int64)
