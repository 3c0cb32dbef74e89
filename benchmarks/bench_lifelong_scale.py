"""Step latency of ``Planner`` in lifelong mode at fleet scale, and where the time goes.

    python benchmarks/bench_lifelong_scale.py --json                                   # 1,000 agents, 100x100 warehouse
    python benchmarks/bench_lifelong_scale.py --json --agents 10000 --side 320 --comm-radius 5

A warehouse of the generated family (``world.families``: rows of shelf blocks, one-cell aisles) of
``--side`` cells a side, ``--agents`` agents on it, each with a keyed task stream (``world.tasks``), played
for ``--steps`` lifelong steps (``planning.lifelong.run_lifelong``: every joint move checked) by the bundled
compact model on one onnxruntime thread, settled by ``--tie-break`` (the project's default unless given).
Reported: the median and p99 step, and the shares of the step spent in the forward pass (observations,
encoder, comm, heads), in the congestion-aware guidance (``planning.guidance``: the guide fields of new goals
and the costs read each step; the default settling turns to it at the first arrival) and in settling; the
slowest step after the first (with the default settling: the step the team turns lifelong and every agent
gets its guide field) and its time; how many steps after the first were settled as one-shot ones (the default
settling takes a team for a one-shot one, and settles it by the lookahead, until a known agent reports a new
goal) and the p99 of the others; throughput (arrivals per step). The reference measured in the same
run, on the same map, agents and tasks: plain PIBT by distance (``PIBTStepper``), its median step and the
ratio. The first step (distance fields, sessions) is reported apart and left out of the median.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

import scrimp_runtime.planning.planner as planner_module
from scrimp_runtime import Planner, load_model, random_instance_on
from scrimp_runtime.planning.guidance import CongestionGuidance
from scrimp_runtime.planning.lifelong import PIBTStepper, PlannerStepper, run_lifelong
from scrimp_runtime.planning.planner import DEFAULT_TIE_BREAK, SETTLE_MODES
from scrimp_runtime.world.families import family_map
from scrimp_runtime.world.tasks import TaskStream


class _Timed:
    """A stepper whose calls are timed (``seconds``: one entry per step; ``lifelong``: whether a planner's
    step was settled as a lifelong one)."""

    def __init__(self, stepper) -> None:
        self.stepper, self.seconds, self.lifelong = stepper, [], []

    def __call__(self, cells, goals, step):
        began = time.perf_counter()
        try:
            return self.stepper(cells, goals, step)
        finally:
            self.seconds.append(time.perf_counter() - began)
            self.lifelong.append(bool(getattr(getattr(self.stepper, "planner", None), "lifelong", True)))


def run(agents: int, side: int, steps: int, seed: int, tie_break: str, comm_radius: float | None) -> dict:
    grid = family_map("warehouse", side, seed)
    instance = random_instance_on(grid, agents, seed)
    planner = Planner(grid, load_model(None, threads=1), seed=seed, tie_break=tie_break, comm_radius=comm_radius)
    spent = {"forward": 0.0, "settle": 0.0}

    def timed(part: str, call):
        def wrapper(*args, **kwargs):
            began = time.perf_counter()
            try:
                return call(*args, **kwargs)
            finally:
                spent[part] += time.perf_counter() - began
        return wrapper

    planner.forward, planner.settle = timed("forward", planner.forward), timed("settle", planner.settle)
    guide_update, guide_costs = CongestionGuidance.update, CongestionGuidance.costs
    CongestionGuidance.update, CongestionGuidance.costs = timed("guidance", guide_update), timed("guidance", guide_costs)
    rows = {}
    for name, stepper in (("planner", PlannerStepper(planner)), ("pibt", PIBTStepper(grid, seed))):
        timed_stepper = _Timed(stepper)
        spent.update(forward=0.0, settle=0.0, guidance=0.0)
        result = run_lifelong(timed_stepper, grid, instance.starts, TaskStream(grid, instance.starts, seed, first=instance.goals), steps)
        times = np.array(timed_stepper.seconds) * 1000
        rows[name] = {"first_step_ms": round(float(times[0]), 2), "median_ms": round(float(np.median(times[1:])), 2),
                      "p99_ms": round(float(np.percentile(times[1:], 99)), 2), "throughput": round(result.throughput, 3),
                      "free_flow_share": round(result.free_flow_share, 3)}
        if name == "planner":
            total = times.sum() / 1000
            rows[name] |= {"forward_share": round(spent["forward"] / total, 3), "settle_share": round(spent["settle"] / total, 3),
                           "guidance_share": round(spent["guidance"] / total, 3), "settling": f"{planner.mode}, {planner.shield_priority} priority,"
                           f" {planner.candidate_order} order", "guide_fields": planner.guidance.computed if planner.guidance is not None else 0}
            switch = int(np.argmax(times[1:])) + 1
            rows[name] |= {"slowest_step": switch, "slowest_step_ms": round(float(times[switch]), 2)}
            # (the default settling knows a run is lifelong only from its first new goal: the steps before settle one-shot)
            lifelong = np.array(timed_stepper.lifelong[1:])
            rows[name] |= {"one_shot_steps": int((~lifelong).sum()),
                           "p99_lifelong_ms": round(float(np.percentile(times[1:][lifelong], 99)), 2) if lifelong.any() else None}
    CongestionGuidance.update, CongestionGuidance.costs = guide_update, guide_costs
    return {"agents": agents, "map": f"warehouse {side}x{side} ({len(grid.free_cells())} free cells)", "steps": steps,
            "tie_break": tie_break, "comm_radius": comm_radius, "planner": rows["planner"], "pibt": rows["pibt"],
            "planner_vs_pibt": round(rows["planner"]["median_ms"] / max(rows["pibt"]["median_ms"], 1e-9), 2)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--agents", type=int, default=1000)
    parser.add_argument("--side", type=int, default=100, help="the warehouse's side in cells")
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--tie-break", choices=SETTLE_MODES, default=DEFAULT_TIE_BREAK)
    parser.add_argument("--comm-radius", type=float, default=None, help="agents hear only those within this many cells (Planner's)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    if args.agents < 1 or args.side < 9 or args.steps < 2:
        parser.error("--agents >= 1, --side >= 9 and --steps >= 2")
    result = {"benchmark": "bench_lifelong_scale"} | run(args.agents, args.side, args.steps, args.seed, args.tie_break, args.comm_radius)
    print(json.dumps(result, indent=2) if args.json else result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
