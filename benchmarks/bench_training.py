"""Training throughput of both presets, and which part of the work dominates it.

For each preset: one PPO rollout (``--worlds`` worlds of 8 agents, ``--steps`` steps, value-based
tie-breaking) and one PPO update over it (``--epochs`` epochs), timed as a whole and split by
wrapping the parts with timers:

- world: the environment's step without the parts listed next (rules, rewards, buffer, metrics);
  its resets (new instances) happen inside the step too;
- observations: ``build_observations`` (also inside tie-breaking's hypotheses);
- blocking: the blocking term's A* searches;
- tie_breaking: ``resolve_conflicts`` without the value callback's forward passes;
- forward: the network's forward passes (decisions and tie-breaking values) in the rollout;
- learner_forward / backward: the update's sequence replay and its backward passes.

    python benchmarks/bench_training.py --json
    python benchmarks/bench_training.py --json --ray            # + rollouts on Ray actors (local instance)

Reported: rollout agent-steps per second, learner samples (agent-steps x epochs) per second, and
each part's share of the rollout and of the update. The shares are the comparison that holds on a
shared machine; the compact preset's rates are measured next to the paper preset's in the same run.

With ``--ray [ADDRESS]``, per preset: the rollout of the in-process trainer (``LocalWorkers``, one
share) against the same work on 1 and 2 Ray actors (``RayWorkers``, ``--worlds`` worlds per actor, so
2 actors do twice the work of 1), timed per iteration after a warm-up iteration: agent-steps/s, the
speedup over in-process, and the per-iteration overhead (wall time less the slowest actor's own
collection time), split into the weights' broadcast (``ray.put``) and the rest (scheduling, gathering
the shares). Then the projection: how many rollout workers keep one learner busy, ``N = L / (epochs x
r)`` with ``r`` the measured agent-steps/s of one actor, ``epochs`` the preset's (compact 4, paper 10:
each agent-step is learnt from that often) and ``L`` the learner's samples/s measured here
(on the GPU too when torch sees one; a CPU learner otherwise, and the GPU figure is then missing).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import time
from collections import defaultdict

import numpy as np
import torch

import scrimp_runtime.env.environment as env_module
import scrimp_runtime.world.hypothesis as hypothesis_module
from scrimp_runtime.env.environment import VectorScrimpEnv
from training import agents as agents_module
from training import network as network_module
from training.agents import Agents
from training.config import make_config
from training.ppo import ppo_update
from training.rollouts import collect
from training.workers import LocalWorkers, RolloutWorker

TIMES: dict[str, float] = defaultdict(float)
INSIDE = {"tie_breaking": False, "env": False}


def _label(label):
    return label if callable(label) else (lambda: label)


@contextlib.contextmanager
def timed(owner, name: str, label, inside: str | None = None):
    """Replace ``owner.name`` by a timer adding to ``TIMES[label()]``; ``inside`` names a flag held while it runs."""
    original = getattr(owner, name)
    label = _label(label)

    def wrapper(*args, **kwargs):
        start = time.perf_counter()
        if inside:
            INSIDE[inside] = True
        try:
            return original(*args, **kwargs)
        finally:
            if inside:
                INSIDE[inside] = False
            key = label()
            if key:
                TIMES[key] += time.perf_counter() - start

    setattr(owner, name, wrapper)
    try:
        yield
    finally:
        setattr(owner, name, original)


@contextlib.contextmanager
def timed_parts():
    """Wrap the parts of the work with accumulating timers (restored afterwards)."""
    with contextlib.ExitStack() as stack:
        stack.enter_context(timed(env_module, "build_observations", lambda: "env_observations" if INSIDE["env"] else "reset_observations"))
        stack.enter_context(timed(hypothesis_module, "build_observations", "tie_observations"))
        stack.enter_context(timed(env_module, "blocking_counts", "blocking"))
        stack.enter_context(timed(VectorScrimpEnv, "step", "env_total", inside="env"))
        stack.enter_context(timed(agents_module, "resolve_conflicts", "tie_breaking_total", inside="tie_breaking"))
        stack.enter_context(timed(network_module.SCRIMPNet, "step", "net_step"))
        # the value callback's encoder passes (the encoder also runs inside SCRIMPNet.step: not counted there)
        stack.enter_context(timed(network_module.Encoder, "forward", lambda: "tie_values" if INSIDE["tie_breaking"] else None))
        yield


def measure(preset: str, worlds: int, steps: int, epochs: int, seed: int) -> dict:
    config = make_config(
        preset, None, [f"num_worlds={worlds}", f"rollout_steps={steps}", f"epochs={epochs}", "sequence_length=8", "eval_every=0", "threads=1"]
    )
    torch.manual_seed(seed)
    net = network_module.SCRIMPNet(config.network())
    optimizer = torch.optim.Adam(net.parameters(), lr=config.learning_rate)
    env = VectorScrimpEnv(worlds, config.env_config(intrinsic=False))
    agents = Agents(net, config, worlds)
    TIMES.clear()
    with timed_parts():
        start = time.perf_counter()
        rollout = collect(env, agents, config, seed, False, steps)
        rollout_seconds = time.perf_counter() - start
        rollout_parts = dict(TIMES)
        TIMES.clear()
        with timed(torch.Tensor, "backward", "backward"):
            start = time.perf_counter()
            last = np.zeros(env.num_agents)
            ppo_update(net, optimizer, config, rollout, last, last, False, np.random.default_rng(seed))
            update_seconds = time.perf_counter() - start
        update_parts = dict(TIMES)
    agent_steps = worlds * config.num_agents * steps
    part = rollout_parts.get
    tie_values = part("tie_values", 0.0)  # encoder passes of the value callback (its heads are cheap)
    shares = {
        "world": part("env_total", 0.0) - part("blocking", 0.0) - part("env_observations", 0.0),
        "observations": part("env_observations", 0.0) + part("reset_observations", 0.0) + part("tie_observations", 0.0),
        "blocking": part("blocking", 0.0),
        "tie_breaking": part("tie_breaking_total", 0.0) - tie_values - part("tie_observations", 0.0),
        "forward": part("net_step", 0.0) + tie_values,
    }
    rollout_share = {k: round(v / rollout_seconds, 3) for k, v in shares.items()}
    update_share = {
        "learner_forward": round((update_parts.get("net_step", 0.0)) / update_seconds, 3),
        "backward": round(update_parts.get("backward", 0.0) / update_seconds, 3),
    }
    return {
        "preset": preset,
        "parameters": network_module.count_parameters(net),
        "worlds": worlds,
        "agents_per_world": config.num_agents,
        "rollout_steps": steps,
        "rollout_agent_steps_per_second": round(agent_steps / rollout_seconds, 1),
        "learner_samples_per_second": round(agent_steps * epochs / update_seconds, 1),
        "rollout_seconds": round(rollout_seconds, 3),
        "update_seconds": round(update_seconds, 3),
        "rollout_share": rollout_share,
        "update_share": update_share,
        "dominant_rollout_part": max(rollout_share, key=rollout_share.get),
        "dominant_update_part": max(update_share, key=update_share.get),
    }


class TimedWorker(RolloutWorker):
    """A rollout worker that also says how long its own collection took (the actors' share of the wall time)."""

    def rollout(self, *args, **kwargs):
        start = time.perf_counter()
        result = super().rollout(*args, **kwargs)
        return (*result, time.perf_counter() - start)


def _iterations(workers, seed: int, repeats: int) -> dict:
    workers.rollouts(seed, False)  # warm-up: actors start, torch loads, first weights
    walls, slowest, broadcast = [], [], []
    for k in range(repeats):
        before = getattr(workers, "broadcast_seconds", 0.0)
        start = time.perf_counter()
        parts = workers.rollouts(seed + 1 + k, False)
        walls.append(time.perf_counter() - start)
        slowest.append(max(part[3] for part in parts))
        broadcast.append(getattr(workers, "broadcast_seconds", 0.0) - before)
    wall, compute, put = (float(np.mean(v)) for v in (walls, slowest, broadcast))
    return {"wall_seconds": round(wall, 3), "slowest_actor_seconds": round(compute, 3), "overhead_seconds": round(wall - compute, 4),
            "broadcast_seconds": round(put, 4), "gather_seconds": round(wall - compute - put, 4)}


def measure_ray(preset: str, worlds_per_worker: int, steps: int, epochs: int, seed: int, address: str, repeats: int) -> dict:
    from training import ray_workers

    ray_workers.RolloutWorker = TimedWorker  # the actors report their own collection time

    def config_for(workers: int):
        return make_config(preset, None, [f"num_worlds={worlds_per_worker * workers}", f"rollout_workers={workers}",
                                                        f"rollout_steps={steps}", f"epochs={epochs}", "eval_every=0", "threads=1"])

    torch.manual_seed(seed)
    net = network_module.SCRIMPNet(config_for(1).network())
    local = LocalWorkers(config_for(1), net)
    local.worker = TimedWorker(config_for(1), net)
    rows = [{"mode": "in-process", "actors": 0} | _iterations(local, seed, repeats)]
    for workers in (1, 2):
        pool = ray_workers.RayWorkers(config_for(workers), net, address)
        try:
            rows.append({"mode": "ray", "actors": workers} | _iterations(pool, seed, repeats))
        finally:
            pool.close()
    for row in rows:
        agent_steps = worlds_per_worker * max(1, row["actors"]) * 8 * steps
        row["rollout_agent_steps_per_second"] = round(agent_steps / row["wall_seconds"], 1)
        row["speedup_vs_in_process"] = round(row["rollout_agent_steps_per_second"] / rows[0]["rollout_agent_steps_per_second"], 2)
    per_actor = worlds_per_worker * 8 * steps / rows[1]["slowest_actor_seconds"]  # one actor's own rate

    def learner_rate(device: str) -> float:
        config = config_for(1)
        learner = network_module.SCRIMPNet(config.network()).to(device)
        optimizer = torch.optim.Adam(learner.parameters(), lr=config.learning_rate)
        rollout = local.worker.rollout(0, seed, False)[0]
        last = np.zeros(rollout.actions.shape[1])
        start = time.perf_counter()
        ppo_update(learner, optimizer, config, rollout, last, last, False, np.random.default_rng(seed))
        return rollout.actions.size * epochs / (time.perf_counter() - start)

    train_epochs = make_config(preset).epochs  # the preset's own: each agent-step is learnt from this often
    projection = {"actor_agent_steps_per_second": round(per_actor, 1), "epochs": train_epochs}
    for device in ("cpu",) + (("cuda",) if torch.cuda.is_available() else ()):
        rate = learner_rate(device)
        projection[f"{device}_learner_samples_per_second"] = round(rate, 1)
        projection[f"workers_a_{device}_learner_keeps_busy"] = round(rate / (train_epochs * per_actor), 2)
    if not torch.cuda.is_available():
        projection["gpu"] = "not measured: torch sees no GPU on this machine"
    return {"preset": preset, "worlds_per_actor": worlds_per_worker, "rollout_steps": steps, "iterations_timed": repeats,
            "rows": rows, "projection": projection}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", action="store_true", help="print only JSON")
    parser.add_argument("--worlds", type=int, default=8)
    parser.add_argument("--steps", type=int, default=64)
    parser.add_argument("--epochs", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--presets", default="compact,paper")
    parser.add_argument("--ray", nargs="?", const="local", metavar="ADDRESS", help="also rollouts on 1 and 2 Ray actors (default: a local instance)")
    parser.add_argument("--repeats", type=int, default=3, help="iterations timed per Ray row (after one warm-up)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    results = [measure(p, args.worlds, args.steps, args.epochs, args.seed) for p in args.presets.split(",")]
    out = {"benchmark": "bench_training", "torch_threads": 1, "cases": results}
    if args.ray:
        from scrimp_runtime.distributed import connect

        with connect(args.ray):
            out["ray"] = [measure_ray(p, args.worlds, args.steps, args.epochs, args.seed, args.ray, args.repeats) for p in args.presets.split(",")]
    if len(results) == 2:
        a, b = results
        out["compact_vs_paper_rollout_speedup"] = round(a["rollout_agent_steps_per_second"] / b["rollout_agent_steps_per_second"], 2)
        out["compact_vs_paper_learner_speedup"] = round(a["learner_samples_per_second"] / b["learner_samples_per_second"], 2)
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
