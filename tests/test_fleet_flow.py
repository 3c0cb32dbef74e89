"""fleet_sim's execution without a barrier (``execution="adg"``): the schedule's order, driving through,
a stopped vehicle that holds only its dependents, zero contacts under disturbances, determinism."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fleet_sim import Disturbances, FleetSim, FleetSimError, InProcessPlanner, ReplayPlanner, SimConfig, Stop, VehicleConfig
from fleet_sim.cli import main
from fleet_sim.config import DEFAULT_WINDOW
from fleet_sim.schedule import Schedule
from scrimp_runtime import GridMap
from scrimp_runtime.world.rules import ACTION_DELTAS, resolve_by_stopping, rotation_cycles
from scrimp_runtime.world.scenario import random_instance_on

ADG = SimConfig(execution="adg")


def random_plan(grid: GridMap, starts: np.ndarray, steps: int, rng: np.random.Generator) -> list[np.ndarray]:
    """Joint moves drawn at random and made legal as the executor's dispatch makes them (stop rule, no rotations)."""
    cells, plan = starts.copy(), []
    for _ in range(steps):
        actions = rng.integers(0, 5, len(cells))
        actions, _, _ = resolve_by_stopping(grid, cells, actions)
        rotating = rotation_cycles(grid, cells, actions)
        actions[rotating] = 0
        actions, _, _ = resolve_by_stopping(grid, cells, actions)
        cells = cells + ACTION_DELTAS[actions]
        plan.append(cells.copy())
    return plan


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31), st.integers(2, 7))
def test_the_schedule_never_gives_one_cell_to_two_vehicles_and_never_deadlocks(seed, agents):
    """Vehicles cleared (into a cell the order allows and no other vehicle holds) and arriving in any order:
    the cells each holds (the one it reached up to the last it was cleared into) never overlap, and some
    vehicle can always go on until every move is done; so too when, now and then, a vehicle gives back
    cells it was cleared into and the moves not cleared yet are dropped for a new plan from there."""
    rng = np.random.default_rng(seed)
    grid = GridMap.builtin("empty-10") if seed % 2 else GridMap.from_text(".....\n.#.#.\n.....\n")
    starts = random_instance_on(grid, agents, seed).starts
    schedule = Schedule(starts)
    for cells in random_plan(grid, starts, 12, rng):
        schedule.append(cells)
    replans = 3 if seed % 3 else 0  # (Schedule.release and rewind, as the executor replans round a stopped vehicle)
    held = [[(tuple(cell), 0)] for cell in starts.tolist()]  # per vehicle: (cell, step) from its reached one on
    def free(k: int) -> bool:  # the footprint rule: nobody else holds the cell (as the simulator checks bodies)
        cell = schedule.ready(k)[1]
        return all(cell not in {c for c, _ in held[j]} for j in range(agents) if j != k)

    while True:
        ready = [k for k in range(agents) if len(held[k]) < 3 and schedule.ready(k) is not None and free(k)]
        arriving = [k for k in range(agents) if len(held[k]) > 1]
        if not ready and not arriving:
            break
        options = [("enter", k) for k in ready] + [("reach", k) for k in arriving]
        if replans and rng.random() < 0.05:  # a vehicle stops short: it gives back cleared cells, and the plan is made again
            replans -= 1
            k = int(rng.integers(agents))
            keep = int(rng.integers(1, len(held[k]) + 1))
            schedule.release(k, held[k][keep - 1][1])
            held[k] = held[k][:keep]
            ends = np.array([cells[-1][0] for cells in held])
            schedule.rewind(ends)
            for cells in random_plan(grid, ends, 6, rng):
                schedule.append(cells)
            continue
        what, k = options[int(rng.integers(len(options)))]
        if what == "enter":
            step, cell = schedule.enter(k)
            held[k].append((cell, step))
        else:
            held[k].pop(0)
            schedule.reach(k, held[k][0][1])
        schedule.trim()
        taken = [cell for cells in held for cell in {c for c, _ in cells}]  # (a vehicle that turns back holds a cell twice)
        assert len(taken) == len(set(taken)), held
    assert all(not moves for moves in schedule.moves)  # every committed move was driven
    final = schedule.cells()
    assert [cells[0][0] for cells in held] == [tuple(c) for c in final.tolist()]


def test_a_straight_corridor_is_driven_without_stopping():
    grid = GridMap.from_text("." * 14 + "\n")
    path = [(0, c) for c in range(14)]
    reports = {}
    for execution in ("adg", "barrier"):
        sim = FleetSim(grid, np.array([path[0]]), np.array([path[-1]]), ReplayPlanner([{0: cell} for cell in path[1:]]),
                       SimConfig(execution=execution), frame_interval=0.05)
        reports[execution] = sim.run()
    for execution, report in reports.items():
        assert report.validation_passed, (execution, report.failures)
        frames = report.frames
        speeds = [np.hypot(*(b.positions[0] - a.positions[0])) / (b.time - a.time) if b.time > a.time else np.inf for a, b in zip(frames, frames[1:])]
        middle = [v for f, v in zip(frames, speeds) if 3.0 < f.positions[0][0] < 11.0]
        if execution == "adg":  # at its top speed from the third cell to the eleventh
            assert min(middle) > 0.95 * SimConfig().vehicle.max_speed
        else:  # the barrier stops it at every cell
            assert min(middle) < 0.1
    assert reports["adg"].makespan_s < 0.6 * reports["barrier"].makespan_s
    assert reports["adg"].max_speed_mps <= SimConfig().vehicle.max_speed + 1e-6


def test_a_stopped_vehicle_holds_only_the_vehicles_that_depend_on_it():
    grid = GridMap.builtin("empty-20")
    rows = [(2, 5, 15), (6, 5, 15), (10, 15, 5), (14, 5, 15)]  # one row each: nobody's path crosses another's
    starts = np.array([(r, a) for r, a, _ in rows])
    goals = np.array([(r, b) for r, _, b in rows])
    stops = (Stop(vehicle=0, start=1.0, duration=30.0),)
    sim = FleetSim(grid, starts, goals, InProcessPlanner(grid, tie_break="pibt"), SimConfig(execution="adg", disturbances=Disturbances(stops=stops)),
                   frame_interval=0.5)
    report = sim.run()
    assert report.validation_passed, report.failures
    arrival = {k: next(f.time for f in report.frames if (np.hypot(*(f.positions[k] - (goals[k][::-1] + 0.5))) < 0.05)) for k in range(4)}
    assert max(arrival[k] for k in (1, 2, 3)) < 20.0  # the others finished while vehicle 0 stood
    assert arrival[0] > 31.0 and report.makespan_s > 31.0
    barrier = FleetSim(grid, starts, goals, InProcessPlanner(grid, tie_break="pibt"), SimConfig(execution="barrier", disturbances=Disturbances(stops=stops)),
                       frame_interval=0.5).run()
    first = {k: next(f.time for f in barrier.frames if np.hypot(*(f.positions[k] - (goals[k][::-1] + 0.5))) < 0.05) for k in range(4)}
    assert min(first[k] for k in (1, 2, 3)) > 30.0  # (the barrier: everyone waited for it)


@pytest.mark.parametrize("model", ["disc", "diff"])
def test_the_vehicles_behind_a_stopped_one_are_planned_round_it(model):
    """Vehicle 1 follows vehicle 0 down a row when 0 stops dead for 60 s: its committed moves into 0's cells are
    dropped once 0 stands, and it goes round (before, it waited the whole minute behind)."""
    grid = GridMap.builtin("empty-10")
    starts, goals = np.array([(5, 2), (5, 0)]), np.array([(5, 8), (5, 9)])
    config = SimConfig(execution="adg", disturbances=Disturbances(stops=(Stop(0, 1.0, 60.0),)), vehicle=VehicleConfig(model=model))
    report = FleetSim(grid, starts, goals, InProcessPlanner(grid), config, frame_interval=0.5).run()
    assert report.validation_passed, report.failures
    arrival = {k: next(f.time for f in report.frames if np.hypot(*(f.positions[k] - (goals[k][::-1] + 0.5))) < 0.05) for k in range(2)}
    assert arrival[1] < 40.0 and arrival[0] > 61.0


@pytest.mark.parametrize("seed, model", [(1, "disc"), (4, "disc"), (1, "diff")])
def test_disturbed_warehouse_runs_keep_zero_contacts(seed, model):
    grid = GridMap.builtin("warehouse")
    instance = random_instance_on(grid, 16, seed)
    disturbances = Disturbances(speed_spread=0.3, actuator_noise=0.2, stops=Disturbances.random_stops(2, 16, seed))
    config = SimConfig(execution="adg", disturbances=disturbances, vehicle=VehicleConfig(model=model))
    sim = FleetSim(grid, instance.starts, instance.goals, InProcessPlanner(grid, seed=seed), config, seed)
    report = sim.run()
    assert report.vehicle_model == model
    assert report.validation_passed, report.failures
    assert report.contacts_vehicle_vehicle == report.contacts_vehicle_wall == 0
    assert report.max_tracking_error_m < SimConfig().wall_gap - SimConfig().clearance
    assert report.execution == "adg" and report.planner_view == "committed cells" and report.window == DEFAULT_WINDOW[model] == {"disc": 3, "diff": 4}[model]


def test_adg_runs_are_deterministic_and_lifelong_counts_driven_goals():
    grid = GridMap.builtin("empty-20")
    instance = random_instance_on(grid, 8, seed=3)
    config = SimConfig(execution="adg", lifelong=True, time_limit=90.0, disturbances=Disturbances(actuator_noise=0.2))

    def run():
        sim = FleetSim(grid, instance.starts, instance.goals, InProcessPlanner(grid, seed=3), config, seed=3)
        return sim, sim.run()

    (sim, a), (_, b) = run(), run()
    keep = lambda r: {k: v for k, v in r.to_json().items() if k not in ("wall_s", "real_time_factor", "planner_mean_step_ms", "planner_max_step_ms")}  # noqa: E731
    assert keep(a) == keep(b)
    assert a.validation_passed and a.goals_reached > 8
    assert a.goals_reached <= int(sim.task_index.sum())  # goals handed out at the plan's frontier, counted when driven to


def test_the_execution_flags(capsys):
    assert main(["run", "--map", "empty-10", "--vehicles", "3", "--execution", "adg", "--window", "0", "--no-progress"]) == 2
    assert "window" in capsys.readouterr().err
    assert main(["run", "--map", "empty-10", "--vehicles", "3", "--execution", "adg", "--turn-speed", "-1", "--no-progress"]) == 2
    assert main(["run", "--map", "empty-10", "--vehicles", "3", "--execution", "adg", "--json", "--no-progress"]) == 0
    assert '"execution": "adg"' in capsys.readouterr().out
    for argv, message in ((["--vehicle-model", "diff", "--execution", "barrier"], "'adg' only"), (["--pause-rate", "-1"], "rate must be >= 0"),
                          (["--slow", "7:0.5"], "vehicle 7"), (["--pause-rate", "0.1", "--pause-duration", "0"], "duration")):
        assert main(["run", "--map", "empty-10", "--vehicles", "3", "--no-progress", *argv]) == 2
        assert message in capsys.readouterr().err, argv
    with pytest.raises(SystemExit):  # argparse refuses the form itself
        main(["run", "--map", "empty-10", "--vehicles", "3", "--slow", "1:2"])
    assert "VEHICLE:FACTOR" in capsys.readouterr().err


def test_zenoh_agents_run_ahead_too_and_a_stop_holds_no_agent():
    """With the Zenoh agents the executor holds nobody (each agent steps from its own decision): a stopped
    vehicle's moves wait in the plan for it, and no answer is ever a fault."""
    pytest.importorskip("zenoh")
    from fleet_sim import RecordingPlanner
    from fleet_sim.planners import ZenohPlanner

    grid = GridMap.builtin("empty-10")
    instance = random_instance_on(grid, 6, seed=3)
    stops = (Stop(1, 0.3, 15.0), Stop(2, 0.3, 15.0))
    planner = RecordingPlanner(ZenohPlanner(grid, "empty-10", instance.starts, seed=3, fleet="simtestadg"))
    try:
        report = FleetSim(grid, instance.starts, instance.goals, planner, SimConfig(execution="adg", time_limit=120.0,
                          disturbances=Disturbances(stops=stops)), seed=3).run()
    finally:
        planner.close()
    assert report.validation_passed, report.failures
    assert report.planner_faults == report.contacts_vehicle_vehicle == report.contacts_vehicle_wall == 0
    assert report.makespan_s > 15.3  # the stopped vehicles finished after their stop


def test_a_differential_drive_vehicle_keeps_its_limits_and_never_slides():
    grid = GridMap.builtin("empty-20")
    instance = random_instance_on(grid, 10, seed=6)
    vehicle = VehicleConfig(model="diff", max_turn_rate=1.5, max_turn_acceleration=3.0)
    sim = FleetSim(grid, instance.starts, instance.goals, InProcessPlanner(grid, seed=6), SimConfig(vehicle=vehicle), seed=6)
    world, sideways, commands = sim.world, [], []
    drive = world.drive

    def recording_drive(speeds, turn_rates, headings):
        _, velocities = world.state()
        heading = world.headings()
        assert np.array_equal(headings, heading)  # (the executor passes the headings it read this tick)
        sideways.append(float(np.abs(velocities[:, 0] * np.sin(heading) - velocities[:, 1] * np.cos(heading)).max()))
        commands.append((speeds.copy(), turn_rates.copy()))
        drive(speeds, turn_rates, headings)

    world.drive = recording_drive
    report = sim.run()
    assert report.validation_passed, report.failures
    assert report.max_speed_mps <= vehicle.max_speed + 1e-6 and report.max_acceleration_mps2 <= vehicle.max_acceleration + 1e-6
    assert report.max_turn_rate_rps <= 1.5 + 1e-9 and report.max_turn_acceleration_rps2 <= 3.0 + 1e-6
    # it moves along its heading only (up to the heading's turn within one physics step)
    assert max(sideways) <= vehicle.max_speed * np.sin(1.5 * SimConfig().dt) + 1e-9
    speeds = np.stack([c[0] for c in commands])
    assert speeds.min() >= 0.0 and report.max_turn_rate_rps > 1.0  # it drove forward only, and turned
    with pytest.raises(FleetSimError, match="adg"):
        SimConfig(execution="barrier", vehicle=vehicle)


def test_the_batched_body_access_runs_exactly_as_the_body_by_body_one(monkeypatch):
    """pymunk's batch reads and writes (``PhysicsWorld._batched_access``) change nothing of a run: without them,
    body by body, the same report (differential drive: positions, headings and wheel speeds every tick)."""
    import fleet_sim.physics as physics

    grid = GridMap.builtin("empty-10")
    instance = random_instance_on(grid, 6, seed=2)
    config = SimConfig(vehicle=VehicleConfig(model="diff"), disturbances=Disturbances(actuator_noise=0.2))

    def run():
        sim = FleetSim(grid, instance.starts, instance.goals, InProcessPlanner(grid, seed=2), config, seed=2)
        return sim, sim.run()

    keep = lambda r: {k: v for k, v in r.to_json().items() if k not in ("wall_s", "real_time_factor", "planner_mean_step_ms", "planner_max_step_ms")}  # noqa: E731
    batched, a = run()
    assert batched.world._batch is not None  # (this pymunk has them)
    monkeypatch.setattr(physics.PhysicsWorld, "_batched_access", lambda self: None)
    plain, b = run()
    assert plain.world._batch is None
    assert keep(a) == keep(b) and a.validation_passed
