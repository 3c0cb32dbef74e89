"""Large maps: the time to a first decision and the distance cache's memory, on a serpentine and a random map.

For each map (``--size`` square; a serpentine of one-cell corridors joined at alternating ends, and
random obstacles at 15%) and each team size of ``--agents``: the seconds to place the instance, to
build the ``Planner``, to the first decision (every goal's distance field is computed then) and of the
second step (fields cached: the reference in the same run, so the ratio says what the fields cost),
the distance cache's bytes against its bound (and the searches it ran), for 1 and 2 threads, and, for lifelong use, the cache's bytes after
``--batches`` rounds of new goals for every agent (it must stay at or under the bound once one
round's fields fit in it).

    python benchmarks/bench_large_map.py --json --size 1024 --agents 128,1024
"""

from __future__ import annotations

import argparse
import json
import resource
import time

import numpy as np

from scrimp_runtime import GridMap, Planner
from scrimp_runtime.world.scenario import random_instance_on


def serpentine(size: int) -> GridMap:
    obstacles = np.zeros((size, size), dtype=bool)
    for row in range(1, size, 2):
        obstacles[row, :] = True
        obstacles[row, size - 1 if (row // 2) % 2 == 0 else 0] = False
    return GridMap(obstacles, name=f"serpentine-{size}")


def random_map(size: int, density: float, seed: int) -> GridMap:
    return GridMap(np.random.default_rng(seed).random((size, size)) < density, name=f"random-{size}-{density:g}")


def measure(grid: GridMap, agents: int, seed: int, batches: int, bound: int | None, threads: int = 1) -> dict:
    began = time.perf_counter()
    instance = random_instance_on(grid, agents, seed)
    placed = time.perf_counter() - began
    began = time.perf_counter()
    planner = Planner(grid, seed=seed, distance_cache_bytes=bound, threads=threads)
    built = time.perf_counter() - began
    goals = {k: tuple(int(v) for v in instance.goals[k]) for k in range(agents)}
    began = time.perf_counter()
    decisions = planner.step({k: (tuple(int(v) for v in instance.starts[k]), goals[k]) for k in range(agents)})
    first = time.perf_counter() - began
    began = time.perf_counter()
    decisions = planner.step({k: (d.next_cell, goals[k]) for k, d in decisions.items()})
    second = time.perf_counter() - began
    out = {
        "map": grid.name, "free_cells": grid.num_free, "agents": agents, "threads": threads,
        "place_s": round(placed, 3), "planner_s": round(built, 3), "first_step_s": round(first, 3), "second_step_s": round(second, 4),
        "first_over_second": round(first / second, 1),
        "cache_mib": round(planner.distances.nbytes / 2**20, 1), "bound_mib": round(planner.distances.max_bytes / 2**20, 1),
        "field_mib": round(planner.distances.field_bytes / 2**20, 2), "searches": planner.distances.computed,
    }
    labels = grid.components()
    free = np.argwhere(labels >= 0)
    regions = {int(label): free[labels[free[:, 0], free[:, 1]] == label] for label in np.unique(labels[labels >= 0])}
    rng = np.random.default_rng(seed)
    after = []
    for _ in range(batches):  # lifelong: every agent gets a new goal in its own region, a step is taken
        goals, taken = {}, set()
        for k, d in decisions.items():
            region = regions[int(labels[d.next_cell])]
            for _ in range(100):  # a small region may have no cell left: the agent keeps its goal
                pick = tuple(int(v) for v in region[rng.integers(len(region))])
                if pick not in taken:
                    goals[k] = pick
                    break
            else:
                goals[k] = tuple(int(v) for v in instance.goals[k])
            taken.add(goals[k])
        decisions = planner.step({k: (d.next_cell, goals[k]) for k, d in decisions.items()})
        after.append(round(planner.distances.nbytes / 2**20, 1))
    out["cache_mib_after_each_batch"] = after
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", type=int, default=1024)
    parser.add_argument("--agents", default="128,1024", help="comma-separated team sizes")
    parser.add_argument("--maps", default="serpentine,random", help="serpentine, random or both")
    parser.add_argument("--batches", type=int, default=3, help="rounds of new goals after the first two steps")
    parser.add_argument("--bound-mib", type=float, help="the distance cache's bound (default: the Planner's)")
    parser.add_argument("--threads", default="1,2", help="comma-separated thread counts of the Planner (distance searches and inference)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    bound = None if args.bound_mib is None else int(args.bound_mib * 2**20)
    maps = {"serpentine": lambda: serpentine(args.size), "random": lambda: random_map(args.size, 0.15, args.seed)}
    rows = []
    for name in args.maps.split(","):
        grid = maps[name]()
        for agents in (int(a) for a in args.agents.split(",")):
            for threads in (int(t) for t in args.threads.split(",")):
                rows.append(measure(grid, agents, args.seed, args.batches, bound, threads))
                print(json.dumps(rows[-1]), flush=True) if not args.json else None
    out = {"benchmark": "large maps: time to the first decision and distance-cache memory", "size": args.size, "cases": rows,
           "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss // 1024}
    print(json.dumps(out, indent=2 if args.json else None))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
