"""``scrimp-world``: look at maps, write random instances, and run the world with a reference policy.

    scrimp-world demo [--map warehouse] [--agents 16] [--seed 0] [--json]
    scrimp-world instance --seed 3 --agents 32 --size 30 --density 0.3 --out sets/case
    scrimp-world map warehouse
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from . import __version__
from .planning.baselines import greedy_actions
from .console import ArgumentParser
from .errors import ScrimpError
from .world.grid import GridMap, builtin_map_names, load_map
from .world.metrics import EpisodeRecorder
from .planning.model import ModelError, load_model
from .planning.planner import Planner
from .world.rules import resolve_by_stopping
from .world.scenario import load_instance, random_instance, random_instance_on
from .world.world import World


def render(grid: GridMap, positions: np.ndarray, goals: np.ndarray) -> str:
    """ASCII picture: ``@`` obstacle, ``.`` free, agents as letters (upper case on their goal), goals as ``+``."""
    rows = [["@" if cell else "." for cell in row] for row in grid.obstacles]
    for goal in goals:
        rows[goal[0]][goal[1]] = "+"
    for agent, (position, goal) in enumerate(zip(positions, goals)):
        letter = chr(ord("a") + agent % 26)
        rows[position[0]][position[1]] = letter.upper() if np.array_equal(position, goal) else letter
    return "\n".join("".join(row) for row in rows)


def _demo_policy(args: argparse.Namespace, grid: GridMap):
    """The SCRIMP Planner when a model is at hand (--model, or the bundled one), else the greedy reference."""
    if args.policy == "greedy":
        return None, "greedy distance field + stop rule (reference, not SCRIMP)"
    try:
        model = load_model(args.model)
    except ModelError as error:
        if args.policy == "scrimp" and args.model:
            raise
        print(f"scrimp-world: {error}; using the greedy reference policy", file=sys.stderr)
        return None, "greedy distance field + stop rule (reference, not SCRIMP: no model)"
    planner = Planner(grid, model, seed=args.seed)
    return planner, f"SCRIMP ({model.info.path.name}, tie-break {planner.tie_break})"


def run_demo(args: argparse.Namespace) -> int:
    if args.scen:
        instance = load_instance(args.scen, args.agents, map_path=args.map if args.map.endswith(".map") else None)
    else:
        instance = random_instance_on(load_map(args.map), args.agents, args.seed)
    world = World.from_instance(instance)
    planner, policy = _demo_policy(args, world.grid)
    recorder = EpisodeRecorder(world.on_goal)
    started = time.perf_counter()
    stopped_total = 0
    for step in range(args.max_steps):
        if world.solved:
            break
        if planner is not None:
            decisions = planner.step({k: (tuple(world.positions[k]), tuple(world.goals[k])) for k in range(world.num_agents)})
            executed = np.array([decisions[k].action for k in range(world.num_agents)])
            stopped_total += sum(d.conflict.startswith("lost") for d in decisions.values())
        else:
            proposed = greedy_actions(world.distances, world.positions, world.goals, args.seed, step)
            executed, stopped, _ = resolve_by_stopping(world.grid, world.positions, proposed)
            stopped_total += int(stopped.sum())
        outcome = world.step(executed)
        recorder.record(outcome.hit_obstacle, outcome.on_goal)
    elapsed = time.perf_counter() - started
    metrics = recorder.finish()
    result = {
        "instance": instance.name,
        "policy": policy,
        "map": f"{world.grid.height}x{world.grid.width}",
        "agents": instance.num_agents,
        "steps": int(recorder.steps[0]),
        "agents_that_lost_a_conflict": stopped_total,
        "metrics": metrics.as_dict(),
        "seconds": round(elapsed, 4),
        "ms_per_step": round(1000 * elapsed / max(1, int(recorder.steps[0])), 3),
    }
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(f"SCRIMP world demo {__version__}: {instance.name}, {instance.num_agents} agents on {result['map']}")
        print("legend: @ obstacle, + goal, a-z agent (A-Z on its goal)")
        print("start:")
        print(render(world.grid, instance.starts, instance.goals))
        print(f"after {result['steps']} steps ({'solved' if metrics.solved else 'not solved'}):")
        print(render(world.grid, world.positions, world.goals))
        print(
            f"EL {metrics.episode_length}  MR {metrics.max_reached}/{metrics.num_agents}  CO {metrics.collision_rate:.2f}%"
            f"  SR {100 * metrics.solved:.0f}%  ISR {metrics.individual_success_rate:.2f}"
            f"  SoC {metrics.sum_of_costs}  makespan {metrics.makespan}"
        )
        print(f"{result['seconds']} s in all, {result['ms_per_step']} ms per step")
        print(f"policy: {policy}")
    return 0


def run_instance(args: argparse.Namespace) -> int:
    if args.map:
        instance = random_instance_on(load_map(args.map), args.agents, args.seed)
    else:
        instance = random_instance(args.seed, args.agents, args.size, args.density)
    map_path, scen_path = instance.save(args.out)
    info = {"instance": instance.name, "map": str(map_path), "scen": str(scen_path), "agents": instance.num_agents}
    print(json.dumps(info) if args.json else f"wrote {map_path} and {scen_path} ({instance.name})")
    return 0


def run_map(args: argparse.Namespace) -> int:
    grid = load_map(args.name)
    if args.json:
        print(json.dumps({"name": grid.name, "height": grid.height, "width": grid.width, "free": grid.num_free, "text": grid.to_text()}))
    else:
        print(f"{grid!r}")
        print(grid.to_text(), end="")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = ArgumentParser(prog="scrimp-world", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="version", version=f"scrimp {__version__}")
    commands = parser.add_subparsers(dest="command", required=True)

    demo = commands.add_parser("demo", help="run one instance with SCRIMP (the bundled model; --policy greedy for the reference) and print the metrics")
    demo.add_argument("--map", default="warehouse", help=f"built-in map ({', '.join(builtin_map_names())}) or a .map file")
    demo.add_argument("--scen", help="a MovingAI .scen file (its map is found beside it unless --map is a .map file)")
    demo.add_argument("--agents", type=int, default=16, help="number of agents (default 16)")
    demo.add_argument("--seed", type=int, default=0, help="seed of the starts, goals and policy draws")
    demo.add_argument("--max-steps", type=int, default=256, help="episode limit (default 256)")
    demo.add_argument("--policy", choices=("auto", "scrimp", "greedy"), default="auto", help="auto: SCRIMP when a model is available, else greedy")
    demo.add_argument("--model", help="model package folder (default: the bundled model)")
    demo.add_argument("--json", action="store_true", help="print JSON only")
    demo.set_defaults(run=run_demo)

    inst = commands.add_parser("instance", help="write a random instance as .map + .scen")
    inst.add_argument("--seed", type=int, default=0)
    inst.add_argument("--agents", type=int, default=8)
    inst.add_argument("--size", type=int, help="world side (default: drawn from the paper's distribution)")
    inst.add_argument("--density", type=float, help="obstacle density (default: drawn from the paper's distribution)")
    inst.add_argument("--map", help="place agents on this map instead of a random one")
    inst.add_argument("--out", required=True, help="path prefix: writes PREFIX.map and PREFIX.scen")
    inst.add_argument("--json", action="store_true")
    inst.set_defaults(run=run_instance)

    show = commands.add_parser("map", help="print a built-in map or a .map file")
    show.add_argument("name", help=f"built-in map ({', '.join(builtin_map_names())}) or a .map file")
    show.add_argument("--json", action="store_true")
    show.set_defaults(run=run_map)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.run(args)
    except ScrimpError as error:
        print(f"scrimp-world: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
