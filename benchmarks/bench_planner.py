"""Latency of ``Planner.step`` (one onnxruntime thread) for growing teams, and what tie-breaking costs.

For each model (compact and paper-size, exported with random weights unless ``--model`` paths are
given) and each team size N, a seeded instance dense enough to cause conflicts (about one agent per
seven free cells, 15% obstacles) is stepped ``--steps`` times, the agents moving as decided. Reported
per case: median and p95 step latency, the share of the step spent in tie-breaking (including its
value passes), the conflicts settled, and the same run with the naive tie-breaking (the whole team
re-valued per hypothesis) as the reference, for N up to ``--naive-max``. The same instance is then run
with the PIBT collision shield (``tie_break="pibt"``): its median step, the share spent in the shield,
and its ratio to the value mode's step (the reference measured in the same run).

    python benchmarks/bench_planner.py --json
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
import time
from pathlib import Path

import numpy as np

import scrimp_runtime.planning.planner as planner_module
from scrimp_runtime import Planner, load_model, random_instance

SIZES = (8, 16, 64, 128, 256, 1024)


def instance_for(n: int, seed: int):
    side = max(8, math.ceil(math.sqrt(7 * n / 0.85)))
    return random_instance(seed, n, side, 0.15)


def run_case(model, n: int, steps: int, seed: int, naive: bool, tie_break: str = "value") -> dict:
    instance = instance_for(n, seed)
    planner = Planner(instance.grid, model, seed=seed, naive_tie_break=naive, tie_break=tie_break)
    spent = {"tie": 0.0}
    owner, name = (planner_module, "resolve_conflicts") if tie_break != "pibt" else (planner_module.Planner, "_shield")
    original = getattr(owner, name)

    def timed(*args, **kwargs):
        start = time.perf_counter()
        try:
            return original(*args, **kwargs)
        finally:
            spent["tie"] += time.perf_counter() - start

    setattr(owner, name, timed)
    cells = instance.starts.copy()
    latencies, conflicts = [], 0
    try:
        planner.step({k: (tuple(cells[k]), tuple(instance.goals[k])) for k in range(n)})  # warm-up: fields, sessions
        spent["tie"] = 0.0
        for _ in range(steps):
            request = {k: (tuple(cells[k]), tuple(instance.goals[k])) for k in range(n)}
            start = time.perf_counter()
            decisions = planner.step(request)
            latencies.append(time.perf_counter() - start)
            cells = np.array([decisions[k].next_cell for k in range(n)])
            conflicts += sum(d.conflict != "none" for d in decisions.values())
    finally:
        setattr(owner, name, original)
    latencies = np.array(latencies) * 1000
    return {
        "median_ms": round(float(np.median(latencies)), 3),
        "p95_ms": round(float(np.percentile(latencies, 95)), 3),
        "tie_breaking_share": round(float(spent["tie"] / (latencies.sum() / 1000)), 3),
        "agents_in_conflicts_per_step": round(conflicts / steps, 2),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--model", action="append", help="model package folder (repeatable); default: random compact and paper models")
    parser.add_argument("--sizes", default=",".join(map(str, SIZES)))
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--naive-max", type=int, default=128, help="largest N also measured with the naive tie-breaking")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    sizes = [int(s) for s in args.sizes.split(",")]
    with tempfile.TemporaryDirectory() as folder:
        paths = args.model
        if not paths:
            import torch

            from exporter.export import export_package
            from training.network import SCRIMPNet, network_config

            paths = []
            for preset in ("compact", "paper"):
                torch.manual_seed(args.seed)
                path = Path(folder) / preset
                export_package(SCRIMPNet(network_config(preset)), path, {"note": "random weights for bench_planner"})
                paths.append(str(path))
        results = []
        for path in paths:
            model = load_model(path, threads=1)
            name = Path(path).name
            for n in sizes:
                case = {"model": name, "agents": n} | run_case(model, n, args.steps, args.seed, naive=False)
                if n <= args.naive_max:
                    naive = run_case(model, n, args.steps, args.seed, naive=True)  # the same steps, the same conflicts
                    case["naive_median_ms"] = naive["median_ms"]
                    case["batched_speedup_vs_naive"] = round(naive["median_ms"] / case["median_ms"], 2)
                shield = run_case(model, n, args.steps, args.seed, naive=False, tie_break="pibt")
                case["shield_median_ms"] = shield["median_ms"]
                case["shield_share"] = shield["tie_breaking_share"]
                case["shield_agents_settled_per_step"] = shield["agents_in_conflicts_per_step"]
                case["shield_vs_value"] = round(shield["median_ms"] / case["median_ms"], 3)
                results.append(case)
                if not args.json:
                    print(case, flush=True)
    print(json.dumps({"benchmark": "bench_planner", "onnxruntime_threads": 1, "steps": args.steps, "cases": results}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
