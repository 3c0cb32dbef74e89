"""Demonstrations where the policy fails: relabel the windows in which it falls behind the expert.

The idea of MAPF-GPT-DDG (Andreychuk et al. 2025): behaviour cloning on the expert's own episodes only
shows the policy states the expert visits, never the ones the policy gets itself into. So, on fresh
instances of every map family:

1. the current policy plays the instance with the deployed settling (``Planner``, the model exported
   to ONNX, run by onnxruntime as in deployment; ``tie_break`` as asked, the default ``auto``);
2. every ``window`` steps of that episode (and at its end) the expert plans from the state reached:
   ``M(t)``, the makespan of its plan from step t (``max_steps`` plus the agents still off their goals
   when it does not solve);
3. the window where the expert's makespan jumps most, ``J = window + M(t + window) - M(t)`` (the steps
   the policy lost against the expert there), is relabelled: the expert's plan from the state at its
   start becomes a demonstration of kind ``relabelled`` in the store (``DemonstrationStore``). A window
   with ``J <= 0`` (the policy kept up) adds nothing.

``fresh`` (a share of instances, ``fresh``) also stores the expert's plan from the instance's starts,
so that one store holds both kinds; ``TrainConfig.demo_relabelled`` and ``demo_families`` choose the
mix the trainer replays. Instances come from seeds with ``TRAINING_SEED_BIT`` set (no evaluation set
draws them), keyed by ``(seed, family, index)``.

    scrimp-train relabel --model runs/campaign/model --store ~/scrimp-demos --families maze,warehouse,random \\
        --agents 16 --side 24 --instances 8 --seed 1
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass

import numpy as np

from scrimp_runtime.console import ArgumentParser
from scrimp_runtime.errors import ScrimpError
from scrimp_runtime.planning.planner import SETTLE_MODES, Planner
from scrimp_runtime.world.families import TRAINING_SEED_BIT, family_map
from scrimp_runtime.world.keyed_random import keyed_hash, keyed_uniform
from scrimp_runtime.world.scenario import Instance, random_instance, random_instance_on

from .demonstrations import DEMO_FAMILIES, DemonstrationStore
from .expert import ExpertConfig, plan

RELABEL_FAMILIES = DEMO_FAMILIES  # "random": the paper's random worlds (30% obstacles here)
RANDOM_DENSITY = 0.3


def family_instance(family: str, side: int, agents: int, seed: int) -> Instance:
    """An instance of ``family`` (``RELABEL_FAMILIES``) of ``side`` cells and ``agents`` agents from ``seed``."""
    if family == "random":
        return random_instance(seed, agents, side, RANDOM_DENSITY)
    return random_instance_on(family_map(family, side, seed), agents, seed)


def training_instance(family: str, side: int, agents: int, seed: int) -> Instance:
    """An instance of ``family`` from a seed with ``TRAINING_SEED_BIT`` set (never an evaluation set's)."""
    return family_instance(family, side, agents, TRAINING_SEED_BIT | (int(seed) & (TRAINING_SEED_BIT - 1)))


@dataclass(frozen=True)
class Window:
    """The window the policy lost most in: it starts at ``step``; ``lost`` steps against the expert."""

    step: int
    lost: int
    expert_makespans: tuple[int, ...]  # M(t) at every checkpoint


def expert_makespan(instance: Instance, cells: np.ndarray, expert: ExpertConfig):
    """``(M, plan)``: the expert's plan from ``cells`` and its makespan (unsolved: ``max_steps`` plus the
    agents it leaves off their goals)."""
    result = plan(instance.grid, cells, instance.goals, expert)
    if result.solved:
        return int(result.makespan), result
    off = int(np.sum(np.any(result.paths[-1] != instance.goals, axis=1)))
    return expert.max_steps + off, result


def worst_window(instance: Instance, paths: np.ndarray, window: int, expert: ExpertConfig) -> tuple[Window, object | None]:
    """The window of the policy's episode ``paths (T + 1, N, 2)`` where the expert's makespan jumps most,
    and the expert's plan from its start (None when no window lost a step)."""
    last = len(paths) - 1
    checkpoints = sorted(set(range(0, last + 1, window)) | {last})
    spans, plans = [], []
    for t in checkpoints:
        m, result = expert_makespan(instance, paths[t], expert)
        spans.append(m)
        plans.append(result)
    best, lost = 0, 0
    for k in range(len(checkpoints) - 1):
        jump = (checkpoints[k + 1] - checkpoints[k]) + spans[k + 1] - spans[k]
        if jump > lost:
            best, lost = k, jump
    found = Window(checkpoints[best], lost, tuple(spans))
    return found, (plans[best] if lost > 0 else None)


def relabel(model, store: DemonstrationStore, families: list[str], side: int, agents: int, instances: int, seed: int,
            window: int = 16, max_steps: int = 256, tie_break: str = "auto", fresh: float = 0.0,
            expert: ExpertConfig | None = None, log=None) -> dict:
    """Play ``instances`` fresh instances of each family with the policy and relabel each one's worst window
    into ``store``; ``fresh`` the share of instances whose expert demonstration from the starts is stored
    too. Returns counts per family (and the mean steps lost in the relabelled windows)."""
    if window < 1 or instances < 1 or agents < 1:
        raise ScrimpError(f"relabel needs window, instances and agents >= 1, got {window}, {instances}, {agents}")
    unknown = [f for f in families if f not in RELABEL_FAMILIES]
    if unknown or not families:
        raise ScrimpError(f"relabel: families must be some of {', '.join(RELABEL_FAMILIES)}, got {families!r}")
    if tie_break not in SETTLE_MODES:
        raise ScrimpError(f"relabel: tie_break must be one of {', '.join(SETTLE_MODES)}, got {tie_break!r}")
    if not 0.0 <= fresh <= 1.0:
        raise ScrimpError(f"relabel: fresh must be in [0, 1], got {fresh!r}")
    expert = expert or ExpertConfig(time_limit=1.0, max_steps=max_steps, lacam_time_limit=5.0)
    summary: dict = {}
    for family in families:
        counts = {"instances": 0, "policy_solved": 0, "relabelled": 0, "fresh": 0, "steps_lost": []}
        for index in range(instances):
            key = int(keyed_hash(seed, RELABEL_FAMILIES.index(family), index)[0] >> np.uint64(2))
            instance = training_instance(family, side, agents, key)
            began = time.perf_counter()
            episode = Planner(instance.grid, model, seed=key & 0xFFFFFFFF, tie_break=tie_break).solve(instance.starts, instance.goals, max_steps)
            counts["instances"] += 1
            counts["policy_solved"] += int(episode.metrics.solved)
            found, result = worst_window(instance, episode.paths, window, expert)
            if result is not None and len(result.actions):
                start = Instance(instance.grid, episode.paths[found.step], instance.goals)
                store.add(start, result.actions, result.solver, result.solved, kind="relabelled", family=family)
                counts["relabelled"] += 1
                counts["steps_lost"].append(found.lost)
            if fresh and float(keyed_uniform(seed, 0xF5E, RELABEL_FAMILIES.index(family), index)[0]) < fresh:
                first = plan(instance.grid, instance.starts, instance.goals, expert)
                store.add(instance, first.actions, first.solver, first.solved, kind="fresh", family=family)
                counts["fresh"] += 1
            if log is not None:
                log(f"relabel {family} {index + 1}/{instances}: policy {'solved' if episode.metrics.solved else 'unsolved'} in "
                    f"{len(episode.paths) - 1} steps, worst window at step {found.step} lost {found.lost} "
                    f"(expert makespans {list(found.expert_makespans)}), {time.perf_counter() - began:.1f} s")
        lost = counts.pop("steps_lost")
        counts["mean_steps_lost"] = float(np.mean(lost)) if lost else 0.0
        summary[family] = counts
    return summary


def build_parser() -> argparse.ArgumentParser:
    parser = ArgumentParser(prog="scrimp-train relabel", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", help="model package folder (scrimp-export; default: the bundled model)")
    parser.add_argument("--store", required=True, help="demonstration store folder (outside the repository)")
    parser.add_argument("--families", default="maze,warehouse,rooms,random", help=f"comma-separated, of {', '.join(RELABEL_FAMILIES)}")
    parser.add_argument("--side", type=int, default=24, help="map side (cells)")
    parser.add_argument("--agents", type=int, default=16, help="agents per instance (the trainer replays demonstrations of its num_agents)")
    parser.add_argument("--instances", type=int, default=4, help="instances per family")
    parser.add_argument("--seed", type=int, default=0, help="keys the instances (with TRAINING_SEED_BIT set)")
    parser.add_argument("--window", type=int, default=16, help="steps between the expert's checkpoints")
    parser.add_argument("--max-steps", type=int, default=256, help="episode limit (and the expert's horizon)")
    parser.add_argument("--tie-break", default="auto", choices=SETTLE_MODES, help="the policy's settling (default: the deployed one)")
    parser.add_argument("--fresh", type=float, default=0.0, help="share of instances whose expert plan from the starts is stored too")
    parser.add_argument("--expert-time-limit", type=float, default=1.0, help="seconds of CBS/ECBS per expert plan (then PIBT, then LaCAM)")
    parser.add_argument("--lacam-time-limit", type=float, default=5.0, help="seconds of LaCAM per expert plan when PIBT does not solve")
    parser.add_argument("--json", action="store_true", help="print the counts as JSON")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        from scrimp_runtime import load_model

        model = load_model(args.model)
        expert = ExpertConfig(time_limit=args.expert_time_limit, max_steps=args.max_steps, lacam_time_limit=args.lacam_time_limit)
        families = [f for f in args.families.split(",") if f]
        summary = relabel(model, DemonstrationStore(args.store), families, args.side, args.agents, args.instances, args.seed,
                          args.window, args.max_steps, args.tie_break, args.fresh, expert,
                          log=None if args.json else (lambda line: print(line, file=sys.stderr, flush=True)))
    except ScrimpError as error:
        print(f"scrimp-train relabel: error: {error}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(summary))
    else:
        for family, counts in summary.items():
            print(f"{family}: {counts['relabelled']} relabelled windows, {counts['fresh']} fresh demonstrations; the policy solved "
                  f"{counts['policy_solved']} of {counts['instances']}; mean steps lost in a relabelled window {counts['mean_steps_lost']:.1f}")
    return 0
