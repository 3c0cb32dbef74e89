"""Who collects the PPO rollout's shares and makes the expert's plans: ``LocalWorkers`` in this process
(``ray_workers.RayWorkers`` on Ray actors), each share by a ``RolloutWorker``."""

from __future__ import annotations

import numpy as np
import torch

from scrimp_runtime.env.environment import VectorScrimpEnv

from .agents import Agents
from .clock import NO_LIMIT, SessionClock
from .config import TrainConfig
from .imitation import plan_here
from .network import SCRIMPNet
from .rollouts import collect, share_seed


class RolloutWorker:
    """Collects shares of the PPO rollout with its own batched environment, and plans for the expert.

    In the trainer's process it shares the learner's network; as a Ray actor (``--ray``) it holds a CPU
    copy that each ``rollout`` call loads the iteration's weights into. A share is a pure function of
    the weights and ``(seed, share)``, so any worker, local or remote, collects the same share alike.
    """

    def __init__(self, config: TrainConfig, net: SCRIMPNet | None = None) -> None:
        torch.set_num_threads(config.threads)
        self.config = config
        self.net = net if net is not None else SCRIMPNet(config.network())
        self.env = VectorScrimpEnv(config.num_worlds // config.rollout_workers, config.env_config(intrinsic=False))
        self.agents = Agents(self.net, config, self.env.num_worlds)

    def rollout(self, share: int, seed: int, intrinsic: bool, weights: dict | None = None, clock: SessionClock = NO_LIMIT):
        """``(rollout, last value_ex, last value_in)`` of one share: the bootstrap values of its last step come along."""
        if weights is not None:
            self.net.load_state_dict(weights)
        config, env, agents = self.config, self.env, self.agents
        env.config = config.env_config(intrinsic)
        rollout = collect(env, agents, config, share_seed(seed, share, config.rollout_workers), intrinsic, config.rollout_steps, clock=clock)
        with torch.no_grad():
            observation = env._observe(np.arange(env.num_agents))
            outputs = self.net.step(
                torch.as_tensor(observation["obs"]), torch.as_tensor(observation["vec"]), agents.h, agents.c, agents.messages,
                agents.agent_index, config.num_agents, agents.comm_mask(env.positions),
            )
        return rollout, outputs[1].numpy(), outputs[2].numpy()

    def plan(self, job: tuple):
        """The expert's plan for ``job = (instance, starts, goals, seed)`` (an item of ``RayWorkers.plans``)."""
        return plan_here(self.config, [job])[0]


class LocalWorkers:
    """The rollout's shares one after the other in this process, with the learner's network."""

    replaced = 0  # actors replaced (never, here)

    def __init__(self, config: TrainConfig, net: SCRIMPNet) -> None:
        self.config, self.worker = config, RolloutWorker(config, net)

    def rollouts(self, seed: int, intrinsic: bool, clock: SessionClock = NO_LIMIT) -> list:
        return [self.worker.rollout(share, seed, intrinsic, clock=clock) for share in range(self.config.rollout_workers)]

    def plans(self, jobs: list[tuple], clock: SessionClock = NO_LIMIT) -> list:
        return plan_here(self.config, jobs, clock)

    def close(self) -> None:
        pass
