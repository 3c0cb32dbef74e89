"""SCRIMP through the POGEMA adapter on POGEMA's own map generators, beside plain PIBT through the same
adapter, and what the adapter costs per step against ``Planner.step`` (run in .venv-pogema).

    .venv-pogema/bin/python benchmarks/pogema_adapter.py --json            # scripts/setup_pogema.sh makes the venv

Maps: pogema-toolbox's random generator (``random_generator.generate_map``, its density range 0.1-0.3)
and its maze generator (``MazeGenerator``, its ranges of density, wall components and straightness),
both at ``--side`` (32: 32x32 random maps, 33x33 mazes), one map per episode from the episode's seed.
POGEMA places ``--agents`` (64) agents and targets from the same seed; episodes of ``--steps`` (128)
steps, ``on_target="nothing"``, soft collisions, MAPF observations. Each episode is played by
``ScrimpPolicy()`` (the bundled model, the default settling) and ``ScrimpPolicy(planner="pibt")`` through
POGEMA's env; CSR, ISR, SoC and makespan are POGEMA's own (its metric wrappers).

Overhead: in SCRIMP's episodes every ``policy.act`` is timed and, inside it, ``Planner.step``; the ratio
is (act - step) / step, summed over all steps (what the adapter adds: reading the observations,
taking the padding off, the decisions back to actions). ``env_step_vs_planner_step`` is POGEMA's own
``env.step`` beside it. Only ratios mean something on a shared machine.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np
from pogema import GridConfig, pogema_v0
from pogema_toolbox.generators.maze_generator import MazeGenerator, MazeRangeSettings
from pogema_toolbox.generators.random_generator import MapRangeSettings, generate_map

from scrimp_runtime.integrations.pogema import ScrimpPolicy
from scrimp_runtime.planning.planner import Planner


def random_map(side: int, seed: int) -> str:
    settings = MapRangeSettings(width_min=side, width_max=side, height_min=side, height_max=side).sample(seed)
    return generate_map(settings)


def maze_map(side: int, seed: int) -> str:
    settings = MazeRangeSettings(width_min=side, width_max=side, height_min=side, height_max=side).sample(seed)
    return MazeGenerator.generate_maze(**settings)


GENERATORS = {"random": random_map, "maze": maze_map}


class Timed:
    """``Planner.step`` with each call's time kept (the inside of ``ScrimpPolicy.act``)."""

    def __init__(self) -> None:
        self.seconds: list[float] = []
        self.original = Planner.step

    def __enter__(self):
        original, seconds = self.original, self.seconds

        def step(planner, observations):
            began = time.perf_counter()
            out = original(planner, observations)
            seconds.append(time.perf_counter() - began)
            return out

        Planner.step = step
        return self

    def __exit__(self, *_):
        Planner.step = self.original


def episode(map_text: str, agents: int, steps: int, seed: int, policy: ScrimpPolicy, timings: dict | None = None) -> dict:
    env = pogema_v0(GridConfig(map=map_text, num_agents=agents, seed=seed, max_episode_steps=steps, on_target="nothing",
                               collision_system="soft", observation_type="MAPF", obs_radius=5))
    observations, _ = env.reset()
    policy.reset_states()
    while True:
        began = time.perf_counter()
        actions = policy.act(observations)
        acted = time.perf_counter()
        observations, _, terminated, truncated, infos = env.step(actions)
        stepped = time.perf_counter()
        if timings is not None:
            timings["act"] += acted - began
            timings["env"] += stepped - acted
        if all(terminated) or all(truncated):
            return infos[0]["metrics"] | {"shape": list(env.unwrapped.grid.get_obstacles(ignore_borders=True).shape)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=32, help="episodes (maps and placements) per generator")
    parser.add_argument("--agents", type=int, default=64)
    parser.add_argument("--side", type=int, default=32)
    parser.add_argument("--steps", type=int, default=128, help="max_episode_steps")
    parser.add_argument("--seed", type=int, default=0, help="the first episode's seed (maps, placements, the planners' draws)")
    parser.add_argument("--json", action="store_true", help="print JSON (the default output is the same JSON, indented)")
    args = parser.parse_args()
    scrimp, pibt = ScrimpPolicy(seed=args.seed), ScrimpPolicy(planner="pibt", seed=args.seed)
    result = {"agents": args.agents, "side": args.side, "steps": args.steps, "episodes": args.episodes, "seed": args.seed, "generators": {}}
    timings = {"act": 0.0, "env": 0.0}
    with Timed() as inner:
        for name, generate in GENERATORS.items():
            rows = {"scrimp": [], "pibt": []}
            for k in range(args.episodes):
                seed = args.seed + k
                text = generate(args.side, seed)
                rows["scrimp"].append(episode(text, args.agents, args.steps, seed, scrimp, timings))
                rows["pibt"].append(episode(text, args.agents, args.steps, seed, pibt))
                print(f"\r{name}: {k + 1}/{args.episodes}", end="", file=sys.stderr, flush=True)
            print(file=sys.stderr)
            summary = {}
            for planner, episodes in rows.items():
                summary[planner] = {key: float(np.mean([e[key] for e in episodes])) for key in ("CSR", "ISR", "SoC", "makespan", "ep_length")}
            summary["map_shapes"] = sorted({tuple(e["shape"]) for e in rows["scrimp"]})
            result["generators"][name] = summary
    step = float(sum(inner.seconds))
    result["overhead"] = {
        "steps": len(inner.seconds),
        "adapter_overhead_vs_planner_step": round((timings["act"] - step) / step, 4),
        "act_ms_per_step": round(1000 * timings["act"] / len(inner.seconds), 3),
        "planner_step_ms_per_step": round(1000 * step / len(inner.seconds), 3),
        "env_step_vs_planner_step": round(timings["env"] / step, 4),
    }
    print(json.dumps(result, indent=None if args.json else 2))


if __name__ == "__main__":
    main()
