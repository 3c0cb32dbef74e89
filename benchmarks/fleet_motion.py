"""How the fleet moves: the barrier against decide-ahead, dependency-ordered execution (``--execution adg``).

On the warehouse seeds (16 vehicles, the bundled model in process), clean and disturbed (speed spread
0.3, actuator noise 0.2, two vehicles stopping 10 s at random in the first minute), for the barrier
(the reference, measured in the same run) and for ``adg`` with each ``--window`` (discs, and
differential-drive vehicles with ``--diff-windows``): makespan in
simulated seconds, its ratio to the barrier's on the same seed, the time a vehicle stands still, the
least separation, contacts and the real-time factor. Then the lifelong runs on seed 0 (600 s): tasks
done clean, with vehicle 3 stopped dead for 300 s from 20 s, and with random pauses (each vehicle 0.01
times a second for 10 s) and vehicle 5 at half speed.

    python benchmarks/fleet_motion.py --json [--seeds 20] [--windows 2 3 4]
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from fleet_sim import Disturbances, FleetSim, InProcessPlanner, SimConfig, Stop, VehicleConfig
from scrimp_runtime import GridMap
from scrimp_runtime.world.scenario import random_instance_on

KEYS = ("validation_passed", "makespan_s", "time_stopped_per_vehicle_s", "min_separation_m", "max_tracking_error_m",
        "contacts_vehicle_vehicle", "contacts_vehicle_wall", "real_time_factor", "planner_faults")


def run(grid: GridMap, seed: int, variant: tuple[str, int, str], disturbances: Disturbances, lifelong: bool = False, time_limit: float = 1200.0) -> dict:
    execution, window, model = variant
    instance = random_instance_on(grid, 16, seed)
    config = SimConfig(execution=execution, window=window, disturbances=disturbances, lifelong=lifelong, time_limit=time_limit,
                       vehicle=VehicleConfig(model=model))
    report = FleetSim(grid, instance.starts, instance.goals, InProcessPlanner(grid, seed=seed), config, seed).run()
    out = {key: getattr(report, key) for key in KEYS}
    if lifelong:
        out |= {"goals_reached": report.goals_reached, "tasks_per_hour": round(report.tasks_per_hour, 1)}
    return out


def summary(rows: list[dict], barrier: list[dict]) -> dict:
    spans = [r["makespan_s"] for r in rows if r["makespan_s"] is not None]
    ratios = [b["makespan_s"] / r["makespan_s"] for r, b in zip(rows, barrier) if r["makespan_s"] and b["makespan_s"]]
    return {"runs": len(rows), "passed": sum(r["validation_passed"] for r in rows), "contacts": sum(r["contacts_vehicle_vehicle"] + r["contacts_vehicle_wall"] for r in rows),
            "mean_makespan_s": round(float(np.mean(spans)), 2) if spans else None,
            "barrier_over_this_makespan": round(float(np.mean(ratios)), 3) if ratios else None,
            "mean_time_stopped_per_vehicle_s": round(float(np.mean([r["time_stopped_per_vehicle_s"] for r in rows])), 2),
            "min_separation_m": round(min(r["min_separation_m"] for r in rows), 4), "max_tracking_error_m": max(r["max_tracking_error_m"] for r in rows),
            "min_real_time_factor": min(r["real_time_factor"] for r in rows), "mean_real_time_factor": round(float(np.mean([r["real_time_factor"] for r in rows])), 1)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, default=20, help="warehouse seeds 0 .. N-1 (default 20)")
    parser.add_argument("--windows", type=int, nargs="+", default=[2, 3, 4], help="adg windows to measure (default 2 3 4)")
    parser.add_argument("--diff-windows", type=int, nargs="*", default=[2, 3, 4], help="adg windows to measure with the differential-drive model (default 2 3 4)")
    parser.add_argument("--no-lifelong", action="store_true", help="leave out the lifelong runs")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    grid = GridMap.builtin("warehouse")
    began = time.perf_counter()
    conditions = {"clean": lambda seed: Disturbances(),
                  "disturbed": lambda seed: Disturbances(speed_spread=0.3, actuator_noise=0.2, stops=Disturbances.random_stops(2, 16, seed))}
    variants = {"barrier": ("barrier", 1, "disc")} | {f"adg-{w}": ("adg", w, "disc") for w in args.windows}
    variants |= {f"adg-{w} diff": ("adg", w, "diff") for w in args.diff_windows}
    report = {"benchmark": "fleet_motion", "map": "warehouse", "vehicles": 16, "seeds": args.seeds, "one_shot": {}, "lifelong": {}}
    for condition, make in conditions.items():
        rows = {name: [] for name in variants}
        for seed in range(args.seeds):
            for name, variant in variants.items():
                rows[name].append(run(grid, seed, variant, make(seed)))
            print(f"\r{condition}: {seed + 1}/{args.seeds} seeds", end="", file=sys.stderr, flush=True)
        print(file=sys.stderr)
        report["one_shot"][condition] = {name: summary(r, rows["barrier"]) for name, r in rows.items()}
    if not args.no_lifelong:
        lifelong = {"clean": Disturbances(), "vehicle 3 stopped 300 s": Disturbances(stops=(Stop(3, 20.0, 300.0),)),
                    "pauses and a slow vehicle": Disturbances(stops=Disturbances.random_pauses(0.01, 10.0, 16, 0, 600.0), slow=((5, 0.5),))}
        for condition, disturbances in lifelong.items():
            report["lifelong"][condition] = {name: run(grid, 0, variant, disturbances, lifelong=True, time_limit=600.0) for name, variant in variants.items()}
            print(f"lifelong {condition} done", file=sys.stderr, flush=True)
    report["wall_s"] = round(time.perf_counter() - began, 1)
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        for condition, table in report["one_shot"].items():
            for name, row in table.items():
                print(f"{condition:<10} {name:<12} makespan {row['mean_makespan_s']} s (barrier/this {row['barrier_over_this_makespan']}), "
                      f"stopped {row['mean_time_stopped_per_vehicle_s']} s, min sep {row['min_separation_m']} m, contacts {row['contacts']}, "
                      f"RTF min {row['min_real_time_factor']}")
        for condition, table in report["lifelong"].items():
            for name, row in table.items():
                print(f"lifelong {condition:<26} {name:<12} goals {row['goals_reached']} ({row['tasks_per_hour']} per hour), contacts "
                      f"{row['contacts_vehicle_vehicle'] + row['contacts_vehicle_wall']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
