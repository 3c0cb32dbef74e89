"""``scrimp-train --ray``: the rollout's shares and the expert's plans on Ray actors; the learner stays here.

Each actor is a ``workers.RolloutWorker``: its own batched environment for ``num_worlds / rollout_workers``
worlds and a CPU copy of the network. Per PPO iteration the learner's weights go into the object store
once (``ray.put``) and every actor loads them from there; each actor collects one share (a pure
function of the weights and ``(seed, share)``), and the learner merges the shares in order, exactly as
``workers.LocalWorkers`` does one after the other in its own process. The expert's plans (imitation
demonstrations, DAgger labels) are items of the same actors.

An actor that dies (killed, out of memory, its node lost) is replaced by a new one and its share is
collected again (``scrimp_runtime.distributed.ActorPool``); the trainer's log counts it
(``replaced_actors``) and stderr says so. Needs the ``ray`` extra; on a cluster every node needs the
project installed (``scripts/setup.sh all,ray``).
"""

from __future__ import annotations

import sys
import time
from contextlib import ExitStack

from scrimp_runtime.distributed import ActorPool, actor_count, connect, remote_class

from .network import SCRIMPNet
from .clock import NO_LIMIT, SessionClock
from .config import TrainConfig
from .workers import RolloutWorker


class RayWorkers:
    """``rollout_workers`` actors of ``threads`` CPUs each on the Ray cluster at ``address`` ("local": a local instance)."""

    def __init__(self, config: TrainConfig, net: SCRIMPNet, address: str = "local") -> None:
        self.config, self.net = config, net
        self.replaced = 0
        self.broadcast_seconds = 0.0  # putting the weights into the object store, all iterations together
        self._stack = ExitStack()
        try:
            self.ray = self._stack.enter_context(connect(address))
            size = actor_count(config.rollout_workers, num_cpus=config.threads)
            Actor = remote_class(RolloutWorker, num_cpus=config.threads)
            self.pool = ActorPool(lambda: Actor.remote(config), size, on_replace=self._replaced)
        except BaseException:
            self._stack.close()
            raise
        self._stack.callback(self.pool.close)

    def _replaced(self, index: int, error: Exception) -> None:
        self.replaced += 1
        cause = next((line for line in reversed(str(error).splitlines()) if line.strip()), type(error).__name__)
        print(f"scrimp-train: a Ray actor died working on item {index} ({cause.strip()}); replaced, the item is redone",
              file=sys.stderr, flush=True)

    def rollouts(self, seed: int, intrinsic: bool, clock: SessionClock = NO_LIMIT) -> list:
        clock.check()
        started = time.perf_counter()
        weights = self.ray.put({key: value.detach().cpu() for key, value in self.net.state_dict().items()})
        self.broadcast_seconds += time.perf_counter() - started
        return list(self.pool.map("rollout", range(self.config.rollout_workers), seed, intrinsic, weights))

    def plans(self, jobs: list[tuple], clock: SessionClock = NO_LIMIT) -> list:
        clock.check()
        return list(self.pool.map("plan", jobs))

    def close(self) -> None:
        self._stack.close()

