"""``fleet-sim``: validate SCRIMP plans on simulated ground vehicles (pymunk), headless.

    fleet-sim run                                   # the warehouse, 16 vehicles, seed 0, the bundled model
    fleet-sim run --map warehouse --vehicles 16 --seed 0 --headless --json
    fleet-sim run --runs 10 --speed-spread 0.3 --actuator-noise 0.2 --stops 3
    fleet-sim run --map random --size 20 --density 0.15 --vehicles 12 --render run.gif
    scrimp-world instance --map warehouse --agents 32 --seed 5 --out wh    # a MovingAI pair: wh.map and wh.scen
    fleet-sim run --map wh.map --scen wh.scen --vehicles 32

Exit code: 0 when every run passed its validation (no contact, every vehicle arrived within the time
limit, no planner fault; in lifelong mode no contact and no fault), 1 when one failed, 2 on bad input.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from scrimp_runtime.console import ArgumentParser
from scrimp_runtime.errors import ScrimpError
from scrimp_runtime.planning.planner import DEFAULT_TIE_BREAK, SETTLE_MODES
from scrimp_runtime.world.grid import builtin_map_names, load_map
from scrimp_runtime.world.scenario import Instance, load_instance, random_instance, random_instance_on

from .config import EXECUTIONS, MAX_DT, VEHICLE_MODELS, MAX_SEED, MAX_TIME_LIMIT, MIN_DT, Disturbances, FleetSimError, SimConfig, Stop, VehicleConfig
from .planners import InProcessPlanner
from .render import render
from .sim import FleetSim, SimReport

# The side of a --map random world: the largest map the project measures (benchmarks/bench_large_map.py).
# Its physics world takes about 2.5 s and 0.5 GB to build; a side of 100000 would ask for 75 GiB at once.
MAX_RANDOM_SIDE = 1024


def _slow(text: str) -> tuple[int, float]:
    """``--slow 3:0.5``: vehicle 3 at half the top speed."""
    vehicle, sep, factor = text.partition(":")
    try:
        pair = (int(vehicle), float(factor))
    except ValueError:
        pair = None
    if not sep or pair is None or pair[0] < 0 or not 0.0 < pair[1] <= 1.0:
        raise argparse.ArgumentTypeError(f"--slow is VEHICLE:FACTOR with a vehicle >= 0 and a factor in (0, 1], got {text!r}")
    return pair


def _stop(text: str) -> Stop:
    try:
        vehicle, start, duration = text.split(":")
        stop = Stop(int(vehicle), float(start), float(duration))
    except ValueError as error:
        raise argparse.ArgumentTypeError(f"expected VEHICLE:START:DURATION (for example 3:20:15), got {text!r} ({error})") from None
    if stop.vehicle < 0:
        raise argparse.ArgumentTypeError(f"the vehicle of --stop must be >= 0, got {text!r}")
    return stop


def _attach_dash_values(argv: list[str]) -> list[str]:
    """``--stop -1:1:1`` -> ``--stop=-1:1:1``: argparse would read a value that starts with '-' as an option."""
    out = []
    for arg in argv:
        if out and out[-1] == "--stop" and arg.startswith("-") and ":" in arg:
            out[-1] = f"--stop={arg}"
        else:
            out.append(arg)
    return out


def build_parser() -> argparse.ArgumentParser:
    parser = ArgumentParser(prog="fleet-sim", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    commands = parser.add_subparsers(dest="command", required=True)
    run = commands.add_parser("run", help="run the vehicles to completion or the time limit and validate what happened")
    where = run.add_argument_group("scenario")
    where.add_argument("--map", default="warehouse", help=f"built-in map ({', '.join(builtin_map_names())}), a .map file, or 'random'")
    where.add_argument("--size", type=int, default=20, help=f"side of a --map random world, 2..{MAX_RANDOM_SIDE} (default 20)")
    where.add_argument("--density", type=float, default=0.15, help="obstacle density of a --map random world (default 0.15)")
    where.add_argument("--scen", help="MovingAI .scen file: starts and goals of the first --vehicles entries")
    where.add_argument("--vehicles", type=int, default=16, help="number of vehicles (default 16)")
    where.add_argument("--seed", type=int, default=0, help="seed of the starts, goals, planner draws and disturbances, 0..2**64-1 (default 0)")
    where.add_argument("--runs", type=int, default=1, help="validate seeds SEED .. SEED+RUNS-1 (default 1)")
    where.add_argument("--lifelong", action="store_true", help="a vehicle that reaches its goal gets its next one (a keyed task stream, the same whatever the planner does: scrimp-eval --lifelong's); runs to --time-limit and reports goals per hour and per planner step")
    plan = run.add_argument_group("planner")
    plan.add_argument("--planner", choices=("inprocess", "zenoh"), default="inprocess", help="SCRIMP Planner in this process, or Zenoh agents")
    plan.add_argument("--model", help="model package folder (default: the bundled model)")
    plan.add_argument("--greedy", action="store_true", help="take the most likely action instead of sampling")
    plan.add_argument("--tie-break", choices=SETTLE_MODES, default=DEFAULT_TIE_BREAK,
                      help=f"how conflicts are settled: pibt (the collision shield), value (the paper's), random, stop, lacam (a real-time LaCAM lookahead over the shield's PIBT: backs off in corridors), auto (the lookahead, then in lifelong runs the shield with the congestion-aware order) (default {DEFAULT_TIE_BREAK})")
    execute = run.add_argument_group("execution")
    execute.add_argument("--execution", choices=EXECUTIONS, default="adg", help=(
        "barrier: the planner steps when every vehicle has settled on its cell; adg: the planner decides ahead from the committed "
        "cells and vehicles enter cells in the plan's order, driving through straight runs (fleet_sim/flow.py) (default adg)"))
    execute.add_argument("--window", type=int, default=None, help="adg: planner steps committed ahead of the slowest moving vehicle (default 3 for discs, 4 for differential drive)")
    execute.add_argument("--turn-speed", type=float, default=0.2, help="adg: m/s at which a vehicle takes a turn (default 0.2)")
    physics = run.add_argument_group("vehicles and physics")
    physics.add_argument("--vehicle-model", choices=VEHICLE_MODELS, default="disc", help=(
        "disc: pushed by a force in any direction; diff: differential drive, along its heading only, taking a right-angle turn "
        "on a quarter circle when its next cell is cleared in time, else in place (with --execution adg) (default disc)"))
    physics.add_argument("--max-turn-rate", type=float, default=2.0, help="diff: rad/s (default 2.0)")
    physics.add_argument("--max-turn-accel", type=float, default=4.0, help="diff: rad/s^2 (default 4.0)")
    physics.add_argument("--cell-size", type=float, default=1.0, help="metres per grid cell (default 1.0)")
    physics.add_argument("--radius", type=float, default=0.3, help="vehicle radius, m (default 0.3)")
    physics.add_argument("--mass", type=float, default=20.0, help="vehicle mass, kg (default 20)")
    physics.add_argument("--max-speed", type=float, default=1.0, help="m/s (default 1.0)")
    physics.add_argument("--max-accel", type=float, default=1.0, help="m/s^2, braking too (default 1.0)")
    physics.add_argument("--dt", type=float, default=0.02, help=f"physics and control step, {MIN_DT:g}..{MAX_DT:g} s (default 0.02)")
    physics.add_argument("--time-limit", type=float, default=1200.0,
                         help=f"simulated seconds before the run is called, at most {MAX_TIME_LIMIT:g} (default 1200)")
    disturb = run.add_argument_group("disturbances (seeded)")
    disturb.add_argument("--speed-spread", type=float, default=0.0, help="top speeds drawn in [max*(1-s), max] (default 0)")
    disturb.add_argument("--actuator-noise", type=float, default=0.0, help="acceleration noise, fraction of the limit (default 0)")
    disturb.add_argument("--stops", type=int, default=0, help="this many vehicles stop once, at a random time in the first minute")
    disturb.add_argument("--stop-duration", type=float, default=10.0, help="seconds each random stop lasts (default 10)")
    disturb.add_argument("--stop", type=_stop, action="append", default=[], metavar="V:T:D", help="vehicle V stops at T s for D s (repeatable)")
    disturb.add_argument("--pause-rate", type=float, default=0.0, help="each vehicle pauses this often per second (random, seeded; default 0)")
    disturb.add_argument("--pause-duration", type=float, default=5.0, help="seconds each random pause lasts (default 5)")
    disturb.add_argument("--slow", type=_slow, action="append", default=[], metavar="V:F", help="vehicle V drives at F (0..1] of the top speed (repeatable)")
    out = run.add_argument_group("output")
    out.add_argument("--render", help="write a picture of the first run: .gif (animation) or .png (last frame with trails); a missing folder is created")
    out.add_argument("--frame-interval", type=float, default=0.5, help="simulated seconds between rendered frames (default 0.5)")
    out.add_argument("--json", action="store_true", help="print the report(s) as JSON")
    out.add_argument("--headless", action="store_true", help="accepted for scripts: fleet-sim never opens a window")
    out.add_argument("--no-progress", action="store_true", help="no progress line on stderr")
    run.set_defaults(run=run_command)
    return parser


def _scenario(args: argparse.Namespace, seed: int) -> Instance:
    if args.vehicles < 1:
        raise FleetSimError(f"--vehicles must be at least 1, got {args.vehicles}")
    if args.map == "random":
        if args.scen:
            raise FleetSimError("--scen gives its own map: use --map with the .map file, not random")
        if not 2 <= args.size <= MAX_RANDOM_SIDE:
            raise FleetSimError(f"--size {args.size}: the side of a random world must be in 2..{MAX_RANDOM_SIDE}")
        return random_instance(seed, args.vehicles, args.size, args.density)
    if args.scen:
        return load_instance(args.scen, args.vehicles, map_path=args.map if args.map.endswith(".map") else None)
    grid = load_map(args.map)
    if args.vehicles > grid.num_free:
        raise FleetSimError(f"{args.vehicles} vehicles do not fit on {grid.name or args.map}: it has {grid.num_free} free cells")
    return random_instance_on(grid, args.vehicles, seed)


def _config(args: argparse.Namespace, seed: int, vehicles: int) -> SimConfig:
    stops = tuple(args.stop) + Disturbances.random_stops(args.stops, vehicles, seed, duration=args.stop_duration)
    stops += Disturbances.random_pauses(args.pause_rate, args.pause_duration, vehicles, seed, args.time_limit)
    return SimConfig(
        cell_size=args.cell_size,
        dt=args.dt,
        time_limit=args.time_limit,
        lifelong=args.lifelong,
        execution=args.execution,
        window=args.window,
        turn_speed=args.turn_speed,
        vehicle=VehicleConfig(radius=args.radius, mass=args.mass, max_speed=args.max_speed, max_acceleration=args.max_accel,
                              model=args.vehicle_model, max_turn_rate=args.max_turn_rate, max_turn_acceleration=args.max_turn_accel),
        disturbances=Disturbances(speed_spread=args.speed_spread, actuator_noise=args.actuator_noise, stops=stops, slow=tuple(args.slow)),
    )


def _planner(args: argparse.Namespace, instance: Instance, seed: int):
    if args.planner == "zenoh":
        if args.greedy:
            raise FleetSimError("--planner zenoh runs the agents' own keyed sampling: drop --greedy")
        try:
            from .planners import ZenohPlanner
        except ImportError as error:
            raise FleetSimError(f"--planner zenoh needs the zenoh extra (pip install 'scrimp[zenoh]'): {error}") from None
        spec = args.map if args.map != "random" else None
        if spec is None:
            raise FleetSimError("--planner zenoh needs a map the agent processes can load: a built-in name or a .map file")
        return ZenohPlanner(instance.grid, spec, instance.starts, seed=seed, model=args.model, tie_break=args.tie_break)
    return InProcessPlanner(instance.grid, args.model, seed=seed, greedy=args.greedy, tie_break=args.tie_break)


def _progress(enabled: bool, seed: int):
    if not enabled:
        return None

    def show(simulated: float, steps: int, on_goal: int) -> None:
        print(f"\rfleet-sim seed {seed}: {simulated:7.1f} s simulated, {steps} planner steps, {on_goal} on goal", end="", file=sys.stderr)

    return show


def _metres(value: float | None) -> str:
    return "-" if value is None else f"{value:.3f} m"


def summary(report: SimReport) -> str:
    verdict = "PASSED" if report.validation_passed else "FAILED: " + "; ".join(report.failures)
    if report.lifelong:
        outcome = (f"{report.goals_reached} goals reached in {report.simulated_s:.1f} s simulated ({report.tasks_per_hour:.0f} an hour;"
                   f" {report.throughput:.3f} per planner step)")
    elif report.all_arrived:
        outcome = f"all {report.vehicles} arrived in {report.makespan_s:.1f} s simulated"
    else:
        outcome = f"{report.arrived} of {report.vehicles} arrived by {report.simulated_s:.1f} s simulated"
    return "\n".join(
        [
            f"fleet-sim: {report.map}, {report.vehicles} vehicles, seed {report.seed}, planner {report.planner}",
            f"  {verdict}",
            f"  {outcome}, {report.planner_steps} planner steps; contacts: {report.contacts_vehicle_vehicle} vehicle-vehicle, "
            f"{report.contacts_vehicle_wall} vehicle-wall",
            f"  min separation {_metres(report.min_separation_m)}, max tracking error {report.max_tracking_error_m:.3f} m, "
            f"top speed {report.max_speed_mps:.2f} m/s, top acceleration {report.max_acceleration_mps2:.2f} m/s^2",
            *([f"  differential drive: top turn rate {report.max_turn_rate_rps:.2f} rad/s, top turn acceleration "
               f"{report.max_turn_acceleration_rps2:.2f} rad/s^2"] if report.vehicle_model == "diff" else []),
            f"  execution {report.execution}" + (f" (window {report.window})" if report.window else "") + f", the planner saw the {report.planner_view}; "
            f"time stopped {report.time_stopped_per_vehicle_s:.1f} s per vehicle",
            f"  planner faults {report.planner_faults}, held in rotations {report.held_in_rotation}",
            f"  {report.real_time_factor:.0f}x real time ({report.wall_s:.1f} s wall), planner {report.planner_mean_step_ms:.2f} ms per step",
        ]
    )


def run_command(args: argparse.Namespace) -> int:
    if args.runs < 1:
        raise FleetSimError(f"--runs must be at least 1, got {args.runs}")
    if not 0 <= args.seed <= MAX_SEED - (args.runs - 1):  # every seed SEED..SEED+RUNS-1 is the planner's
        runs = f" with --runs {args.runs}" if args.runs > 1 else ""
        last = ", as must SEED+RUNS-1" if args.runs > 1 else ""
        raise FleetSimError(f"--seed {args.seed}{runs}: seed must be an integer in 0..2**64-1{last}")
    if args.render and not args.render.lower().endswith((".gif", ".png")):
        raise FleetSimError(f"--render: the file must end in .gif or .png, got {args.render!r}")
    reports = []
    for seed in range(args.seed, args.seed + args.runs):
        instance = _scenario(args, seed)
        config = _config(args, seed, instance.num_agents)
        planner = _planner(args, instance, seed)
        record = args.render is not None and seed == args.seed
        sim = FleetSim(instance.grid, instance.starts, instance.goals, planner, config, seed, args.frame_interval if record else None)
        try:
            report = sim.run(_progress(not args.no_progress and sys.stderr.isatty(), seed))
        finally:
            planner.close()
        if not args.no_progress and sys.stderr.isatty():
            print(file=sys.stderr)
        if record:
            folder = Path(args.render).parent
            created = "" if folder.is_dir() else f" (created the folder {folder})"
            written = render(args.render, instance.grid, config, report.frames, f"{report.map} seed {seed}")
        reports.append(report)
        if not args.json:
            print(summary(report))
        if record:  # (after the summary; on stderr with --json, whose stdout is the JSON alone)
            print(f"fleet-sim: wrote {written}{created}", file=sys.stderr if args.json else sys.stdout)
    passed = all(r.validation_passed for r in reports)
    if args.json:
        data = [r.to_json() for r in reports]
        print(json.dumps(data[0] if len(data) == 1 else {"validation_passed": passed, "runs": data}, indent=2))
    elif len(reports) > 1:
        print(f"fleet-sim: {sum(r.validation_passed for r in reports)} of {len(reports)} runs passed")
    return 0 if passed else 1


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(_attach_dash_values(sys.argv[1:] if argv is None else list(argv)))
    try:
        return args.run(args)
    except ScrimpError as error:
        print(f"fleet-sim: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
