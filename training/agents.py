"""The acting policy of the rollouts: the network and every agent's recurrent state, one decision step
of all worlds at a time, settled as the configured ``tie_break`` says."""

from __future__ import annotations

import numpy as np
import torch

from scrimp_runtime.env.environment import VectorScrimpEnv
from scrimp_runtime.planning.guidance import CongestionGuidance
from scrimp_runtime.planning.pibt import (SHIELD_ORDER, SHIELD_PRIORITY, Revisits, may_swap, next_counters, next_waits, own_priorities,
                                          settle_with_shield)
from scrimp_runtime.planning.tie_breaking import draw_actions, holds_goals, resolve_conflicts

from .config import TrainConfig
from .network import SCRIMPNet


class Agents:
    """The network plus the recurrent state (LSTM ``h, c`` and last messages) of every agent in the batch."""

    def __init__(self, net: SCRIMPNet, config: TrainConfig, num_worlds: int) -> None:
        self.net, self.config, self.num_worlds = net, config, num_worlds
        total = num_worlds * config.num_agents
        self.h, self.c, self.messages = net.initial_state(total)
        self.agent_index = torch.arange(config.num_agents).repeat(num_worlds)
        self.counters, self.waits = np.zeros(total), np.zeros(total)  # the shield's priority state (tie_break "pibt")
        self.revisits = Revisits(num_worlds)  # the configurations each world's team stood on this episode (the shield's)
        self.guidance: CongestionGuidance | None = None  # the shield's guide costs over the canvas (SHIELD_ORDER "guided")

    def reset(self, agents: np.ndarray) -> None:
        """Zero the recurrent state of agents whose episode starts anew."""
        if len(agents):
            index = torch.as_tensor(agents)
            self.h[index] = 0
            self.c[index] = 0
            self.messages[index] = 0
            self.counters[agents] = 0.0
            self.waits[agents] = 0.0
            self.revisits.clear(np.asarray(agents) // self.config.num_agents)
            if self.guidance is not None:
                self.guidance.forget(np.asarray(agents))  # joiners again, as for a Planner after reset()

    def comm_mask(self, positions: np.ndarray) -> torch.Tensor | None:
        radius = self.config.comm_radius
        if radius <= 0:
            return None
        n = self.config.num_agents
        cells = torch.as_tensor(positions, dtype=torch.float32).reshape(-1, n, 2)
        return (torch.cdist(cells, cells) <= radius).reshape(-1, n)

    def guide_costs(self, env: VectorScrimpEnv, ids: np.ndarray) -> np.ndarray | None:
        """The shield's guide costs (``CongestionGuidance`` over the canvas, whose worlds are walled apart, by
        global agent index), as ``Planner.step`` keeps them; a new canvas graph (a world's map changed)
        starts every guide afresh. None when the shield's order is not ``"guided"``. The fields span the whole
        canvas: (K + 1) float32 an agent, K the canvas's free cells (the default 16 worlds of 8 agents: 5.6 MiB
        on a canvas of 11,535 free cells)."""
        if SHIELD_ORDER != "guided":
            return None
        if self.guidance is None or self.guidance.neighbours is not env.distances.graph.neighbours:
            self.guidance = CongestionGuidance(env.distances)
        return self.guidance.step_costs(ids, env.positions, env.goals)

    @torch.no_grad()
    def act(self, env: VectorScrimpEnv, observation: dict, seed: int, step: int, intrinsic: bool, tie_break: bool = True):
        """One decision step of every world: draw, tie-break, and advance the recurrent state."""
        cfg = self.config
        obs = torch.as_tensor(observation["obs"])
        vec = torch.as_tensor(observation["vec"])
        inputs = (self.h, self.c, self.messages)
        mask = self.comm_mask(env.positions)
        logits, value_ex, value_in, _, message, h_next, c_next, _, fused = self.net.step(
            obs, vec, *inputs, self.agent_index, cfg.num_agents, mask
        )
        weight = cfg.intrinsic_weight if intrinsic else 0.0
        policies = torch.softmax(logits, dim=-1).numpy().astype(np.float64)
        values = (value_ex + weight * value_in).numpy().astype(np.float64)
        ids = np.arange(len(policies))
        hold = np.all(env.positions == env.goals, axis=1) if holds_goals(cfg.tie_break) else None  # as Planner proposes
        proposed = draw_actions(policies, seed, ids, step, hold=hold)
        if cfg.tie_break == "stop" or not tie_break:
            actions = proposed  # the environment's stop rule applies (and its collision reward)
        elif cfg.tie_break == "pibt":  # the collision shield, as Planner settles in deployment
            self.counters = next_counters(self.counters, np.all(env.positions == env.goals, axis=1))
            own = own_priorities(SHIELD_PRIORITY, env.distances, env.positions, env.goals, values, self.counters, self.waits)
            self.revisits.note(env.positions)
            actions, outcome = settle_with_shield(env.distances, env.positions, env.goals, policies, proposed, own, seed=seed, step=step, agent_ids=ids,
                                                  order=SHIELD_ORDER, costs=self.guide_costs(env, ids), swappers=may_swap("pibt", False, self.waits),
                                                  revisits=self.revisits)
            self.waits = next_waits(self.waits, outcome)
        else:

            def value_fn(agents: np.ndarray, hyp_obs: np.ndarray, hyp_vec: np.ndarray) -> np.ndarray:
                index = torch.as_tensor(agents)
                feat, h2, _ = self.net.encoder(torch.as_tensor(hyp_obs), torch.as_tensor(hyp_vec), h_next[index], c_next[index])
                _, v_ex, v_in, _, _ = self.net.heads(feat, h2, fused[index])
                return (v_ex + weight * v_in).numpy()

            result = resolve_conflicts(
                env.decision_state(), proposed, policies, values, value_fn, seed=seed, step=step, agent_ids=ids, mode=cfg.tie_break
            )
            actions = result.actions
        log_prob = np.log(np.maximum(policies[ids, actions], 1e-12))
        self.h, self.c, self.messages = h_next, c_next, message
        return actions, log_prob, value_ex.numpy(), value_in.numpy(), inputs
