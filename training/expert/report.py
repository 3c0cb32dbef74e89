"""How well and how fast the centralized expert plans: success rate, solver and time per case.

    .venv/bin/python -m training.expert.report --json

Cases: 8 agents in worlds of side 10, 20, 30, 40 at obstacle densities 0, 0.15 and 0.3
(``--instances`` seeded instances each), then 64 and 128 agents on 40x40 at the same densities
(``--large-instances`` each). Per case: how many were solved and by which solver (CBS / ECBS, or the
PIBT fallback after the primary solver gave up, or LaCAM after PIBT when ``--lacam-time-limit`` is set), time median / p95 / max, and the mean sum of costs and
makespan of the solved instances, and how each unsolved instance ended: timed out, gave up, or proved
unsolvable (``ExpertResult.outcome``; the JSON lists each one's seed and reason). One progress line per
case goes to stderr.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import Counter

import numpy as np

from scrimp_runtime.console import ArgumentParser
from scrimp_runtime.evaluation import OUTCOMES, outcome_summary
from scrimp_runtime.world.scenario import random_instance

from .config import ExpertConfig
from .planner import plan

DENSITIES = (0.0, 0.15, 0.3)
SMALL_SIDES = (10, 20, 30, 40)
LARGE_TEAMS = (64, 128)


def cases(instances: int, large_instances: int) -> list[tuple[int, int, float, int]]:
    """``(agents, side, density, instances)`` of every case, in the order they run."""
    out = [(8, side, density, instances) for side in SMALL_SIDES for density in DENSITIES]
    out += [(agents, 40, density, large_instances) for agents in LARGE_TEAMS for density in DENSITIES]
    return [case for case in out if case[3] > 0]


def run_case(agents: int, side: int, density: float, count: int, seed: int, config: ExpertConfig) -> dict:
    """Plan ``count`` instances of one case; the statistics of the results."""
    seconds, solvers, solved_by = [], Counter(), Counter()
    costs, makespans, expanded = [], [], []
    outcomes, unsolved = dict.fromkeys(OUTCOMES, 0), []
    for index in range(count):
        instance = random_instance(seed + index, agents, side, density)
        result = plan(instance.grid, instance.starts, instance.goals, config)
        seconds.append(result.seconds)
        solvers[result.solver] += 1
        outcomes[result.outcome] += 1
        if not result.solved:
            unsolved.append({"index": index, "seed": instance.seed, "outcome": result.outcome, "reason": result.fallback_reason})
        if result.expanded is not None:
            expanded.append(result.expanded)
        if result.solved:
            solved_by[result.solver] += 1
            costs.append(result.sum_of_costs)
            makespans.append(result.makespan)
    times = np.array(seconds)
    return {
        "agents": agents,
        "side": side,
        "density": density,
        "instances": count,
        "solved": int(sum(solved_by.values())),
        "success_rate": sum(solved_by.values()) / count,
        "produced_by": dict(solvers),
        "solved_by": dict(solved_by),
        "seconds_median": float(np.median(times)),
        "seconds_p95": float(np.percentile(times, 95)),
        "seconds_max": float(times.max()),
        "mean_sum_of_costs": float(np.mean(costs)) if costs else None,
        "mean_makespan": float(np.mean(makespans)) if makespans else None,
        "mean_expanded": float(np.mean(expanded)) if expanded else None,
        "outcomes": outcomes,
        "unsolved": unsolved,
    }


def describe(row: dict) -> str:
    by = ", ".join(f"{name} {n}" for name, n in sorted(row["solved_by"].items())) or "none"
    soc = "-" if row["mean_sum_of_costs"] is None else f"{row['mean_sum_of_costs']:.1f}"
    span = "-" if row["mean_makespan"] is None else f"{row['mean_makespan']:.1f}"
    failed = {name: n for name, n in row["outcomes"].items() if name != "solved"}
    why = f", {outcome_summary(failed)}" if any(failed.values()) else ""
    return (
        f"{row['agents']:>3} agents {row['side']}x{row['side']} density {row['density']:.2f}: "
        f"{row['solved']}/{row['instances']} solved ({by}){why}; time median {row['seconds_median']:.3f} s, "
        f"p95 {row['seconds_p95']:.3f} s, max {row['seconds_max']:.3f} s; mean SoC {soc}, makespan {span}"
    )


def main(argv: list[str] | None = None) -> int:
    parser = ArgumentParser(prog="python -m training.expert.report", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--seed", type=int, default=0, help="seed of the first instance of each case (then seed+1, ...)")
    parser.add_argument("--instances", type=int, default=10, help="instances per 8-agent case")
    parser.add_argument("--large-instances", type=int, default=5, help="instances per 64- and 128-agent case")
    parser.add_argument("--time-limit", type=float, default=ExpertConfig.time_limit, help="seconds for the primary solver per instance")
    parser.add_argument("--max-steps", type=int, default=ExpertConfig.max_steps, help="horizon of every plan")
    parser.add_argument("--solver", choices=("cbs", "pibt"), default="cbs", help="primary solver")
    parser.add_argument("--suboptimality", type=float, default=1.0, help="w: 1 = optimal CBS, 1 < w <= 2 = ECBS")
    parser.add_argument("--lacam-time-limit", type=float, default=ExpertConfig.lacam_time_limit,
                        help="seconds for LaCAM after a failed PIBT fallback (0 = off)")
    parser.add_argument("--no-fallback", action="store_true", help="do not run PIBT when the primary solver gives up")
    parser.add_argument("--json", action="store_true", help="print the report as JSON on stdout")
    args = parser.parse_args(argv)
    if args.instances < 0 or args.large_instances < 0:
        parser.error("--instances and --large-instances must be >= 0")
    try:
        config = ExpertConfig(
            time_limit=args.time_limit, max_steps=args.max_steps, solver=args.solver,
            suboptimality=args.suboptimality, fallback=not args.no_fallback, seed=args.seed,
            lacam_time_limit=args.lacam_time_limit,
        )
    except ValueError as error:
        parser.error(str(error))

    todo = cases(args.instances, args.large_instances)
    began = time.perf_counter()
    rows = []
    for number, (agents, side, density, count) in enumerate(todo, start=1):
        row = run_case(agents, side, density, count, args.seed, config)
        rows.append(row)
        print(f"[{number}/{len(todo)}] {describe(row)}", file=sys.stderr, flush=True)
    total = time.perf_counter() - began
    outcomes = {name: sum(row["outcomes"][name] for row in rows) for name in OUTCOMES}
    report = {
        "config": {
            "time_limit": config.time_limit, "max_steps": config.max_steps, "solver": config.solver,
            "suboptimality": config.suboptimality, "fallback": config.fallback, "seed": config.seed,
            "lacam_time_limit": config.lacam_time_limit,
            "instances": args.instances, "large_instances": args.large_instances,
        },
        "cases": rows,
        "total_instances": sum(row["instances"] for row in rows),
        "total_solved": sum(row["solved"] for row in rows),
        "total_outcomes": outcomes,
        "total_seconds": total,
    }
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        for row in rows:
            print(describe(row))
        print(f"{report['total_solved']}/{report['total_instances']} solved in {total:.1f} s (expert: {outcome_summary(outcomes)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
