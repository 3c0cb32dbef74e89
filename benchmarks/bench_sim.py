"""Real-time factor of the 16-vehicle warehouse run, headless, with the planner and without it.

For each seed the warehouse validation runs with the bundled model in process (``with_planner``);
its answers are recorded and the run is repeated replaying them (``without_planner``: the same motion,
physics, controller, entry rule and contact bookkeeping, no inference). The reference measured in the
same run is bare pymunk: the same space (shelves, walls, 16 discs) stepped for the same simulated
time with no controller (``pymunk_only``), so the ratios say what our Python layer and the planner
cost on top of the physics engine.

    python benchmarks/bench_sim.py --json
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from fleet_sim import FleetSim, InProcessPlanner, PhysicsWorld, RecordingPlanner, ReplayPlanner, SimConfig
from scrimp_runtime import GridMap
from scrimp_runtime.world.scenario import random_instance_on


def pymunk_only(grid: GridMap, starts: np.ndarray, config: SimConfig, simulated: float) -> float:
    """Real-time factor of stepping the same space with no controller or bookkeeping."""
    world = PhysicsWorld(grid, starts, config)
    steps = int(simulated / config.dt)
    began = time.perf_counter()
    for _ in range(steps):
        world.space.step(config.dt)
    return steps * config.dt / (time.perf_counter() - began)


def run_seed(grid: GridMap, seed: int, vehicles: int) -> dict:
    instance = random_instance_on(grid, vehicles, seed)
    config = SimConfig()
    recording = RecordingPlanner(InProcessPlanner(grid, seed=seed))
    with_planner = FleetSim(grid, instance.starts, instance.goals, recording, config, seed).run()
    without = FleetSim(grid, instance.starts, instance.goals, ReplayPlanner(recording.answers), config, seed).run()
    bare = pymunk_only(grid, instance.starts, config, with_planner.simulated_s)
    return {
        "seed": seed,
        "simulated_s": with_planner.simulated_s,
        "planner_steps": with_planner.planner_steps,
        "validation_passed": with_planner.validation_passed,
        "same_motion": without.simulated_s == with_planner.simulated_s and without.planner_steps == with_planner.planner_steps,
        "rtf_with_planner": with_planner.real_time_factor,
        "rtf_without_planner": without.real_time_factor,
        "rtf_pymunk_only": round(bare, 1),
        "planner_mean_step_ms": with_planner.planner_mean_step_ms,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 4, 5], help="warehouse seeds (default 1 4 5)")
    parser.add_argument("--vehicles", type=int, default=16)
    parser.add_argument("--json", action="store_true", help="print JSON only")
    args = parser.parse_args(argv)
    grid = GridMap.builtin("warehouse")
    runs = [run_seed(grid, seed, args.vehicles) for seed in args.seeds]
    median = {key: float(np.median([r[key] for r in runs])) for key in ("rtf_with_planner", "rtf_without_planner", "rtf_pymunk_only")}
    result = {
        "benchmark": "fleet_sim warehouse, headless",
        "vehicles": args.vehicles,
        "runs": runs,
        "median": median,
        "ratio_with_to_without_planner": round(median["rtf_with_planner"] / median["rtf_without_planner"], 3),
        "ratio_without_planner_to_pymunk_only": round(median["rtf_without_planner"] / median["rtf_pymunk_only"], 3),
        "target_rtf_with_planner": 50.0,
    }
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        for run in runs:
            print(run)
        print({k: v for k, v in result.items() if k != "runs"})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
