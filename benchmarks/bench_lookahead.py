"""The real-time LaCAM core (``scrimp_runtime/planning/lookahead.py``) against plain PIBT, on corridor
families and open maps (JSON on stdout).

Both order candidates by distance alone (no model): plain PIBT is ``pibt.run_pibt`` without rotations
(the ``scrimp-eval`` reference), the search is ``RealTimeLaCAM`` with and without the swap operation,
``--node-budget`` configurations (and ``--ms-budget`` ms) a step. Every joint move the search returns is
checked (no vertex or swap conflict, no obstacle, no rotation). Per set: success rate within
``--max-steps`` (256), mean episode length of the solved, and the search's step time (median, p99).

    python benchmarks/bench_lookahead.py --json --episodes 10
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from scrimp_runtime import GridMap
from scrimp_runtime.planning.lookahead import RealTimeLaCAM
from scrimp_runtime.planning.pibt import _actions_into, priority_fractions, run_pibt
from scrimp_runtime.world.distance import DistanceCache
from scrimp_runtime.world.families import family_map
from scrimp_runtime.world.rules import check_joint_move, rotation_cycles
from scrimp_runtime.world.scenario import random_instance, random_instance_on

SETS = {  # name -> (agents, a function of the episode giving the instance)
    "maze 19x19, 12 agents": (12, lambda e: random_instance_on(family_map("maze", 19, 1000 + e), 12, 2000 + e)),
    "maze 19x19, 24 agents": (24, lambda e: random_instance_on(family_map("maze", 19, 1000 + e), 24, 2000 + e)),
    "maze 32x32, 32 agents": (32, lambda e: random_instance_on(family_map("maze", 32, 1000 + e), 32, 2000 + e)),
    "maze 32x32, 64 agents": (64, lambda e: random_instance_on(family_map("maze", 32, 1000 + e), 64, 2000 + e)),
    "warehouse, 96 agents": (96, lambda e: random_instance_on(GridMap.builtin("warehouse"), 96, 3000 + e)),
    "random 40x40 30%, 128 agents": (128, lambda e: random_instance(seed=4000 + e, num_agents=128, size=40, density=0.3)),
}


def search_run(instance, seed: int, max_steps: int, node_budget: int, ms_budget: float, swap: bool) -> tuple[int | None, list[float]]:
    distances = DistanceCache(instance.grid)
    graph = distances.graph
    search = RealTimeLaCAM(distances, instance.goals, seed=seed, node_budget=node_budget, ms_budget=ms_budget, swap=swap)
    position = graph.index[instance.starts[:, 0], instance.starts[:, 1]]
    goal = graph.index[instance.goals[:, 0], instance.goals[:, 1]]
    priorities = priority_fractions(seed, np.arange(instance.num_agents))
    times = []
    for t in range(max_steps):
        if (position == goal).all():
            return t, times
        began = time.perf_counter()
        following = search.step(position, priorities, step=t)
        times.append(time.perf_counter() - began)
        cells, after = graph.cells[position], graph.cells[following]
        actions = _actions_into(after, cells)
        report = check_joint_move(instance.grid, cells, actions)
        if not report.conflict_free or report.hit_obstacle.any() or rotation_cycles(instance.grid, cells, actions).any():
            raise AssertionError(f"step {t}: the search returned a joint move robots cannot drive")
        position = following
    return None, times


def summary(lengths: list[int | None]) -> dict:
    solved = [v for v in lengths if v is not None]
    return {"SR": round(len(solved) / len(lengths), 3), "EL_solved": round(float(np.mean(solved)), 1) if solved else None}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--max-steps", type=int, default=256)
    parser.add_argument("--node-budget", type=int, default=64)
    parser.add_argument("--ms-budget", type=float, default=50.0)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    out = {"episodes": args.episodes, "max_steps": args.max_steps, "node_budget": args.node_budget, "ms_budget": args.ms_budget, "sets": {}}
    for name, (_, make) in SETS.items():
        rows = {"pibt": [], "lacam": [], "lacam, no swap": []}
        step_ms = []
        for episode in range(args.episodes):
            instance = make(episode)
            ids, solved = run_pibt(DistanceCache(instance.grid), instance.starts, instance.goals, args.max_steps, seed=0, rotations=False)
            rows["pibt"].append(len(ids) - 1 if solved else None)
            for label, swap in (("lacam", True), ("lacam, no swap", False)):
                taken, times = search_run(instance, 0, args.max_steps, args.node_budget, args.ms_budget, swap)
                rows[label].append(taken)
                if swap:
                    step_ms += times
        out["sets"][name] = {**{label: summary(v) for label, v in rows.items()},
                             "lacam_step_ms": {"median": round(1000 * float(np.median(step_ms)), 3), "p99": round(1000 * float(np.percentile(step_ms, 99)), 3)}}
    print(json.dumps(out, indent=2) if args.json else out)


if __name__ == "__main__":
    main()
