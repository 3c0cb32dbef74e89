"""Latency of ``Planner.step`` (one onnxruntime thread) for growing teams, and what tie-breaking costs.

For each model (compact and paper-size, exported with random weights unless ``--model`` paths are
given) and each team size N, a seeded instance dense enough to cause conflicts (about one agent per
seven free cells, 15% obstacles) is stepped ``--steps`` times, the agents moving as decided. Reported
per case: median and p95 step latency, the share of the step spent in tie-breaking (including its
value passes), the conflicts settled, and the same run with the naive tie-breaking (the whole team
re-valued per hypothesis) as the reference, for N up to ``--naive-max``. The same instance is then run
with the PIBT collision shield (``tie_break="pibt"``): its median step, the share spent in the shield,
and its ratio to the value mode's step (the reference measured in the same run).

With ``--guided`` the policy's proposals are replaced by a goal-directed rule (keyed, so alike in
every mode and thread count: 90% of the time a move one BFS step closer to the goal, else a uniform
action), which makes conflicts as frequent as with a trained policy on random weights; the rule's own
time is taken off each step's (it is the benchmark's, not the planner's). ``--threads
1,2`` runs every case once per thread count (the planner's ``threads``: onnxruntime's and the distance
searches'). Each case also reports ``forward_ms``: one batched forward pass of the team (encoder, comm,
heads) alone, the floor a step sits on, timed after each step (so that the machine's load weighs on
both alike; the median over the steps), and ``step_vs_forward``.

    python benchmarks/bench_planner.py --json
    python benchmarks/bench_planner.py --json --guided --threads 1,2 --sizes 16,64,128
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
from scrimp_runtime.world.keyed_random import keyed_uniforms
from scrimp_runtime.world.rules import ACTION_DELTAS

SIZES = (8, 16, 64, 128, 256, 1024)


def instance_for(n: int, seed: int, side: int | None = None, density: float = 0.15):
    """The instance of a case: by default about one agent per seven free cells at 15% obstacles."""
    side = side or max(8, math.ceil(math.sqrt(7 * n / 0.85)))
    return random_instance(seed, n, side, density)


GUIDED_STREAM = 0x6D1D  # the guided rule's keyed draws


def guided_actions(planner: Planner, ids: np.ndarray, cells: np.ndarray, goals: np.ndarray, step: int) -> np.ndarray:
    """90%: a uniformly chosen move one BFS step closer to the goal (stay on it); 10%: a uniform action."""
    u = keyed_uniforms(2, planner.seed, GUIDED_STREAM, ids, step)
    slots = planner.distances.slots(goals)
    around = cells[:, None, :] + ACTION_DELTAS[None]  # (N, 5, 2)
    distance = planner.distances.at(slots[:, None], around[..., 0], around[..., 1]).astype(np.int64)
    closer = distance < distance[:, :1]
    count = closer.sum(axis=1)
    pick = np.minimum((u[:, 1] * np.maximum(count, 1)).astype(np.int64), np.maximum(count - 1, 0))
    toward = np.argmax(np.cumsum(closer, axis=1) > pick[:, None], axis=1) * (count > 0)
    return np.where(u[:, 0] < 0.9, toward, np.minimum((u[:, 1] * 5).astype(np.int64), 4))


def guide(planner: Planner, spent: dict | None = None) -> None:
    """Replace the planner's proposals by ``guided_actions`` (the network still runs: its values settle
    conflicts); the rule's own time is added to ``spent["guide"]`` (the caller takes it off the step's)."""
    forward = planner.forward

    def guided_forward(ids, cells, goals, messages, h, c, histories, rows, step, comm_mask=None):
        out = forward(ids, cells, goals, messages, h, c, histories, rows, step, comm_mask)
        start = time.perf_counter()
        out.proposed = guided_actions(planner, np.asarray(ids)[rows], cells[rows], goals[rows], step)
        if spent is not None:
            spent["guide"] += time.perf_counter() - start
        return out

    planner.forward = guided_forward


def forward_seconds(planner: Planner, cells: np.ndarray, goals: np.ndarray) -> float:
    """The time of one batched forward pass (observations, encoder, comm, heads) for the whole team."""
    n = len(cells)
    ids = np.arange(n, dtype=np.int64)
    h, c, messages, _, histories, _ = planner._carry_state(ids, cells, goals)
    start = time.perf_counter()
    planner.forward(ids, cells, goals, messages, h, c, histories, np.arange(n), 0)
    return time.perf_counter() - start


def run_case(model, n: int, steps: int, seed: int, naive: bool, tie_break: str = "value", guided: bool = False, threads: int = 1,
             world: tuple = (None, 0.15)) -> dict:
    instance = instance_for(n, seed, *world)
    planner = Planner(instance.grid, model, seed=seed, naive_tie_break=naive, tie_break=tie_break, threads=threads)
    spent = {"tie": 0.0, "guide": 0.0}
    if guided:
        guide(planner, spent)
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
    latencies, forwards, conflicts = [], [], 0
    try:
        planner.step({k: (tuple(cells[k]), tuple(instance.goals[k])) for k in range(n)})  # warm-up: fields, sessions
        spent["tie"] = 0.0
        for _ in range(steps):
            request = {k: (tuple(cells[k]), tuple(instance.goals[k])) for k in range(n)}
            spent["guide"] = 0.0
            start = time.perf_counter()
            decisions = planner.step(request)
            latencies.append(time.perf_counter() - start - spent["guide"])  # the planner's time, not the guided rule's
            spent["guide"] = 0.0  # the floor, beside each step (the machine's load alike), without the guided rule either
            forwards.append(forward_seconds(planner, cells, instance.goals) - spent["guide"])
            cells = np.array([decisions[k].next_cell for k in range(n)])
            conflicts += sum(d.conflict != "none" for d in decisions.values())
    finally:
        setattr(owner, name, original)
    latencies = np.array(latencies) * 1000
    floor = round(1000 * float(np.median(forwards)), 3)
    return {
        "median_ms": round(float(np.median(latencies)), 3),
        "forward_ms": floor,
        "step_vs_forward": round(float(np.median(latencies)) / floor, 2),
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
    parser.add_argument("--guided", action="store_true", help="goal-directed proposals (90%% a shortest-path move) instead of the policy's")
    parser.add_argument("--threads", default="1", help="comma-separated thread counts, each case run once per count")
    parser.add_argument("--cases", help="AGENTS/SIDE/DENSITY,... instead of --sizes (e.g. 16/20/0.3,64/40/0.3,128/40/0.3)")
    args = parser.parse_args()
    thread_counts = [int(t) for t in args.threads.split(",")]
    if args.cases:
        worlds = [(int(a), (int(side), float(d))) for a, side, d in (c.split("/") for c in args.cases.split(","))]
    else:
        worlds = [(int(s), (None, 0.15)) for s in args.sizes.split(",")]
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
            name = Path(path).name
            for threads in thread_counts:
                model = load_model(path, threads=threads)
                for n, world in worlds:
                    run = {"steps": args.steps, "seed": args.seed, "guided": args.guided, "threads": threads, "world": world}
                    side = world[0] or instance_for(n, args.seed).grid.height
                    case = {"model": name, "agents": n, "world": f"{side}x{side}/{world[1]:.0%}", "threads": threads} | run_case(model, n, naive=False, **run)
                    if threads > 1:  # the graphs that ran on the pool of threads, from which batch on (measured at load)
                        case["pooled"] = dict(sorted(model.pooled.items()))
                    if n <= args.naive_max:
                        naive = run_case(model, n, naive=True, **run)  # the same steps, the same conflicts
                        case["naive_median_ms"] = naive["median_ms"]
                        case["batched_speedup_vs_naive"] = round(naive["median_ms"] / case["median_ms"], 2)
                    shield = run_case(model, n, naive=False, tie_break="pibt", **run)
                    case["shield_median_ms"] = shield["median_ms"]
                    case["shield_share"] = shield["tie_breaking_share"]
                    case["shield_agents_settled_per_step"] = shield["agents_in_conflicts_per_step"]
                    case["shield_vs_value"] = round(shield["median_ms"] / case["median_ms"], 3)
                    case["shield_vs_forward"] = round(shield["median_ms"] / case["forward_ms"], 2)
                    results.append(case)
                    if not args.json:
                        print(case, flush=True)
    for case in results:  # two threads against one, measured in the same run
        one = next((c for c in results if (c["model"], c["agents"], c["world"], c["threads"]) == (case["model"], case["agents"], case["world"], 1)), None)
        if one is not None and case["threads"] != 1:
            case["speedup_vs_1_thread"] = round(one["median_ms"] / case["median_ms"], 2)
            case["shield_speedup_vs_1_thread"] = round(one["shield_median_ms"] / case["shield_median_ms"], 2)
    print(json.dumps({"benchmark": "bench_planner", "guided": args.guided, "steps": args.steps, "cases": results}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
