"""Imitation learning from the centralized expert: its plans (here or on workers), behaviour cloning on
demonstrations of fresh instances (or of the store), and DAgger labels of visited states."""

from __future__ import annotations

import math
from collections import Counter

import numpy as np
import torch
from torch.nn import functional as F

from scrimp_runtime.world.rules import STAY

from .clock import NO_LIMIT, SessionClock
from .config import TrainConfig
from .demonstrations import DemonstrationStore, family_of, parse_mix
from .expert import ExpertConfig, plan
from .replay import optimize, replay, sequence_batches
from .rollouts import Rollout, collect


def plan_here(config: TrainConfig, jobs: list[tuple], clock: SessionClock = NO_LIMIT) -> list:
    """The expert's plans for ``jobs`` (``(instance, starts, goals, seed)`` each), one after another in this process."""
    results = []
    for instance, starts, goals, seed in jobs:
        clock.check()
        results.append(expert_plan(instance, starts, goals, config, seed))
    return results


def _count_solvers(solvers: Counter, result) -> None:
    solvers[result.solver] += 1
    solvers["unsolved"] += int(not result.solved)


def imitation_loss(net, config: TrainConfig, rollout: Rollout, labels: np.ndarray, t0: int, worlds: np.ndarray):
    """Cross-entropy of the network's policy on expert ``labels (T, A)`` (-1 = no label) over one chunk."""
    losses = []
    for t, rows, logits, *_ in replay(net, rollout, config, t0, worlds):
        target = torch.as_tensor(labels[t, rows], device=logits.device)
        keep = target >= 0
        if keep.any():
            losses.append(F.cross_entropy(logits[keep], target[keep], reduction="sum") / max(1, int(keep.sum())))
    return torch.stack(losses).mean() if losses else None


def expert_plan(instance, starts, goals, config: TrainConfig, seed: int, solvers: Counter | None = None):
    """The expert's plan from a state; ``solvers`` counts what produced each plan ("ecbs", "cbs",
    "lacam", "pibt") and how many plans ended unsolved ("unsolved")."""
    expert = ExpertConfig(time_limit=config.expert_time_limit, max_steps=config.max_episode_steps, seed=seed, suboptimality=config.expert_suboptimality,
                          lacam_time_limit=config.expert_lacam_time_limit)
    result = plan(instance.grid, starts, goals, expert)
    if solvers is not None:
        _count_solvers(solvers, result)
    return result


def expert_actions_for(instance, starts, goals, config: TrainConfig, seed: int, solvers: Counter | None = None) -> np.ndarray:
    """The expert's joint actions from a state, ``(T, N)`` (see ``expert_plan``)."""
    return expert_plan(instance, starts, goals, config, seed, solvers).actions


def imitation_iteration(env, agents, net, optimizer, config: TrainConfig, seed: int, intrinsic: bool, rng, clock: SessionClock = NO_LIMIT,
                        workers=None) -> dict:
    """Behaviour cloning on expert demonstrations of fresh instances (the states the expert visits);
    ``workers`` (``LocalWorkers`` or, with ``--ray``, Ray actors; this process when None) make the expert's plans."""
    num_worlds, n = env.num_worlds, config.num_agents
    solvers: Counter = Counter()
    store = DemonstrationStore(config.demo_store) if config.demo_store else None
    replayed = None
    if store is not None and float(rng.random()) < config.demo_replay:
        relabelled = None if config.demo_relabelled < 0 else config.demo_relabelled
        replayed = store.sample(num_worlds, n, rng, env.config.tile_shape(), relabelled, parse_mix(config.demo_families))
    if replayed is not None:  # clone stored demonstrations: no expert call
        instances, plans = [d.instance for d in replayed], [d.actions for d in replayed]
    else:
        env.reset(seed=seed)  # draws the fresh instances (collect starts them again from the same seed)
        instances = list(env.instances)
        jobs = [(i, i.starts, i.goals, seed) for i in instances]
        plans = []
        for instance, result in zip(instances, workers.plans(jobs, clock) if workers else plan_here(config, jobs, clock)):
            _count_solvers(solvers, result)
            plans.append(result.actions)
            if store is not None:
                store.add(instance, result.actions, result.solver, result.solved, family=family_of(instance.grid))
    length = max(1, max(len(p) for p in plans))
    steps = int(math.ceil(length / config.sequence_length) * config.sequence_length)
    demo = np.full((steps, num_worlds * n), -1, dtype=np.int64)
    for e, actions in enumerate(plans):
        demo[: len(actions), e * n : (e + 1) * n] = actions

    def actions_fn(t: int, info) -> np.ndarray:
        return np.where(demo[t] >= 0, demo[t], STAY)

    rollout = collect(env, agents, config, seed, intrinsic, steps, actions_fn, instances=instances, clock=clock)
    # a world's demonstration ends where its plan ends (later steps belong to an autoreset episode)
    labels = demo.copy()
    total, count = 0.0, 0
    for _ in range(config.epochs):
        for t0, worlds in sequence_batches(config, num_worlds, steps, rng):
            clock.check()
            loss = imitation_loss(net, config, rollout, labels, t0, worlds)
            if loss is None:
                continue
            optimize(net, optimizer, config, config.imitation_coef * loss)
            total += float(loss.detach())
            count += 1
    record = {"imitation": total / max(1, count), "demonstration_steps": int((labels >= 0).sum() // n),
              "expert_solvers": dict(sorted(solvers.items())), "replayed": 0 if replayed is None else len(replayed)}
    if store is not None:
        record["demo_store_skipped"] = store.skipped
    return record


def dagger_update(net, optimizer, config: TrainConfig, rollout: Rollout, seed: int, rng, clock: SessionClock = NO_LIMIT, workers=None) -> dict:
    """Relabel a few visited states with the expert planning from them (by ``workers``), and clone those labels."""
    steps, total = rollout.actions.shape
    n = config.num_agents
    num_worlds = total // n
    labels = np.full((steps, total), -1, dtype=np.int64)
    chunks = np.arange(0, steps, config.sequence_length)
    picked = []
    solvers: Counter = Counter()
    states = []  # (t, world) of each relabelled state
    for _ in range(config.dagger_states):
        t = int(rng.integers(0, steps))
        states.append((t, int(rng.integers(0, num_worlds))))
    jobs = [(rollout.instances[t][e], rollout.positions[t, e * n : (e + 1) * n], rollout.goals[t, e * n : (e + 1) * n], seed + k)
            for k, (t, e) in enumerate(states)]
    for (t, e), result in zip(states, workers.plans(jobs, clock) if workers else plan_here(config, jobs, clock)):
        _count_solvers(solvers, result)
        if len(result.actions):
            labels[t, e * n : (e + 1) * n] = result.actions[0]
            picked.append((int(chunks[chunks <= t].max()), e))
    if not picked:
        return {}
    starts, worlds = np.array(picked).T
    loss = imitation_loss(net, config, rollout, labels, starts, worlds)
    if loss is None:
        return {}
    optimize(net, optimizer, config, config.imitation_coef * loss)
    return {"dagger": float(loss.detach()), "dagger_solvers": dict(sorted(solvers.items()))}
