"""PPO: GAE on the extrinsic and intrinsic streams, the clipped losses, and the epochs of one update."""

from __future__ import annotations

import numpy as np
import torch
from torch.nn import functional as F

from .clock import NO_LIMIT, SessionClock
from .config import TrainConfig
from .replay import optimize, replay, sequence_batches
from .rollouts import Rollout


def gae(rewards: np.ndarray, values: np.ndarray, dones: np.ndarray, last_values: np.ndarray, gamma: float, lam: float):
    """Generalised advantage estimation over ``(T, A)`` arrays; ``dones[t]`` ends the episode after step t.

    Returns ``(advantages, returns)``. An episode that ended (solved or cut at the step limit) is not
    bootstrapped; the rollout's last step is, with ``last_values``.
    """
    steps = len(rewards)
    advantages = np.zeros_like(rewards, dtype=np.float64)
    running = np.zeros(rewards.shape[1], dtype=np.float64)
    for t in reversed(range(steps)):
        next_values = last_values if t == steps - 1 else values[t + 1]
        alive = 1.0 - dones[t]
        delta = rewards[t] + gamma * next_values * alive - values[t]
        running = delta + gamma * lam * alive * running
        advantages[t] = running
    return advantages, advantages + values


def ppo_losses(config: TrainConfig, outputs, rollout: Rollout, adv, ret_ex, ret_in):
    t, rows, logits, value_ex, value_in, blocking = outputs

    def tensor(array, dtype=torch.float32):  # on the learner's device
        return torch.as_tensor(array, dtype=dtype, device=logits.device)

    actions = tensor(rollout.actions[t, rows], torch.int64)
    log_probs = torch.log_softmax(logits, dim=-1)
    new_log_prob = log_probs.gather(1, actions[:, None]).squeeze(1)
    ratio = torch.exp(new_log_prob - tensor(rollout.log_prob[t, rows]))
    advantage = tensor(adv[t, rows])
    policy = -torch.min(ratio * advantage, torch.clamp(ratio, 1 - config.clip, 1 + config.clip) * advantage).mean()

    def clipped_value_loss(value, old, target):
        old = tensor(old)
        target = tensor(target)
        clipped = old + torch.clamp(value - old, -config.clip, config.clip)
        return torch.max((value - target) ** 2, (clipped - target) ** 2).mean()

    value_ex_loss = clipped_value_loss(value_ex, rollout.value_ex[t, rows], ret_ex[t, rows])
    value_in_loss = clipped_value_loss(value_in, rollout.value_in[t, rows], ret_in[t, rows])
    entropy = -(log_probs.exp() * log_probs).sum(dim=1).mean()
    valid = F.binary_cross_entropy_with_logits(logits, tensor(rollout.valid[t, rows]))
    blocking_loss = F.binary_cross_entropy(blocking.clamp(1e-6, 1 - 1e-6), tensor(rollout.blocking[t, rows]))
    if config.trainable == "value":  # the policy frozen: the value losses alone (only the value heads are in the optimizer)
        total = config.value_coef * (value_ex_loss + value_in_loss)
        return total, {"value_ex": value_ex_loss, "value_in": value_in_loss}
    total = (
        policy
        + config.value_coef * (value_ex_loss + value_in_loss)
        - config.entropy_coef * entropy
        + config.valid_coef * valid
        + config.blocking_coef * blocking_loss
    )
    return total, {"policy": policy, "value_ex": value_ex_loss, "value_in": value_in_loss, "entropy": entropy, "valid": valid, "blocking": blocking_loss}


def ppo_update(net, optimizer, config: TrainConfig, rollout: Rollout, last_ex, last_in, intrinsic: bool, rng, clock: SessionClock = NO_LIMIT) -> dict:
    adv_ex, ret_ex = gae(rollout.reward_ex, rollout.value_ex, rollout.dones, last_ex, config.gamma, config.gae_lambda)
    adv_in, ret_in = gae(rollout.reward_in, rollout.value_in, rollout.dones, last_in, config.gamma, config.gae_lambda)
    adv = adv_ex + (config.intrinsic_weight * adv_in if intrinsic else 0.0)
    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    steps, total = rollout.actions.shape
    num_worlds = total // config.num_agents
    sums: dict[str, float] = {}
    count = 0
    for _ in range(config.epochs):
        for t0, worlds in sequence_batches(config, num_worlds, steps, rng):
            clock.check()
            losses = []
            for outputs in replay(net, rollout, config, t0, worlds):
                loss, parts = ppo_losses(config, outputs, rollout, adv, ret_ex, ret_in)
                losses.append(loss)
                for key, value in parts.items():
                    sums[key] = sums.get(key, 0.0) + float(value.detach())
                count += 1
            sums["grad_norm"] = sums.get("grad_norm", 0.0) + optimize(net, optimizer, config, torch.stack(losses).mean()) * len(losses)
    return {key: value / max(1, count) for key, value in sums.items()}
