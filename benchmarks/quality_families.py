"""Success rate by settling mode on map families with corridors: maze-like maps and the warehouse, dense.

    python benchmarks/quality_families.py --json --episodes 20 --workers 2

Maze-like maps: a random depth-first maze of one-cell corridors on a 21x21 grid (walls between the
cells of a 10x10 lattice), with ``--loops`` of its inner walls knocked out so that corridors meet in
cycles, as in MovingAI's maze maps; starts and goals from ``random_instance_on``. The warehouse is the
built-in one (one-cell aisles between shelf blocks). For every instance: SCRIMP with the PIBT shield and
with value-based tie-breaking (the bundled model unless ``--model``, sampled actions, planner seed 0),
the PIBT baseline (moves ordered by distance alone, the same shield rules) and, with ``--expert``, the
centralized expert (ECBS/CBS with a 5 s limit, then PIBT). Prints SR (%) and the mean episode length of
solved episodes per family and method; every row of one run uses the same instances.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from scrimp_runtime import GridMap, Planner, load_model, random_instance_on
from scrimp_runtime.evaluation import load_reference

MAX_STEPS = 256


def maze(side: int, seed: int, loops: float) -> GridMap:
    """A depth-first maze with one-cell corridors on a ``side x side`` grid (odd side), ``loops`` of its walls removed."""
    rng = np.random.default_rng(seed)
    n = side // 2
    blocked = np.ones((2 * n + 1, 2 * n + 1), dtype=bool)
    seen = np.zeros((n, n), dtype=bool)
    stack = [(0, 0)]
    seen[0, 0] = True
    blocked[1, 1] = False
    while stack:
        r, c = stack[-1]
        options = [(r + dr, c + dc) for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1))
                   if 0 <= r + dr < n and 0 <= c + dc < n and not seen[r + dr, c + dc]]
        if not options:
            stack.pop()
            continue
        nr, nc = options[rng.integers(len(options))]
        blocked[2 * nr + 1, 2 * nc + 1] = False
        blocked[r + nr + 1, c + nc + 1] = False  # the wall between the two lattice cells
        seen[nr, nc] = True
        stack.append((nr, nc))
    inner = [tuple(w) for w in np.argwhere(blocked[1:-1, 1:-1]) + 1 if (w[0] % 2) != (w[1] % 2)]
    for k in rng.choice(len(inner), int(loops * len(inner)), replace=False):
        blocked[inner[k]] = False
    return GridMap(blocked[1:-1, 1:-1].copy(), name=f"maze-{side}-{seed}")


def families(episodes: int, seed: int, loops: float) -> list[tuple[str, object]]:
    warehouse = GridMap.builtin("warehouse")
    out = []
    for agents in (12, 24):
        out += [(f"maze 19x19 / {agents} agents", random_instance_on(maze(21, seed * 1000 + s, loops), agents, seed * 1000 + s)) for s in range(episodes)]
    for agents in (48, 96):
        out += [(f"warehouse / {agents} agents", random_instance_on(warehouse, agents, seed * 1000 + 500 + s)) for s in range(episodes)]
    return out


_WORKER: dict = {}


def _init(model_path) -> None:
    _WORKER["model"] = load_model(model_path, threads=1)


def _run(task) -> tuple[str, str, bool, int]:
    family, method, instance = task
    if method in ("pibt", "expert"):
        paths, solved = load_reference(method)(instance, MAX_STEPS)
        return family, method, bool(solved), len(paths) - 1
    planner = Planner(instance.grid, _WORKER["model"], seed=0, tie_break=method.split()[-1])
    result = planner.solve(instance.starts, instance.goals, max_steps=MAX_STEPS)
    return family, method, bool(result.metrics.solved), int(result.metrics.episode_length)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=20, help="instances per family and team size")
    parser.add_argument("--seed", type=int, default=0, help="seed of the maps and instances")
    parser.add_argument("--loops", type=float, default=0.15, help="share of a maze's inner walls removed (default 0.15)")
    parser.add_argument("--model", help="model package folder (default: the bundled model)")
    parser.add_argument("--expert", action="store_true", help="add the centralized expert (slow on the dense cases)")
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    methods = ["SCRIMP pibt", "SCRIMP value", "pibt"] + (["expert"] if args.expert else [])
    tasks = [(family, method, instance) for method in methods for family, instance in families(args.episodes, args.seed, args.loops)]
    began = time.perf_counter()
    results: dict[tuple[str, str], list] = {}
    with ProcessPoolExecutor(args.workers, initializer=_init, initargs=(args.model,)) as pool:
        for done, (family, method, solved, steps) in enumerate(pool.map(_run, tasks, chunksize=1), start=1):
            results.setdefault((family, method), []).append((solved, steps))
            print(f"\r{done}/{len(tasks)} episodes", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    rows = []
    for (family, method), runs in results.items():
        solved = [steps for ok, steps in runs if ok]
        rows.append({"family": family, "method": method, "episodes": len(runs), "SR": round(100 * len(solved) / len(runs), 1),
                     "EL_solved": round(float(np.mean(solved)), 2) if solved else None})
    report = {"benchmark": "quality_families", "seed": args.seed, "loops": args.loops, "max_steps": MAX_STEPS,
              "wall_s": round(time.perf_counter() - began, 1), "rows": rows}
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        for row in rows:
            print(f"{row['family']:<28} {row['method']:<14} SR {row['SR']:5.1f}%  EL {row['EL_solved']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
