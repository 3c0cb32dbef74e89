"""The world one step ahead: the observations agents would get after a hypothetical joint move.

``DecisionState`` is the world as the deciding agents see it at step t (map, distance fields,
positions, goals, reward settings, episodic buffers and this step's buffer draws);
``hypothetical_observations`` builds what some of them would observe at t+1 after a joint move. The
settling of joint moves values its hypotheses with it (``scrimp_runtime.planning.tie_breaking``), and
the training environment hands its state out in this form (``VectorScrimpEnv.decision_state``).

The observation is the one the world would produce after that joint move, with one simplification: the
blocking term of the reward is left out of the extrinsic-reward input (it needs an A* per pair; the
policy sees the blocking term one step later anyway).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .distance import DistanceCache
from .episodic_buffer import EpisodicBuffer
from .grid import GridMap
from .observation import build_observations
from .rewards import RewardConfig, extrinsic_rewards
from .rules import STAY, move_targets


@dataclass
class DecisionState:
    """The world as the deciding agents see it at step t (what a hypothetical observation needs)."""

    grid: GridMap
    distances: DistanceCache
    positions: np.ndarray  # (N, 2)
    goals: np.ndarray  # (N, 2)
    fov: int = 3
    rewards: RewardConfig = field(default_factory=RewardConfig)
    buffer: EpisodicBuffer | None = None  # the episodic buffers of the N agents
    buffer_thresholds: np.ndarray | None = None  # (N,) this step's tau draws
    intrinsic_rewards: bool = True



def hypothetical_observations(state: DecisionState, actions: np.ndarray, viewers: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The observations ``viewers`` would get at t+1 after the joint move ``actions`` (conflict-free)."""
    return hypothetical_observations_of(state, np.asarray(actions)[None, :], [np.asarray(viewers, dtype=np.int64)])


def hypothetical_observations_of(state: DecisionState, joints: np.ndarray, viewers: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """``hypothetical_observations`` for several joint moves at once: ``joints (H, N)``, ``viewers[h]``
    the agents whose observation after ``joints[h]`` is wanted. Rows come hypothesis by hypothesis,
    equal to one call per hypothesis."""
    joints = np.asarray(joints, dtype=np.int64)
    hypotheses, team = joints.shape
    targets, hit = move_targets(state.grid, np.tile(state.positions, (hypotheses, 1)), joints.ravel())
    targets, hit = targets.reshape(hypotheses, team, 2), hit.reshape(hypotheses, team)
    me = np.concatenate(viewers).astype(np.int64)
    layer = np.repeat(np.arange(hypotheses), [len(v) for v in viewers])
    actions, hit_me, cells = joints[layer, me], hit[layer, me], targets[layer, me]
    on_goal = np.all(cells == state.goals[me], axis=1)
    reward_ex = extrinsic_rewards(state.rewards, actions, hit_me, on_goal, np.zeros(len(me)))
    if state.buffer is not None:
        thresholds = state.buffer_thresholds if state.buffer_thresholds is not None else np.ones(team)
        reward_in, nearest = state.buffer.score(cells, on_goal, thresholds[me], me)
        if not state.intrinsic_rewards:
            reward_in = np.zeros_like(reward_in)
    else:
        reward_in = nearest = np.zeros(len(me))
    return build_observations(
        state.grid,
        state.distances,
        targets,
        state.goals,
        state.fov,
        reward_ex_prev=reward_ex,
        reward_in_prev=reward_in,
        buffer_distance_prev=nearest,
        last_actions=np.where(hit_me, STAY, actions),
        viewers=me,
        layers=layer,
    )
