"""How far the paper's value-based tie-breaking can go with any value: the heads against oracles.

    python benchmarks/value_ceiling.py --json [--episodes 100] [--model DIR]

The value mode (``tie_break="value"``, ``planning/tie_breaking.py``) settles each conflict by the team
value of its hypotheses: for each, the values of the agents it affects after that joint move, summed.
This benchmark runs the paper's value-mode sets (8/10x10/30%, 32/30x30/30%, 64/40x40/15% and
64/40x40/30%; ``scrimp-eval``'s instances, seed 0) four ways on the same instances:

- ``random``: ``tie_break="random"``, the reference the value must beat (no value used);
- ``value``: the model's value heads, as deployed;
- ``oracle, discounted``: the heads replaced by the value an agent alone would have after the move,
  ``-0.3 (1 - 0.95**d) / (1 - 0.95)`` for its BFS distance ``d`` to its goal (the training's move reward
  and discount: what perfect heads would say if nobody were in the way);
- ``oracle, distance``: the heads replaced by ``-d`` (no discount: one step nearer counts the same far
  from the goal as near it).

Both oracles replace ``tie_breaking._evaluate`` (the one place that turns hypotheses into values) for
this process only. Prints per method the success rate (SR, %) per set and their sum, and each sum
against random's (the issue's target: the value at least 10 points above random, summed).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

import scrimp_runtime.planning.tie_breaking as tie_breaking
from scrimp_runtime.evaluation import evaluate_cases, parse_case
from scrimp_runtime.world.rules import move_targets

CASES = ("8/10/0.3", "32/30/0.3", "64/40/0.15", "64/40/0.3")
MOVE_REWARD, GAMMA = -0.3, 0.95  # training/config.py's discount and world/rewards.py's move reward


def oracle(transform):
    """A stand-in for ``tie_breaking._evaluate``: ``transform(d)`` of each affected agent's BFS distance to
    its goal after each hypothesis's joint move (no network)."""

    def evaluate(state, requests, value_fn, naive, num_agents, valued):
        out = []
        for joint, affected in requests:
            joint = np.asarray(joint)
            targets, _ = move_targets(state.grid, np.tile(state.positions, (len(joint), 1)), joint.ravel())
            targets = targets.reshape(len(joint), -1, 2)[:, affected].reshape(-1, 2)
            goals = np.tile(state.goals[affected], (len(joint), 1))
            d = state.distances.distances(goals, targets).astype(np.float64).reshape(len(joint), len(affected))
            out.append(transform(d))
        return out, 1, 0

    return evaluate


ORACLES = {
    "oracle, discounted": lambda d: MOVE_REWARD * (1.0 - GAMMA**d) / (1.0 - GAMMA),
    "oracle, distance": lambda d: -d,
}


def run(episodes: int, model, seed: int = 0, case_texts: tuple[str, ...] = CASES) -> dict:
    cases = [(case, case.instances(episodes, seed)) for case in map(parse_case, case_texts)]
    rows, original = {}, tie_breaking._evaluate
    plan = [("random", "random", None), ("value", "value", None)] + [(name, "value", fn) for name, fn in ORACLES.items()]
    for name, mode, fn in plan:
        began = time.perf_counter()
        tie_breaking._evaluate = original if fn is None else oracle(fn)
        try:
            table = evaluate_cases(cases, model, tie_break=mode, progress=False)
        finally:
            tie_breaking._evaluate = original
        sr = {row["case"]: round(float(row["SR"]), 1) for row in table}
        rows[name] = {"SR": sr, "sum": round(sum(sr.values()), 1), "wall_s": round(time.perf_counter() - began, 1)}
    reference = rows["random"]["sum"]
    for row in rows.values():
        row["vs_random"] = round(row["sum"] - reference, 1)
    return {"benchmark": "value_ceiling", "episodes": episodes, "seed": seed, "cases": list(case_texts), "methods": rows}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=100, help="instances per set (default 100, the paper's)")
    parser.add_argument("--seed", type=int, default=0, help="instance seed (scrimp-eval's --seed)")
    parser.add_argument("--model", default=None, help="model package (default: the bundled one)")
    parser.add_argument("--json", action="store_true", help="print JSON only")
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error("--episodes must be >= 1")
    result = run(args.episodes, args.model, args.seed)
    if args.json:
        print(json.dumps(result, indent=1))
    else:
        for name, row in result["methods"].items():
            print(f"{name:20s} " + " ".join(f"{v:5.1f}" for v in row["SR"].values()) + f"  sum {row['sum']:6.1f} ({row['vs_random']:+.1f} vs random)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
