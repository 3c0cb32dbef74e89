"""Rollouts: ``collect`` steps batched worlds with the acting policy (or given actions) and keeps what
the learner needs; a PPO rollout split in shares (``share_seed``) is merged back in order."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scrimp_runtime.env.environment import VectorScrimpEnv
from scrimp_runtime.world.keyed_random import keyed_hash

from .agents import Agents
from .clock import NO_LIMIT, SessionClock
from .config import TrainConfig


@dataclass
class Rollout:
    obs: np.ndarray  # (T, A, 8, F, F)
    vec: np.ndarray  # (T, A, 7)
    h: np.ndarray  # (T, A, H) recurrent inputs at each step
    c: np.ndarray
    messages: np.ndarray  # (T, A, M)
    starts: np.ndarray  # (T, A) the step begins an episode (recurrent state and messages zero)
    actions: np.ndarray  # (T, A)
    log_prob: np.ndarray
    value_ex: np.ndarray
    value_in: np.ndarray
    reward_ex: np.ndarray
    reward_in: np.ndarray
    dones: np.ndarray
    valid: np.ndarray  # (T, A, 5)
    blocking: np.ndarray  # (T, A)
    positions: np.ndarray  # (T, A, 2) world-local cells, for DAgger
    goals: np.ndarray
    instances: list  # [T][E] the instance each world was in at step t
    episodes: list


def collect(env: VectorScrimpEnv, agents: Agents, config: TrainConfig, seed: int, intrinsic: bool, steps: int, actions_fn=None,
            instances=None, clock: SessionClock = NO_LIMIT) -> Rollout:
    """Run ``steps`` steps of every world (from ``instances`` when given, else drawn from ``seed``).
    ``actions_fn(t)`` replaces the policy's actions (imitation); ``clock`` is checked before each step."""
    observation, info = env.reset(seed=seed, instances=instances)
    agents.reset(np.arange(env.num_agents))
    total = env.num_agents
    buffers: dict[str, list] = {key: [] for key in Rollout.__dataclass_fields__ if key not in ("instances", "episodes")}
    instances, episodes = [], []
    starts = np.ones(total, dtype=bool)
    for t in range(steps):
        clock.check()
        actions, log_prob, value_ex, value_in, (h, c, messages) = agents.act(env, observation, seed, t, intrinsic, actions_fn is None)
        if actions_fn is not None:
            actions = actions_fn(t, info)
        instances.append(list(env.instances))
        buffers["positions"].append(info["positions"])
        buffers["goals"].append(info["goals"])
        buffers["valid"].append(info["valid_actions"])
        for key, value in (("obs", observation["obs"]), ("vec", observation["vec"]), ("h", h.numpy()), ("c", c.numpy())):
            buffers[key].append(value)
        buffers["messages"].append(messages.numpy())
        buffers["starts"].append(starts.copy())
        observation, reward, terminated, truncated, info = env.step(actions)
        done = terminated | truncated
        episodes.extend(m for _, m in info["episodes"])
        for key, value in (
            ("actions", actions),
            ("log_prob", log_prob),
            ("value_ex", value_ex),
            ("value_in", value_in),
            ("reward_ex", reward),
            ("reward_in", info["reward_in"]),
            ("dones", done.astype(np.float64)),
            ("blocking", info["blocking"].astype(np.float32)),
        ):
            buffers[key].append(value)
        agents.reset(np.flatnonzero(done))
        starts = done
    arrays = {key: np.stack(value) for key, value in buffers.items()}
    return Rollout(**arrays, instances=instances, episodes=episodes)


def share_seed(seed: int, share: int, shares: int) -> int:
    """The seed of one share of an iteration's rollout (the iteration's own seed when there is one share)."""
    return seed if shares == 1 else int(keyed_hash(seed, 0x5A4E, share)[0] >> np.uint64(2))


def merge_rollouts(parts: list[Rollout]) -> Rollout:
    """The shares' rollouts as one, share after share along the agent axis (worlds keep their order)."""
    if len(parts) == 1:
        return parts[0]
    arrays = {key: np.concatenate([getattr(p, key) for p in parts], axis=1) for key in Rollout.__dataclass_fields__ if key not in ("instances", "episodes")}
    instances = [[i for p in parts for i in p.instances[t]] for t in range(len(parts[0].instances))]
    return Rollout(**arrays, instances=instances, episodes=[m for p in parts for m in p.episodes])
