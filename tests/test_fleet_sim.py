"""fleet_sim: the pymunk world, the controller, the entry rule, contacts, bad planners, the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image

from fleet_sim import (
    Disturbances,
    FleetSim,
    FleetSimError,
    Frame,
    InProcessPlanner,
    PhysicsWorld,
    RecordingPlanner,
    ReplayPlanner,
    SimConfig,
    Stop,
    VehicleConfig,
    dispatch,
    obstacle_rectangles,
)
from fleet_sim.cli import main
from fleet_sim.render import _INK, _PALETTE, _TOP, _WAYPOINT_LINE, _legend_layout, render, scale_bar
from scrimp_runtime import GridMap, InstanceError
from scrimp_runtime.world.scenario import random_instance_on

EMPTY = GridMap.builtin("empty-10")


def path_planner(paths: dict[int, list[tuple[int, int]]]) -> ReplayPlanner:
    """Replay per-vehicle cell paths (all of one length), one cell per planner step."""
    length = len(next(iter(paths.values())))
    return ReplayPlanner([{k: path[t] for k, path in paths.items()} for t in range(1, length)])


class FixedAnswers:
    """A planner that returns whatever the test wants (or raises), then holds everyone."""

    name = "fixed"

    def __init__(self, answers):
        self.answers = list(answers)

    def step(self, agents):
        answer = self.answers.pop(0) if self.answers else {k: cell for k, (cell, _) in agents.items()}
        if isinstance(answer, Exception):
            raise answer
        return answer(agents) if callable(answer) else answer

    def close(self):
        pass


# ---------------------------------------------------------------------------- the static world
@settings(max_examples=60, deadline=None)
@given(st.integers(1, 9), st.integers(1, 9), st.floats(0.0, 1.0), st.integers(0, 2**16))
def test_obstacle_rectangles_cover_each_obstacle_cell_exactly_once(height, width, density, seed):
    obstacles = np.random.default_rng(seed).random((height, width)) < density
    cover = np.zeros((height, width), dtype=np.int64)
    for row0, col0, row1, col1 in obstacle_rectangles(obstacles):
        assert row0 < row1 and col0 < col1
        cover[row0:row1, col0:col1] += 1
    assert np.array_equal(cover, obstacles.astype(np.int64))


def test_warehouse_shelves_merge_into_few_static_shapes():
    grid = GridMap.builtin("warehouse")
    rectangles = obstacle_rectangles(grid.obstacles)
    assert len(rectangles) == 30  # 6 shelf rows x 5 shelves, each 2 x 6 cells
    world = PhysicsWorld(grid, np.array([[0, 0]]), SimConfig())
    assert len(world.wall_shapes) == 30 + 4  # the shelves and the four border walls
    assert len(world.space.bodies) == 1


# ---------------------------------------------------------------------------- contacts
def test_a_staged_crash_and_a_wall_hit_are_recorded():
    world = PhysicsWorld(EMPTY, np.array([[5, 2], [5, 4], [0, 8]]), SimConfig())
    world.bodies[0].velocity = (1.0, 0.0)  # vehicle 0 drives right into vehicle 1
    world.bodies[1].velocity = (-1.0, 0.0)
    world.bodies[2].velocity = (0.0, -1.0)  # vehicle 2 drives up into the map border
    for _ in range(100):
        world.step(np.zeros((3, 2)))
    kinds = {(c.kind, c.vehicles) for c in world.contacts}
    assert ("vehicle-vehicle", (0, 1)) in kinds
    assert ("vehicle-wall", (2,)) in kinds


def test_a_vehicle_driven_into_a_shelf_is_a_wall_contact():
    grid = GridMap.builtin("warehouse")
    world = PhysicsWorld(grid, np.array([[1, 5]]), SimConfig())  # the shelf starts at row 2
    world.bodies[0].velocity = (0.0, 1.0)
    for _ in range(100):
        world.step(np.zeros((1, 2)))
    assert [c.kind for c in world.contacts] == ["vehicle-wall"]


# ---------------------------------------------------------------------------- controller and limits
def test_controller_reaches_and_holds_waypoints_within_limits():
    path = [(1, 1), (1, 2), (1, 3), (2, 3), (3, 3), (3, 3), (3, 3), (3, 3)]  # then holds three steps
    config = SimConfig(time_limit=30.0)
    sim = FleetSim(EMPTY, np.array([path[0]]), np.array([(9, 9)]), path_planner({0: path}), config, frame_interval=0.1)
    report = sim.run()
    assert report.planner_steps > len(path)  # all the path was driven, then the replay holds
    final = sim.world.state()[0][0]
    assert np.hypot(*(final - sim.world.cell_centres(np.array([(3, 3)]))[0])) < config.waypoint_tolerance
    assert report.max_speed_mps <= config.vehicle.max_speed + 1e-6
    assert report.max_acceleration_mps2 <= config.vehicle.max_acceleration * 1.01
    # without noise the vehicle leaves the straight segments only by the offset it may settle with
    assert report.max_tracking_error_m <= config.waypoint_tolerance
    # while holding (t after the last move) the vehicle stays at the waypoint
    holding = [f for f in report.frames if f.time > report.simulated_s - 0.1 * report.planner_steps]
    assert holding and all(np.hypot(*(f.positions[0] - final)) < config.waypoint_tolerance for f in holding)
    assert not report.all_arrived and report.failures  # its goal (9, 9) was never reached


def test_a_one_cell_move_takes_the_time_the_limits_allow():
    path = [(1, 1), (1, 2)]
    vehicle = VehicleConfig(max_speed=0.5, max_acceleration=0.5)
    sim = FleetSim(EMPTY, np.array([(1, 1)]), np.array([(1, 2)]), path_planner({0: path}), SimConfig(vehicle=vehicle))
    report = sim.run()
    assert report.validation_passed and report.all_arrived and report.goals_reached == 1
    # 1 m with a = 0.5 m/s^2 cannot take less than 2 * sqrt(1 / 0.5) s (accelerate half way, brake half way)
    assert report.makespan_s >= 2 * np.sqrt(1.0 / 0.5)
    assert report.max_speed_mps <= 0.5 + 1e-6


# ---------------------------------------------------------------------------- the entry rule
def test_a_follower_waits_until_the_stopped_vehicle_ahead_has_left():
    # vehicle 0 leads along row 5, vehicle 1 follows one cell behind; the leader stops for 8 s mid-move
    lead = [(5, c) for c in range(2, 8)]
    follow = [(5, c) for c in range(1, 7)]
    stops = (Stop(vehicle=0, start=0.6, duration=8.0),)
    config = SimConfig(execution="barrier", disturbances=Disturbances(stops=stops))  # (the barrier's rule; adg: test_fleet_flow)
    sim = FleetSim(EMPTY, np.array([lead[0], follow[0]]), np.array([lead[-1], follow[-1]]), path_planner({0: lead, 1: follow}), config, frame_interval=0.05)
    report = sim.run()
    assert report.validation_passed, report.failures
    assert report.contacts_vehicle_vehicle == 0
    # the follower enters a cell only once the leader's footprint (radius + clearance) has left it, so
    # the centres never come closer than the one cell they started apart; while the leader stands
    # still half way into its next cell, the follower stays put
    gaps = [np.hypot(*(f.positions[0] - f.positions[1])) for f in report.frames]
    assert min(gaps) >= 1.0 - 1e-6
    during = [f.positions[1] for f in report.frames if 1.0 < f.time < 8.5]
    assert np.ptp(np.stack(during), axis=0).max() < SimConfig().waypoint_tolerance
    assert report.makespan_s > 8.0  # the stop cost the whole fleet its duration


def test_slow_vehicles_and_noise_keep_zero_contacts_in_a_dense_random_run():
    grid = GridMap.builtin("empty-10")
    instance = random_instance_on(grid, 24, seed=5)
    disturbances = Disturbances(speed_spread=0.4, actuator_noise=0.3, stops=Disturbances.random_stops(4, 24, seed=5, window=20.0))
    sim = FleetSim(grid, instance.starts, instance.goals, InProcessPlanner(grid, seed=5), SimConfig(disturbances=disturbances, time_limit=240.0), seed=5)
    report = sim.run()
    assert report.contacts_vehicle_vehicle == 0 and report.contacts_vehicle_wall == 0
    assert report.planner_faults == 0
    assert report.min_separation_m > 0.2
    assert report.max_tracking_error_m < SimConfig().wall_gap


# ---------------------------------------------------------------------------- bad planners
def test_nonsense_answers_hold_the_vehicle_and_are_reported():
    starts = np.array([(0, 0), (0, 5), (9, 9), (5, 5)])
    goals = np.array([(0, 1), (0, 6), (9, 8), (5, 6)])
    answers = [
        {0: (3, 3), 1: "left", 2: (9, 10), 3: (5, 6)},  # teleport, not a cell, off the map; 3 is fine
        RuntimeError("planner crashed"),
        {0: (0, 1), 1: (0, 6), 2: (9, 8)},  # vehicle 3 missing
        lambda agents: {k: np.array(goal) for k, (_, goal) in agents.items()},  # numpy cells are fine
    ]
    sim = FleetSim(EMPTY, starts, goals, FixedAnswers(answers), SimConfig(time_limit=60.0))
    report = sim.run()
    assert report.contacts_vehicle_vehicle == 0
    assert report.planner_faults == 3 + 1 + 1
    text = " ".join(report.fault_examples)
    assert "vehicle 0" in text and "vehicle 1" in text and "RuntimeError" in text
    assert report.all_arrived  # 3 moved in step 1, 0-2 in step 3, and 3 was already there
    assert not report.validation_passed and "planner faults" in report.failures[0]


def test_conflicting_answers_are_stopped_and_rotations_held():
    grid = EMPTY
    cells = np.array([(0, 0), (0, 1), (1, 1), (1, 0), (5, 5), (5, 7)])
    answer = {0: (0, 1), 1: (1, 1), 2: (1, 0), 3: (0, 0), 4: (5, 6), 5: (5, 6)}  # a 2x2 rotation, a vertex conflict
    result = dispatch(grid, cells, answer, np.arange(6))
    assert np.array_equal(result.targets, cells)  # everyone holds
    assert result.held_in_rotation == 4
    assert len(result.faults) == 2 and all("conflicts" in f for f in result.faults)
    answer[0], answer[2] = (1, 0), (2, 1)  # no cycle now: 0 and 3 swap; 1 follows 2 out of the block
    result = dispatch(grid, cells, answer, np.arange(6))
    assert sorted(int(f.split()[1].rstrip(":")) for f in result.faults) == [0, 3, 4, 5]
    assert result.targets[[1, 2]].tolist() == [[1, 1], [2, 1]] and result.held_in_rotation == 0


def test_bad_setups_are_refused():
    with pytest.raises(FleetSimError, match="does not fit"):
        SimConfig(vehicle=VehicleConfig(radius=0.48))
    with pytest.raises(FleetSimError, match="max_acceleration"):
        VehicleConfig(max_acceleration=0.0)
    with pytest.raises(FleetSimError, match="speed_spread"):
        Disturbances(speed_spread=1.0)
    with pytest.raises(InstanceError, match="obstacle"):
        FleetSim(GridMap.builtin("warehouse"), np.array([(2, 4)]), np.array([(0, 0)]), ReplayPlanner([]))
    with pytest.raises(FleetSimError, match="Stop.vehicle 3"):
        FleetSim(EMPTY, np.array([(0, 0)]), np.array([(1, 1)]), ReplayPlanner([]), SimConfig(disturbances=Disturbances(stops=(Stop(3, 0, 1),))))


# ---------------------------------------------------------------------------- the warehouse
def test_warehouse_validation_runs_with_zero_contacts_on_several_seeds():
    grid = GridMap.builtin("warehouse")
    for seed in (1, 4):
        instance = random_instance_on(grid, 16, seed)
        disturbances = Disturbances(speed_spread=0.3, actuator_noise=0.2, stops=Disturbances.random_stops(2, 16, seed))
        sim = FleetSim(grid, instance.starts, instance.goals, InProcessPlanner(grid, seed=seed), SimConfig(disturbances=disturbances), seed)
        report = sim.run()
        assert report.validation_passed, (seed, report.failures)
        assert report.contacts_vehicle_vehicle == report.contacts_vehicle_wall == 0
        assert report.real_time_factor > 10


def test_lifelong_mode_keeps_assigning_goals():
    grid = GridMap.builtin("empty-20")
    instance = random_instance_on(grid, 8, seed=2)
    sim = FleetSim(grid, instance.starts, instance.goals, InProcessPlanner(grid, seed=2), SimConfig(lifelong=True, time_limit=150.0), seed=2)
    report = sim.run()
    assert report.goals_reached > 8  # more goals than vehicles: new goals were handed out and reached
    assert report.validation_passed and report.simulated_s >= 150.0
    assert report.throughput == report.goals_reached / report.planner_steps  # scrimp-eval --lifelong's definition
    assert report.tasks_per_hour == pytest.approx(3600 * report.goals_reached / report.simulated_s)
    from scrimp_runtime.world.tasks import TaskStream

    stream = TaskStream(grid, instance.starts, 2, first=instance.goals)  # each vehicle's goals are its stream's, in order
    handed_out = sum(int(i) for i in sim.task_index)  # (adg hands goals out at the plan's frontier and counts them when driven)
    assert report.goals_reached <= handed_out <= report.goals_reached + 8 * SimConfig().steps_ahead
    assert all(tuple(sim.goals[k]) == stream.goal(k, int(sim.task_index[k])) for k in range(8))
    other = FleetSim(grid, instance.starts, instance.goals, InProcessPlanner(grid, seed=2, tie_break="pibt"),
                     SimConfig(lifelong=True, time_limit=60.0), seed=2)
    other.run()  # another planner works through the very same goals
    assert all(tuple(other.goals[k]) == stream.goal(k, int(other.task_index[k])) for k in range(8))


# ---------------------------------------------------------------------------- the pictures
def picture_of(tmp_path, grid, config, frames) -> np.ndarray:
    return np.asarray(Image.open(render(tmp_path / "last.png", grid, config, frames)).convert("RGB"))


def centres(cells, config) -> np.ndarray:
    return (np.asarray(cells)[:, ::-1] + 0.5) * config.cell_size


@pytest.mark.parametrize(
    "grid, cell_size, metres",
    [
        (EMPTY, 1.0, 2.0),  # 20 px a cell, a 200 px map: the bar stays within a third of it
        (EMPTY, 2.0, 5.0),
        (GridMap.builtin("warehouse"), 1.0, 5.0),
        (GridMap(np.zeros((4, 100), dtype=bool)), 0.8, 10.0),  # a wide map: 10 px a cell
    ],
)
def test_the_scale_bar_is_as_long_as_its_metres_on_the_map(tmp_path, grid, cell_size, metres):
    config = SimConfig(cell_size=cell_size)
    corner = np.array([[grid.height - 1, grid.width - 1]])
    picture = picture_of(tmp_path, grid, config, [Frame(0.0, centres(corner, config), corner, corner)])
    edges = np.flatnonzero(np.all(picture[_TOP + 1, : grid.width * 20] == (225, 225, 218), axis=1))
    px = edges[2] - edges[0]  # the cells' outlines in the picture: pixels per cell
    bar = scale_bar(grid, config)
    assert bar.metres == metres and bar.length == round(metres / cell_size * px)
    ink = np.all(picture[bar.y] == _INK, axis=1)
    assert ink[bar.left : bar.left + bar.length + 1].all()  # from tick to tick: metres on the map's scale
    assert not ink[bar.left - 1] and not ink[bar.left + bar.length + 1]
    assert bar.y > _TOP + grid.height * px + 4  # under the map, not on it
    label = picture[bar.y - 6 : bar.y + 7, bar.left + bar.length + 4 : bar.left + bar.length + 30]
    assert (label.max(axis=2) < 100).any()  # its label ("5 m") is written next to it


def test_the_legend_shows_the_maps_own_marks_beside_nothing_of_the_map(tmp_path):
    grid, config = EMPTY, SimConfig()
    nobody = np.zeros((0, 2))
    empty = picture_of(tmp_path, grid, config, [Frame(0.0, nobody, nobody.astype(int), nobody.astype(int))])
    entries, width, strip = _legend_layout(grid, config, 20)
    assert empty.shape[:2] == (_TOP + 200 + strip, width) and width > 200  # widened so every label fits
    colours = set(map(tuple, empty[_TOP : _TOP + 200, :200].reshape(-1, 3)))
    assert colours == {(245, 245, 240), (225, 225, 218)}  # the map: free cells and their outlines, no legend on it
    assert (empty[_TOP + 200 :].max(axis=2) < 100).any() and (empty[_TOP + 200 :, -4:] == 255).all()  # text, none cut off

    # vehicle 0 drove from (9, 0) to (9, 5), heads for (9, 8); its goal is (0, 9)
    path = centres([[9, 0], [9, 5]], config)
    frames = [Frame(float(t), path[t : t + 1], np.array([[9, 8]]), np.array([[0, 9]])) for t in (0, 1)]
    picture = picture_of(tmp_path, grid, config, frames)
    mine = np.all(picture == _PALETTE[0], axis=2)
    grey = np.all(picture == _WAYPOINT_LINE, axis=2)
    mark = {kind: (x, y, size) for kind, x, y, size, _ in entries}
    x, y, _ = mark["goal"]
    assert mine[y - 10 : y + 10, x : x + 20].any()
    assert (mine[y - 10 : y + 10, x : x + 20] == mine[_TOP : _TOP + 20, 180:200]).all()  # the goal's square
    x, y, size = mark["vehicle"]
    on_map = mine[_TOP + 200 - 18 : _TOP + 200 - 1, 111:120]  # the disc's half away from its trail
    assert on_map.any() and (mine[y - 8 : y + 9, x + size // 2 + 1 : x + size // 2 + 10] == on_map).all()
    x, y, size = mark["trail"]
    start = mine[_TOP + 190 - 3 : _TOP + 190 + 4, 10 - 3 : 10 + 1]  # the start dot and the trail leaving it
    assert start.any() and (mine[y - 3 : y + 4, x + 2 - 3 : x + 2 + 1] == start).all()
    assert mine[y - 4 : y + 5, x + size // 2].sum() == mine[_TOP + 186 : _TOP + 195, 50].sum() > 0  # as thick
    x, y, size = mark["waypoint"]
    assert grey[y - 4 : y + 5, x + size // 2].sum() == grey[_TOP + 186 : _TOP + 195, 140].sum() == 1


def test_a_gif_keeps_the_legend_and_the_map_still_while_the_vehicles_move(tmp_path):
    grid, config = EMPTY, SimConfig()
    path = centres([[9, 0], [9, 1], [9, 2], [9, 3]], config)
    frames = [Frame(float(t), path[t : t + 1], np.array([[9, 3]]), np.array([[9, 3]])) for t in range(4)]
    gif = Image.open(render(tmp_path / "run.gif", grid, config, frames))
    assert gif.n_frames == 4
    pictures = []
    for k in range(4):
        gif.seek(k)
        pictures.append(np.asarray(gif.convert("RGB")))
    strip = slice(_TOP + 200, None)
    assert all((p[strip] == pictures[0][strip]).all() for p in pictures)  # one palette: the legend never flickers
    assert (pictures[0][strip] == _INK).all(axis=2).any()  # and it is there
    assert (pictures[0][_TOP : _TOP + 160] == pictures[3][_TOP : _TOP + 160]).all()  # the map away from the vehicle
    assert not (pictures[0][_TOP + 180 : _TOP + 200] == pictures[3][_TOP + 180 : _TOP + 200]).all()  # the vehicle moved


def _cielab(rgb) -> np.ndarray:
    """sRGB (0..255) to CIELAB (D65)."""
    c = np.asarray(rgb, dtype=float) / 255
    c = np.where(c > 0.04045, ((c + 0.055) / 1.055) ** 2.4, c / 12.92)
    xyz = c @ np.array([[0.4124, 0.3576, 0.1805], [0.2126, 0.7152, 0.0722], [0.0193, 0.1192, 0.9505]]).T / [0.95047, 1.0, 1.08883]
    f = np.where(xyz > (6 / 29) ** 3, np.cbrt(xyz), xyz / (3 * (6 / 29) ** 2) + 4 / 29)
    return np.stack([116 * f[..., 1] - 16, 500 * (f[..., 0] - f[..., 1]), 200 * (f[..., 1] - f[..., 2])], axis=-1)


def test_no_two_vehicles_nor_a_vehicle_and_the_map_share_nearly_one_colour():
    """The 16 vehicles of the warehouse run (and up to 20) in colours far apart (CIE76 distance; about 2.3 is
    the least a person sees, the palette before had two pinks at 7 and a grey like the waypoint line)."""
    from fleet_sim.render import _FREE, _GRID, _OBSTACLE, _PAPER

    vehicles = _cielab(_PALETTE)
    assert len(_PALETTE) >= 16
    apart = np.linalg.norm(vehicles[:, None] - vehicles[None], axis=-1) + np.eye(len(_PALETTE)) * 1e9
    assert apart.min() >= 30
    scene = _cielab([_FREE, _GRID, _OBSTACLE, _PAPER, _INK, _WAYPOINT_LINE])
    assert np.linalg.norm(vehicles[:, None] - scene[None], axis=-1).min() >= 30


def test_the_pictures_text_is_large_enough_to_read(tmp_path):
    """The title above the map and the labels of the legend, measured in the picture: the title's ink 15 pixels
    tall or more, the labels' 11 to 15 or more (they were 10, and 9 to 12)."""
    from fleet_sim.render import _FONT
    config, corner = SimConfig(), np.array([[9, 9]])
    frames = [Frame(0.0, centres(corner, config), corner, corner)]
    picture = np.asarray(Image.open(render(tmp_path / "last.png", EMPTY, config, frames, "empty-10 seed 0")).convert("RGB"))
    title = np.flatnonzero((picture[:_TOP].max(axis=2) < 100).any(axis=1))
    assert title.max() - title.min() + 1 >= 15
    assert (picture[:_TOP].max(axis=2) < 100).any(axis=0)[-12:].sum() == 0  # the whole title fits: nothing cut at the right
    heights = []
    for _, x, y, mark, label in _legend_layout(EMPTY, config, 20)[0]:
        left = x + mark + 4
        ink = np.flatnonzero((picture[y - 15 : y + 16, left : left + int(_FONT.getlength(label)) + 4].max(axis=2) < 100).any(axis=1))
        heights.append(ink.max() - ink.min() + 1)
    assert min(heights) >= 11 and max(heights) >= 15, heights


# ---------------------------------------------------------------------------- the command line
def test_cli_json_and_exit_codes(tmp_path, capsys):
    assert main(["run", "--map", "empty-10", "--vehicles", "4", "--seed", "3", "--json", "--headless"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["validation_passed"] and report["all_arrived"] and report["contacts_vehicle_vehicle"] == 0
    assert report["vehicles"] == 4 and report["planner_steps"] >= 1
    assert report["goals_reached"] == report["arrived"] == 4  # one-shot: every vehicle reached its one goal

    assert main(["run", "--map", "empty-10", "--vehicles", "4", "--time-limit", "1", "--json"]) == 1
    assert "at the 1 s limit" in json.loads(capsys.readouterr().out)["failures"][0]

    assert main(["run", "--map", "empty-10", "--vehicles", "3", "--runs", "2", "--json"]) == 0
    both = json.loads(capsys.readouterr().out)
    assert both["validation_passed"] and [r["seed"] for r in both["runs"]] == [0, 1]

    assert main(["run", "--map", "empty-10", "--vehicles", "6", "--seed", "2", "--tie-break", "pibt", "--json"]) == 0
    assert "tie-break pibt" in json.loads(capsys.readouterr().out)["planner"]

    png = tmp_path / "last.png"
    assert main(["run", "--map", "empty-10", "--vehicles", "3", "--render", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    out = capsys.readouterr().out
    assert "PASSED" in out and out.endswith(f"fleet-sim: wrote {png}\n")  # as the other tools say what they wrote


def test_render_says_what_it_wrote_and_which_folder_it_made(tmp_path, capsys):
    gif = tmp_path / "new" / "runs" / "run.gif"
    assert main(["run", "--map", "empty-10", "--vehicles", "2", "--render", str(gif), "--json"]) == 0
    captured = capsys.readouterr()
    assert gif.is_file() and json.loads(captured.out)["validation_passed"]  # stdout stays the JSON
    assert captured.err.splitlines()[-1] == f"fleet-sim: wrote {gif} (created the folder {gif.parent})"


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--map", "nowhere"], "unknown built-in map"),
        (["--map", "empty-10", "--vehicles", "101"], "do not fit"),
        (["--radius", "0.49"], "does not fit a 1.0 m cell"),
        (["--max-speed", "0"], "max_speed"),
        (["--render", "out.mp4"], ".gif or .png"),
        (["--planner", "zenoh", "--greedy"], "drop --greedy"),
        (["--stop", "-1:1:1"], "Stop.vehicle must be a vehicle index >= 0"),
        (["--seed", str(2**64)], "seed must be an integer in 0..2**64-1"),
        (["--model", "~/no-such-model"], "a model package is a folder"),
        (["--map", "broken.map"], "not a text map file"),
    ],
)
def test_cli_bad_input_is_a_clear_error(argv, message, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "broken.map").write_bytes(b"type octile\nheight 1\nwidth 2\nmap\n\xff.\n")
    if argv[0] == "--stop":
        with pytest.raises(SystemExit) as raised:
            main(["run", *argv])
        assert raised.value.code == 2 and message in capsys.readouterr().err
        return
    assert main(["run", *argv]) == 2
    assert message in capsys.readouterr().err


@pytest.mark.parametrize("tie_break", ["value", "pibt", "lacam"])
def test_zenoh_agents_drive_the_vehicles_like_the_in_process_planner(tie_break):
    pytest.importorskip("zenoh")
    from fleet_sim.planners import ZenohPlanner

    grid = GridMap.builtin("empty-10")
    instance = random_instance_on(grid, 6, seed=7)
    config = SimConfig(time_limit=90.0)
    inprocess = RecordingPlanner(InProcessPlanner(grid, seed=7, tie_break=tie_break))
    in_report = FleetSim(grid, instance.starts, instance.goals, inprocess, config, seed=7).run()
    planner = RecordingPlanner(ZenohPlanner(grid, "empty-10", instance.starts, seed=7, fleet=f"simtest{tie_break}", tie_break=tie_break))
    try:
        report = FleetSim(grid, instance.starts, instance.goals, planner, config, seed=7).run()
    finally:
        planner.close()
    assert report.planner.startswith("zenoh") and f"tie-break {tie_break}" in report.planner
    assert report.contacts_vehicle_vehicle == report.contacts_vehicle_wall == report.planner_faults == 0
    assert planner.answers == inprocess.answers  # the agents went where Planner sends them, step for step
    assert (report.planner_steps, report.arrived, report.simulated_s) == (in_report.planner_steps, in_report.arrived, in_report.simulated_s)


def test_cli_runs_movingai_map_and_scenario_files(tmp_path, capsys):
    instance = random_instance_on(GridMap.builtin("empty-10"), 5, seed=4)
    map_path, scen_path = instance.save(tmp_path / "case")
    code = main(["run", "--map", str(map_path), "--scen", str(scen_path), "--vehicles", "3", "--json", "--time-limit", "300"])
    report = json.loads(capsys.readouterr().out)
    assert code == (0 if report["validation_passed"] else 1)
    assert report["vehicles"] == 3 and report["contacts_vehicle_vehicle"] == 0
    assert main(["run", "--map", str(map_path), "--vehicles", "4", "--json", "--time-limit", "300"]) in (0, 1)  # random goals on the file's map
    assert json.loads(capsys.readouterr().out)["vehicles"] == 4


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--seed", "-1"], "--seed -1: seed must be an integer in 0..2**64-1"),
        (["--seed", str(2**64 - 1), "--runs", "2"], f"--seed {2**64 - 1} with --runs 2: seed must be an integer in 0..2**64-1"),
        (["--map", "random", "--size", "100000"], "--size 100000: the side of a random world must be in 2..1024"),
        (["--map", "random", "--size", "1"], "--size 1: the side of a random world must be in 2..1024"),
        (["--dt", "1e-7"], "SimConfig.dt must be in 0.001..0.05 s"),
        (["--dt", "0.06"], "SimConfig.dt must be in 0.001..0.05 s"),
        (["--time-limit", "1e300"], "SimConfig.time_limit must be at most 86400 s"),
        (["--time-limit", "nan"], "SimConfig.time_limit must be a finite number > 0"),
    ],
)
def test_cli_numbers_out_of_their_range_are_a_clear_error_at_once(argv, message, capsys):
    """Each of these was a traceback (a negative seed), the machine's memory (a side of 100000) or a run
    that never ends (a step of 1e-7 s, a lifelong run to 1e300 s)."""
    assert main(["run", "--no-progress", "--lifelong", *argv]) == 2
    assert message in capsys.readouterr().err


def test_the_cli_help_says_the_ranges(capsys):
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for words in ("0..2**64-1", "2..1024", "0.001..0.05", "at most 86400"):
        assert words in text, words


def test_a_fleet_sim_seed_must_be_a_64_bit_word():
    with pytest.raises(FleetSimError, match="FleetSim seed must be an integer in 0..2\\*\\*64-1, got -1"):
        FleetSim(EMPTY, np.array([(0, 0)]), np.array([(1, 1)]), ReplayPlanner([]), seed=-1)
