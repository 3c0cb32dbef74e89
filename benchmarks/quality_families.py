"""Success rate by settling mode on map families with corridors and on held-back generated maps.

    python benchmarks/quality_families.py --json --episodes 20 --workers 2 [--sets corridors,heldout]

``corridors``: maze-like maps of 19x19 (``scrimp_runtime.world.families``: a depth-first maze of
one-cell corridors with 15% of its inner walls knocked out, a new maze per instance) with 12 and 24
agents, and the built-in warehouse (one-cell aisles) with 48 and 96. ``heldout``: 64 agents on 32x32
maps of each generated family (and 32 on the maze) (maze, rooms with doors, warehouse aisles, city blocks), from seeds below
2**32, which training never draws (it uses seeds with bit 62 set): maps and instances no model saw.
For every instance: SCRIMP with the PIBT shield (agents holding their goals, the default; PIBT's
priorities, the candidates by guide cost, LaCAM*'s swap for every agent and no return to a configuration
the team stood on), the same with the candidates by distance (``SCRIMP pibt closer``, the candidate
order ``"closer"``, the shield's order before; not in the default rows), with the shield and
sampled actions on goals too (``hold_goals=False``, the rule before holding), with
value-based tie-breaking, and with the real-time LaCAM lookahead (``tie_break="lacam"``) (the bundled
model unless ``--model``, sampled actions, planner seed 0), the PIBT baseline (moves ordered by distance
alone, the same shield rules, no swaps), the shield's floor ``pibt-guided`` (the same by guide cost with
the swap for every agent and no return to a configuration), ``pibt-swap`` (that floor by distance, the
floor of ``SCRIMP pibt closer``), the lookahead ordered by distance (``lacam``) and, with ``--expert``, the centralized expert (ECBS/CBS with a 5 s
limit, then PIBT, then 5 s of LaCAM). Prints SR (%) and the mean episode length of solved episodes per
family and method, and with the expert each row's sum of costs against the expert's (the mean ratio over
the instances both solve); every row of one run uses the same instances.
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
from scrimp_runtime.world.metrics import path_metrics
from scrimp_runtime.world.families import FAMILIES, family_map

MAX_STEPS = 256
SETS = ("corridors", "heldout")


def families(episodes: int, seed: int, sets=SETS) -> list[tuple[str, object]]:
    out = []
    if "corridors" in sets:
        warehouse = GridMap.builtin("warehouse")
        for agents in (12, 24):
            out += [(f"maze 19x19 / {agents} agents", random_instance_on(family_map("maze", 19, seed * 1000 + s), agents, seed * 1000 + s))
                    for s in range(episodes)]
        for agents in (48, 96):
            out += [(f"warehouse / {agents} agents", random_instance_on(warehouse, agents, seed * 1000 + 500 + s)) for s in range(episodes)]
    if "heldout" in sets:
        for name in FAMILIES:
            for agents in (32, 64) if name == "maze" else (64,):
                out += [(f"held-out {name} 32x32 / {agents} agents", random_instance_on(family_map(name, 32, seed * 1000 + s), agents, seed * 1000 + s))
                        for s in range(episodes)]
    return out


_WORKER: dict = {}
# the model's rows: settling mode, Planner's hold_goals and candidate order (None: the mode's default)
SCRIMP_METHODS = {"SCRIMP pibt": ("pibt", None, None), "SCRIMP pibt sampled": ("pibt", False, None), "SCRIMP pibt closer": ("pibt", None, "closer"),
                  "SCRIMP value": ("value", None, None), "SCRIMP lacam": ("lacam", None, None)}
EXTRA_METHODS = ("SCRIMP pibt closer",)  # model rows only on request (--methods)
# reference planners (scrimp-eval's): plain PIBT, PIBT with swaps (the floor of the shield by distance), PIBT by guide cost
# with swaps (the shield's floor) and the lookahead, by distance; the expert
REFERENCES = ("pibt", "pibt-swap", "pibt-guided", "lacam", "expert")


def _init(model_path) -> None:
    _WORKER["model"] = load_model(model_path, threads=1)


def _run(task) -> tuple[str, str, bool, int, int]:
    """``(family, method, solved, episode length, sum of costs)`` of one ``(family, method, instance)``."""
    family, method, instance = task
    if method in REFERENCES:
        paths, solved = load_reference(method)(instance, MAX_STEPS)[:2]  # a reference may add its outcome and reason
        return family, method, bool(solved), len(paths) - 1, int(path_metrics(paths, instance.goals).sum_of_costs)
    tie_break, hold_goals, order = SCRIMP_METHODS[method]
    planner = Planner(instance.grid, _WORKER["model"], seed=0, tie_break=tie_break, hold_goals=hold_goals, candidate_order=order)
    result = planner.solve(instance.starts, instance.goals, max_steps=MAX_STEPS)
    return family, method, bool(result.metrics.solved), int(result.metrics.episode_length), int(result.metrics.sum_of_costs)


def soc_against(runs: list[tuple[bool, int, int]], expert: list[tuple[bool, int, int]]) -> float | None:
    """The mean over the instances both solve of a method's sum of costs over the expert's (None: no such instance)."""
    ratios = [soc / reference for (ok, _, soc), (done, _, reference) in zip(runs, expert) if ok and done and reference > 0]
    return round(float(np.mean(ratios)), 3) if ratios else None


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=20, help="instances per family and team size")
    parser.add_argument("--seed", type=int, default=0, help="seed of the maps and instances")
    parser.add_argument("--sets", default=",".join(SETS), help=f"which instance sets, comma-separated: {', '.join(SETS)} (default both)")
    parser.add_argument("--model", help="model package folder (default: the bundled model)")
    parser.add_argument("--expert", action="store_true", help="add the centralized expert (slow on the dense cases)")
    parser.add_argument("--methods", help="only these rows, comma-separated (default: every SCRIMP mode but the shield by distance, pibt, pibt-swap, pibt-guided and lacam; "
                                          "the expert with --expert)")
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    sets = tuple(args.sets.split(","))
    if not set(sets) <= set(SETS):
        parser.error(f"--sets: choose from {', '.join(SETS)}, got {args.sets!r}")
    methods = [m for m in SCRIMP_METHODS if m not in EXTRA_METHODS] + ["pibt", "pibt-swap", "pibt-guided", "lacam"] + (["expert"] if args.expert else [])
    if args.methods:
        methods = args.methods.split(",")
        unknown = sorted(set(methods) - set(SCRIMP_METHODS) - set(REFERENCES))
        if unknown:
            parser.error(f"--methods: unknown {', '.join(unknown)}; choose from {', '.join([*SCRIMP_METHODS, *REFERENCES])}")
    tasks = [(family, method, instance) for method in methods for family, instance in families(args.episodes, args.seed, sets)]
    began = time.perf_counter()
    results: dict[tuple[str, str], list] = {}  # (family, method) -> (solved, steps, sum of costs) per instance, in order
    with ProcessPoolExecutor(args.workers, initializer=_init, initargs=(args.model,)) as pool:
        for done, (family, method, solved, steps, soc) in enumerate(pool.map(_run, tasks, chunksize=1), start=1):
            results.setdefault((family, method), []).append((solved, steps, soc))
            print(f"\r{done}/{len(tasks)} episodes", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    rows = []
    for (family, method), runs in results.items():
        solved = [steps for ok, steps, _ in runs if ok]
        row = {"family": family, "method": method, "episodes": len(runs), "SR": round(100 * len(solved) / len(runs), 1),
               "EL_solved": round(float(np.mean(solved)), 2) if solved else None}
        if "expert" in methods and method != "expert":
            row["SoC_vs_expert"] = soc_against(runs, results[(family, "expert")])
        rows.append(row)
    report = {"benchmark": "quality_families", "seed": args.seed, "sets": list(sets), "model": args.model or "bundled", "max_steps": MAX_STEPS,
              "wall_s": round(time.perf_counter() - began, 1), "rows": rows}
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        for row in rows:
            versus = f"  SoC/expert {row['SoC_vs_expert']}" if "SoC_vs_expert" in row else ""
            print(f"{row['family']:<28} {row['method']:<14} SR {row['SR']:5.1f}%  EL {row['EL_solved']}{versus}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
