"""World steps per second, observations included, against POGEMA measured in the same run.

Cases (random actions, FOV 3, 30% obstacles):
- 16 agents on 20x20: the training environment's full step (rules, stop rule, rewards with the
  blocking A*, episodic buffer, observations) for one world (``ScrimpEnv``) and for 16 worlds stepped
  as one batch (``VectorScrimpEnv``, counted in world-steps), and POGEMA's step with its 3x3 view;
- 128 agents on 40x40 and 1024 agents on 256x256: one world, the full step with and without the
  blocking term, and the execution path alone (``World.step`` + observations, what a planner runs).
The distance fields of the 1024 goals are computed before timing and reported separately.

    python benchmarks/bench_world.py --json [--reference-python .venv-pogema/bin/python]

POGEMA pins numpy <= 1.26: give an interpreter that has it (``scripts/setup_pogema.sh`` makes one),
or run where ``import pogema`` works. Ours and the reference alternate, ``--repeats`` times each, and
the medians are compared: on a shared machine only the ratio is meaningful.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from scrimp_runtime import DistanceCache, EnvConfig, ScrimpEnv, VectorScrimpEnv, World, build_observations, random_instance
from scrimp_runtime.world.rules import resolve_by_stopping

HERE = Path(__file__).resolve().parent


def rate(step, seconds: float) -> float:
    """Calls of ``step()`` per second over about ``seconds`` of wall time."""
    count, start = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - start) < seconds:
        step()
        count += 1
    return count / elapsed


def env_rate(num_worlds: int, num_agents: int, size: int, density: float, seconds: float, blocking: bool = True, seed: int = 0) -> float:
    """World-steps per second of the training environment under random actions."""
    config = EnvConfig(num_agents=num_agents, size=size, density=density, blocking=blocking)
    rng = np.random.default_rng(seed)
    if num_worlds == 1:
        env = ScrimpEnv(config)
        env.reset(seed=seed)

        def step() -> None:
            _, _, terminated, truncated, _ = env.step(rng.integers(0, 5, num_agents))
            if terminated[0] or truncated[0]:
                env.reset()

        return rate(step, seconds)
    vector = VectorScrimpEnv(num_worlds, config)
    vector.reset(seed=seed)
    return num_worlds * rate(lambda: vector.step(rng.integers(0, 5, num_worlds * num_agents)), seconds)


def single_world_rates(num_agents: int, size: int, seconds: float, seed: int = 0) -> dict:
    instance = random_instance(seed, num_agents, size, 0.3)
    start = time.perf_counter()
    distances = DistanceCache(instance.grid)
    distances.slots(instance.goals)
    fields_seconds = time.perf_counter() - start
    rng = np.random.default_rng(seed)
    result = {"agents": num_agents, "map": f"{size}x{size}", "distance_fields_seconds": round(fields_seconds, 3)}
    for blocking in (True, False):
        env = ScrimpEnv(EnvConfig(num_agents=num_agents, blocking=blocking))
        env.reset(seed=seed, options={"instance": instance})
        env.step(np.zeros(num_agents, dtype=np.int64))  # warm-up: computes this env's distance fields

        def step() -> None:
            _, _, terminated, truncated, _ = env.step(rng.integers(0, 5, num_agents))
            if terminated[0] or truncated[0]:
                env.reset(seed=seed, options={"instance": instance})  # same map: the fields stay cached

        result[f"env_steps_per_second_blocking_{'on' if blocking else 'off'}"] = round(rate(step, seconds), 1)
    world = World.from_instance(instance, distances)

    def execute() -> None:
        build_observations(world.grid, world.distances, world.positions, world.goals, 3)
        executed, _, _ = resolve_by_stopping(world.grid, world.positions, rng.integers(0, 5, num_agents))
        world.step(executed)

    result["execution_steps_per_second"] = round(rate(execute, seconds), 1)
    return result


def pogema_rate(python: str | None, seconds: float) -> float | None:
    command = [python or sys.executable, str(HERE / "pogema_reference.py"), "--seconds", str(seconds)]
    try:
        done = subprocess.run(command, capture_output=True, text=True, timeout=120, check=True)
    except (subprocess.CalledProcessError, FileNotFoundError, subprocess.TimeoutExpired):
        return None
    return float(json.loads(done.stdout)["steps_per_second"])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", action="store_true", help="print only the JSON result")
    parser.add_argument("--seconds", type=float, default=2.0, help="wall time of each measurement")
    parser.add_argument("--repeats", type=int, default=3, help="alternating measurements of ours and the reference")
    parser.add_argument("--reference-python", help="interpreter with pogema installed (default: this one)")
    parser.add_argument("--skip-large", action="store_true", help="leave out the 1024-agent case")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    ours_single, ours_vector, reference = [], [], []
    for _ in range(args.repeats):
        ours_single.append(env_rate(1, 16, 20, 0.3, args.seconds, seed=args.seed))
        ours_vector.append(env_rate(16, 16, 20, 0.3, args.seconds, seed=args.seed))
        reference.append(pogema_rate(args.reference_python, args.seconds))
        if not args.json:
            print(f"  16 agents: one world {ours_single[-1]:.0f}/s, 16 worlds {ours_vector[-1]:.0f}/s, POGEMA {reference[-1]}/s", file=sys.stderr)
    pogema = statistics.median(reference) if None not in reference else None
    single, vector = statistics.median(ours_single), statistics.median(ours_vector)
    small = {
        "agents": 16,
        "map": "20x20",
        "density": 0.3,
        "fov": 3,
        "env_world_steps_per_second_1_world": round(single, 1),
        "env_world_steps_per_second_16_worlds": round(vector, 1),
        "pogema_steps_per_second": round(pogema, 1) if pogema else None,
        "ratio_1_world_vs_pogema": round(single / pogema, 3) if pogema else None,
        "ratio_16_worlds_vs_pogema": round(vector / pogema, 3) if pogema else None,
    }
    cases = [small, single_world_rates(128, 40, args.seconds, args.seed)]
    if not args.skip_large:
        cases.append(single_world_rates(1024, 256, args.seconds, args.seed))
    result = {"benchmark": "bench_world", "numpy": np.__version__, "repeats": args.repeats, "cases": cases}
    if pogema is None:
        result["note"] = "POGEMA reference not measured: run scripts/setup_pogema.sh and pass --reference-python"
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
