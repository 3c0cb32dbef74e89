"""The trainer's own evaluation: success rate and episode length on fixed seeded instances (8 agents,
10x10, 0/15/30% obstacles); model quality is ``scrimp-eval``'s, this is the training curve."""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from scrimp_runtime.env.environment import VectorScrimpEnv
from scrimp_runtime.world.scenario import random_instance

from .agents import Agents
from .clock import NO_LIMIT, SessionClock
from .config import TrainConfig
from .network import SCRIMPNet


EVAL_DENSITIES = (0.0, 0.15, 0.3)


@torch.no_grad()
def evaluate(net: SCRIMPNet, config: TrainConfig, episodes: int, seed: int = 12345, clock: SessionClock = NO_LIMIT) -> dict:
    """Success rate and episode length on 8 agents / 10x10 at 0, 15, 30% (fixed seeded instances)."""
    instances = [random_instance(seed + 1000 * k + i, 8, 10, density) for k, density in enumerate(EVAL_DENSITIES) for i in range(episodes)]
    eval_config = dataclasses.replace(config, num_agents=8, tie_break="value" if config.tie_break == "stop" else config.tie_break)
    env = VectorScrimpEnv(len(instances), eval_config.env_config(intrinsic=False))
    agents = Agents(net, eval_config, len(instances))
    observation, _ = env.reset(seed=seed, instances=instances)
    first: dict[int, object] = {}
    for t in range(config.max_episode_steps):
        clock.check()
        actions, *_ = agents.act(env, observation, seed, t, False)
        observation, _, terminated, truncated, info = env.step(actions)
        for world, metrics in info["episodes"]:
            first.setdefault(world, metrics)
        agents.reset(np.flatnonzero(terminated | truncated))
        if len(first) == len(instances):
            break
    result = {}
    for k, density in enumerate(EVAL_DENSITIES):
        case = [first[w] for w in range(k * episodes, (k + 1) * episodes) if w in first]
        solved = [m for m in case if m.solved]
        result[f"eval_sr_{int(density * 100)}"] = 100.0 * len(solved) / episodes
        result[f"eval_el_{int(density * 100)}"] = float(np.mean([m.episode_length for m in solved])) if solved else None
        result[f"eval_isr_{int(density * 100)}"] = float(np.mean([m.individual_success_rate for m in case])) if case else None
    result["eval_sr"] = float(np.mean([result[f"eval_sr_{int(d * 100)}"] for d in EVAL_DENSITIES]))
    result["eval_isr"] = float(np.mean([m.individual_success_rate for m in first.values()])) if first else None
    return result
