"""How far the paper's value-based tie-breaking can go with any value: the heads against oracles.

    python benchmarks/value_ceiling.py --json [--episodes 100] [--model DIR] [--discounts 0.95,0.99] [--head-scales 3.33]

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

``--discounts 0.95,0.99`` gives a discounted oracle row for each discount (the move reward kept: one
step of progress is worth ``0.3 * gamma**d``), and ``--head-scales 3.33`` a row of the heads' values
multiplied by each factor before the softmax (a softmax temperature of ``1 / factor``; ``-d`` is the
discounted oracle's undiscounted limit ``-0.3 d`` at the factor ``1 / 0.3``).

Both oracles replace ``tie_breaking._evaluate`` (the one place that turns hypotheses into values) for
this process only. Prints per method the success rate (SR, %) per set and their sum, and each sum
against random's (the issue's target: the value at least 10 points above random, summed).

``--planner-seeds 0,1,2,3`` runs every method once per planner seed (the planner's draws of actions and
winners; the instances stay those of ``--seed``) and reports their means, with each seed's sum in
``sums``: on these sets random winners alone summed 279, 279, 303 and 296 with the seeds 0-3, a spread
larger than the target's 10 points, so one seed cannot tell a value 10 points above random.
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


def discounted(gamma: float):
    """The value an agent alone has ``d`` cells from its goal: the move reward each step, discounted by ``gamma``."""
    return lambda d: MOVE_REWARD * (1.0 - gamma**d) / (1.0 - gamma)


ORACLES = {
    "oracle, discounted": discounted(GAMMA),
    "oracle, distance": lambda d: -d,
}


def scaled_heads(original, factor: float):
    """A stand-in for ``tie_breaking._evaluate``: the heads' values of each hypothesis times ``factor``.

    The values at t the caller subtracts are not scaled, but they are the same for every hypothesis of a
    conflict (its affected agents' values at t) and cancel in its softmax, which so sees ``factor * diff``."""

    def evaluate(state, requests, value_fn, naive, num_agents, valued):
        values, calls, used = original(state, requests, value_fn, naive, num_agents, valued)
        return [factor * np.asarray(v, dtype=np.float64) for v in values], calls, used

    return evaluate


def run(episodes: int, model, seed: int = 0, case_texts: tuple[str, ...] = CASES, discounts: tuple[float, ...] = (GAMMA,),
        head_scales: tuple[float, ...] = (), planner_seeds: tuple[int, ...] = (0,)) -> dict:
    """Every method on the same instances, once per planner seed (its draws: the actions and the winners);
    a row's SR per set and its ``sum`` are means over the planner seeds, ``sums`` the sum of each."""
    cases = [(case, case.instances(episodes, seed)) for case in map(parse_case, case_texts)]
    rows, original = {}, tie_breaking._evaluate
    plan = [("random", "random", None), ("value", "value", None)]
    plan += [(f"value x {factor:g}", "value", scaled_heads(original, factor)) for factor in head_scales]
    plan += [("oracle, discounted" if gamma == GAMMA else f"oracle, discounted {gamma:g}", "value", oracle(discounted(gamma))) for gamma in discounts]
    plan += [("oracle, distance", "value", oracle(ORACLES["oracle, distance"]))]
    for name, mode, evaluate in plan:
        began = time.perf_counter()
        tie_breaking._evaluate = original if evaluate is None else evaluate
        try:
            tables = [evaluate_cases(cases, model, tie_break=mode, seed=planner_seed, progress=False) for planner_seed in planner_seeds]
        finally:
            tie_breaking._evaluate = original
        sums = [round(sum(float(row["SR"]) for row in table), 1) for table in tables]
        sr = {row["case"]: round(float(np.mean([float(table[k]["SR"]) for table in tables])), 2) for k, row in enumerate(tables[0])}
        rows[name] = {"SR": sr, "sum": round(float(np.mean(sums)), 2), "sums": sums, "wall_s": round(time.perf_counter() - began, 1)}
    reference = rows["random"]["sum"]
    for row in rows.values():
        row["vs_random"] = round(row["sum"] - reference, 2)
    return {"benchmark": "value_ceiling", "episodes": episodes, "seed": seed, "cases": list(case_texts),
            "discounts": list(discounts), "head_scales": list(head_scales), "planner_seeds": list(planner_seeds), "methods": rows}


def _numbers(parser, flag: str, text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(part) for part in text.split(",") if part.strip())
    except ValueError:
        parser.error(f"{flag} must be comma-separated numbers, got {text!r}")
    if any(not np.isfinite(v) for v in values):
        parser.error(f"{flag} must be finite numbers, got {text!r}")
    return values


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=100, help="instances per set (default 100, the paper's)")
    parser.add_argument("--seed", type=int, default=0, help="instance seed (scrimp-eval's --seed)")
    parser.add_argument("--model", default=None, help="model package (default: the bundled one)")
    parser.add_argument("--discounts", default=str(GAMMA), help=f"discounted oracles, comma-separated, each in (0, 1) (default {GAMMA}, the training's)")
    parser.add_argument("--head-scales", default="", help="rows of the heads' values times each factor, comma-separated, each > 0 (default: none)")
    parser.add_argument("--planner-seeds", default="0", help="planner seeds (the draws), comma-separated: every method runs once per seed "
                        "and its row is their mean (default 0)")
    parser.add_argument("--json", action="store_true", help="print JSON only")
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error("--episodes must be >= 1")
    discounts, head_scales = _numbers(parser, "--discounts", args.discounts), _numbers(parser, "--head-scales", args.head_scales)
    if not discounts or any(not 0.0 < g < 1.0 for g in discounts):
        parser.error(f"--discounts must be numbers in (0, 1), got {args.discounts!r}")
    if any(not k > 0.0 for k in head_scales):
        parser.error(f"--head-scales must be numbers > 0, got {args.head_scales!r}")
    planner_seeds = _numbers(parser, "--planner-seeds", args.planner_seeds)
    if not planner_seeds or any(v != int(v) or v < 0 for v in planner_seeds):
        parser.error(f"--planner-seeds must be integers >= 0, got {args.planner_seeds!r}")
    result = run(args.episodes, args.model, args.seed, discounts=discounts, head_scales=head_scales, planner_seeds=tuple(int(v) for v in planner_seeds))
    if args.json:
        print(json.dumps(result, indent=1))
    else:
        for name, row in result["methods"].items():
            print(f"{name:24s} " + " ".join(f"{v:6.2f}" for v in row["SR"].values()) + f"  sum {row['sum']:7.2f} ({row['vs_random']:+.2f} vs random)"
                  + (f"  sums {row['sums']}" if len(row["sums"]) > 1 else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
