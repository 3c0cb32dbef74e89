"""POGEMA's random-action step rate, the reference of bench_world.py (run in an interpreter with pogema).

POGEMA pins numpy <= 1.26, so it lives in its own virtual environment (scripts/setup_pogema.sh);
bench_world.py runs this script there, interleaved with its own measurements. Prints one JSON object.
"""

import argparse
import json
import time

import numpy as np
from pogema import GridConfig, pogema_v0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--agents", type=int, default=16)
    parser.add_argument("--size", type=int, default=20)
    parser.add_argument("--density", type=float, default=0.3)
    parser.add_argument("--obs-radius", type=int, default=1, help="1 = a 3x3 view")
    parser.add_argument("--seconds", type=float, default=2.0)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    config = GridConfig(
        num_agents=args.agents, size=args.size, density=args.density, obs_radius=args.obs_radius, max_episode_steps=256, seed=args.seed
    )
    env = pogema_v0(config)
    env.reset()
    rng = np.random.default_rng(args.seed)
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < args.seconds:
        _, _, terminated, truncated, _ = env.step(rng.integers(0, 5, args.agents).tolist())
        steps += 1
        if all(terminated) or all(truncated):
            env.reset()
    elapsed = time.perf_counter() - start
    print(json.dumps({"steps_per_second": steps / elapsed, "steps": steps, "seconds": elapsed}))


if __name__ == "__main__":
    main()
