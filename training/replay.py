"""What PPO and behaviour cloning share: the network re-run over stored sequences of a rollout (messages
in the graph), the minibatches of those sequences, and one optimizer step."""

from __future__ import annotations

import numpy as np
import torch

from .config import TrainConfig
from .network import SCRIMPNet
from .rollouts import Rollout


def replay(net: SCRIMPNet, rollout: Rollout, config: TrainConfig, t0: np.ndarray, worlds: np.ndarray):
    """Re-run the network over ``sequence_length`` steps from ``t0[b]`` in world ``worlds[b]``, messages in-graph.

    Yields, for each step ``l`` of the sequences, ``(times, rows, outputs...)``: the rollout time and
    agent row of each output row. The recurrent state and the messages of the first step come from the
    rollout; after that they are the network's own, so the loss at t+1 reaches the message of t.
    """
    n, length = config.num_agents, config.sequence_length
    device = next(net.parameters()).device  # the learner's (the rollout's arrays are on the CPU)

    def tensor(array, dtype=None):
        return torch.as_tensor(array, dtype=dtype, device=device)

    rows = (worlds[:, None] * n + np.arange(n)).ravel()  # (B*N,)
    base = np.repeat(t0, n)  # (B*N,)
    h = tensor(rollout.h[base, rows])
    c = tensor(rollout.c[base, rows])
    messages = tensor(rollout.messages[base, rows])  # from the rollout: no gradient into t0 - 1
    index = torch.arange(n, device=device).repeat(len(worlds))
    for step in range(length):
        times = base + step
        if step:
            fresh = tensor(rollout.starts[times, rows])[:, None]
            h, c, messages = h.masked_fill(fresh, 0.0), c.masked_fill(fresh, 0.0), messages.masked_fill(fresh, 0.0)
        mask = None
        if config.comm_radius > 0:
            cells = tensor(rollout.positions[times, rows], torch.float32).reshape(-1, n, 2)
            mask = (torch.cdist(cells, cells) <= config.comm_radius).reshape(-1, n)
        logits, value_ex, value_in, blocking, messages, h, c, _, _ = net.step(
            tensor(rollout.obs[times, rows]), tensor(rollout.vec[times, rows]), h, c, messages, index, n, mask
        )
        yield times, rows, logits, value_ex, value_in, blocking


def sequence_batches(config: TrainConfig, num_worlds: int, steps: int, rng: np.random.Generator):
    """Minibatches of (chunk start, worlds) covering every chunk of every world once, shuffled."""
    starts = np.arange(0, steps, config.sequence_length)
    pairs = np.array([(t0, e) for t0 in starts for e in range(num_worlds)])
    rng.shuffle(pairs)
    per_batch = max(1, config.minibatch_size // (config.num_agents * config.sequence_length))
    for first in range(0, len(pairs), per_batch):
        batch = pairs[first : first + per_batch]
        yield batch[:, 0], batch[:, 1]


def optimize(net, optimizer, config, loss) -> float:
    """One Adam step on ``loss``, its gradient's norm (over the parameters the optimizer learns) clipped."""
    net.zero_grad()  # (every parameter's: a value-only run's frozen ones collect gradients too)
    loss.backward()
    learned = [p for group in optimizer.param_groups for p in group["params"]]
    norm = torch.nn.utils.clip_grad_norm_(learned, config.grad_clip)
    optimizer.step()
    return float(norm)
