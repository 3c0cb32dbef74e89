"""Instances: MovingAI .scen files, Instance.save, random instances, and bad inputs."""

from __future__ import annotations

import hashlib
from collections import Counter, deque
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from scrimp_runtime.errors import InstanceError, MapFormatError, ScrimpError
from scrimp_runtime.world.grid import GridMap, connected_components
from scrimp_runtime.world.scenario import Instance, load_instance, load_scenario, random_instance, random_instance_on

# 5 rows x 6 columns; (row, col) (1, 1), (1, 2) and (3, 3) are blocked.
MAP_TEXT = "type octile\nheight 5\nwidth 6\nmap\n......\n.@@...\n......\n...@..\n......\n"


def scen_line(sx: int, sy: int, gx: int, gy: int, length: float = 0.0, bucket: int = 0, map_name: str = "m.map") -> str:
    return f"{bucket}\t{map_name}\t6\t5\t{sx}\t{sy}\t{gx}\t{gy}\t{length:.8f}"


GOOD_LINES = [
    scen_line(0, 0, 5, 4, 9),  # start (row 0, col 0), goal (row 4, col 5)
    scen_line(4, 1, 0, 2, 5),  # start (1, 4), goal (2, 0)
    scen_line(5, 0, 2, 4, 7, bucket=1),  # start (0, 5), goal (4, 2)
    scen_line(1, 4, 3, 0, 6, bucket=1),  # start (4, 1), goal (0, 3)
]


def write_scen(folder: Path, lines: list[str], name: str = "bad.scen", header: str = "version 1", with_map: bool = True) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    if with_map:
        (folder / "m.map").write_text(MAP_TEXT)
    path = folder / name
    path.write_text("\n".join([header, *lines]) + "\n")
    return path


def bfs_distance(obstacles: np.ndarray, start, goal) -> int | None:
    """Plain 4-connected BFS distance, None when unreachable."""
    height, width = obstacles.shape
    start, goal = (int(start[0]), int(start[1])), (int(goal[0]), int(goal[1]))
    dist = {start: 0}
    queue = deque([start])
    while queue:
        cell = queue.popleft()
        if cell == goal:
            return dist[cell]
        r, c = cell
        for nr, nc in ((r - 1, c), (r + 1, c), (r, c - 1), (r, c + 1)):
            if 0 <= nr < height and 0 <= nc < width and not obstacles[nr, nc] and (nr, nc) not in dist:
                dist[(nr, nc)] = dist[cell] + 1
                queue.append((nr, nc))
    return None


def assert_valid(instance: Instance) -> None:
    obstacles = instance.grid.obstacles
    starts, goals = instance.starts, instance.goals
    n = instance.num_agents
    assert starts.shape == (n, 2) and goals.shape == (n, 2)
    assert starts.dtype == np.int64 and goals.dtype == np.int64
    assert len({tuple(s) for s in starts.tolist()}) == n, "starts not distinct"
    assert len({tuple(g) for g in goals.tolist()}) == n, "goals not distinct"
    assert not np.any(np.all(starts == goals, axis=1)), "a goal equals its own start"
    assert instance.grid.is_free(starts).all() and instance.grid.is_free(goals).all()
    labels = instance.grid.components()
    assert np.array_equal(labels[starts[:, 0], starts[:, 1]], labels[goals[:, 0], goals[:, 1]])
    for start, goal in zip(starts, goals):
        assert bfs_distance(obstacles, start, goal) is not None


# -------------------------------------------------------------------- loading scenarios
def test_load_scenario_swaps_x_y_to_row_col(tmp_path):
    path = write_scen(tmp_path, GOOD_LINES, name="good.scen")
    starts, goals = load_scenario(path, 3)
    assert starts.shape == (3, 2) and goals.shape == (3, 2)
    assert starts.dtype.kind == "i" and goals.dtype.kind == "i"
    assert starts.tolist() == [[0, 0], [1, 4], [0, 5]]
    assert goals.tolist() == [[4, 5], [2, 0], [4, 2]]


def test_load_scenario_reads_only_the_first_n_lines(tmp_path):
    path = write_scen(tmp_path, GOOD_LINES, name="good.scen")
    for n in (1, 2, 4):
        starts, goals = load_scenario(path, n)
        assert starts.shape == (n, 2) and goals.shape == (n, 2)
        assert starts.tolist() == [[0, 0], [1, 4], [0, 5], [4, 1]][:n]
        assert goals.tolist() == [[4, 5], [2, 0], [4, 2], [0, 3]][:n]


def test_load_scenario_with_explicit_grid_and_without_any_map(tmp_path):
    grid = GridMap.parse_movingai(MAP_TEXT)
    path = write_scen(tmp_path, GOOD_LINES, name="good.scen", with_map=False)
    starts, goals = load_scenario(path, 2, grid=grid)
    assert starts.tolist() == [[0, 0], [1, 4]]
    # without a map beside the file, only width and height are checked: a start on what would be an
    # obstacle of m.map loads
    on_obstacle = write_scen(tmp_path / "nomap", [scen_line(1, 1, 0, 0)], with_map=False)
    starts, goals = load_scenario(on_obstacle, 1)
    assert starts.tolist() == [[1, 1]] and goals.tolist() == [[0, 0]]


def test_load_instance_finds_map_beside_scen(tmp_path):
    path = write_scen(tmp_path, GOOD_LINES, name="good.scen")
    instance = load_instance(path, 4)
    assert instance.grid == GridMap.parse_movingai(MAP_TEXT)
    assert instance.grid.shape == (5, 6)
    assert instance.starts.tolist() == [[0, 0], [1, 4], [0, 5], [4, 1]]
    assert instance.goals.tolist() == [[4, 5], [2, 0], [4, 2], [0, 3]]
    assert instance.num_agents == 4
    assert instance.name == "m/good/4"


def test_load_instance_with_explicit_map_path(tmp_path):
    map_path = tmp_path / "elsewhere" / "other.map"
    map_path.parent.mkdir()
    map_path.write_text(MAP_TEXT)
    path = write_scen(tmp_path / "scen", GOOD_LINES, name="good.scen", with_map=False)
    instance = load_instance(path, 2, map_path=map_path)
    assert instance.grid == GridMap.parse_movingai(MAP_TEXT)
    assert instance.starts.tolist() == [[0, 0], [1, 4]]
    with pytest.raises(MapFormatError, match="cannot read map file"):
        load_instance(path, 2)  # m.map is not beside this one


# -------------------------------------------------------------------- saving
def test_instance_save_round_trips_and_writes_bfs_lengths(tmp_path):
    instance = random_instance(seed=7, num_agents=10, size=15, density=0.3)
    map_path, scen_path = instance.save(tmp_path / "out" / "inst")
    assert map_path == tmp_path / "out" / "inst.map"
    assert scen_path == tmp_path / "out" / "inst.scen"
    assert GridMap.from_movingai(map_path) == instance.grid
    loaded = load_instance(scen_path, instance.num_agents)
    assert loaded == instance
    assert np.array_equal(loaded.starts, instance.starts)
    assert np.array_equal(loaded.goals, instance.goals)
    assert loaded.grid == instance.grid

    lines = scen_path.read_text().splitlines()
    assert lines[0] == "version 1"
    assert len(lines) == 1 + instance.num_agents
    for line, start, goal in zip(lines[1:], instance.starts, instance.goals):
        fields = line.split("\t")
        assert len(fields) == 9
        assert fields[1] == "inst.map"
        assert (int(fields[2]), int(fields[3])) == (15, 15)
        # x is the column, y the row
        assert (int(fields[4]), int(fields[5])) == (int(start[1]), int(start[0]))
        assert (int(fields[6]), int(fields[7])) == (int(goal[1]), int(goal[0]))
        assert float(fields[8]) == bfs_distance(instance.grid.obstacles, start, goal)
    # no temporary files left behind
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["inst.map", "inst.scen"]


def test_instance_save_lengths_on_hand_made_map(tmp_path):
    grid = GridMap.from_text("...\n@@.\n...\n")
    instance = Instance(grid, [[0, 0], [2, 0]], [[2, 0], [2, 2]])
    _, scen_path = instance.save(tmp_path / "hand")
    lengths = [float(line.split("\t")[8]) for line in scen_path.read_text().splitlines()[1:]]
    assert lengths == [6.0, 2.0]


# -------------------------------------------------------------------- random instances
def instance_digest(instance: Instance) -> str:
    digest = hashlib.sha256()
    digest.update(np.ascontiguousarray(instance.grid.obstacles, dtype=np.uint8).tobytes())
    digest.update(np.ascontiguousarray(instance.starts, dtype="<i8").tobytes())
    digest.update(np.ascontiguousarray(instance.goals, dtype="<i8").tobytes())
    return digest.hexdigest()


def test_random_instance_golden_digest():
    # pins the bit-exact output of the keyed generator: instance sets must regenerate identically on
    # any machine and numpy version. Changing the generator on purpose means changing this digest.
    instance = random_instance(seed=12345, num_agents=8, size=20, density=0.3)
    assert instance.grid.shape == (20, 20)
    assert instance_digest(instance) == "d4eef9a9419c3e4793522c2f7f5612cda115ec1179d96f7aa9b768316e17714c"


def test_random_instance_same_seed_is_bit_identical():
    for kwargs in ({"size": 20, "density": 0.3}, {}):
        a = random_instance(seed=99, num_agents=8, **kwargs)
        b = random_instance(seed=99, num_agents=8, **kwargs)
        assert np.array_equal(a.grid.obstacles, b.grid.obstacles)
        assert np.array_equal(a.starts, b.starts)
        assert np.array_equal(a.goals, b.goals)
        assert a == b
        assert a.name == b.name
        assert a.seed == 99


def test_random_instance_different_seeds_differ():
    instances = [random_instance(seed=s, num_agents=8, size=20, density=0.3) for s in range(6)]
    digests = {instance_digest(instance) for instance in instances}
    assert len(digests) == len(instances)
    for a, b in zip(instances, instances[1:]):
        assert not np.array_equal(a.grid.obstacles, b.grid.obstacles)
        assert not np.array_equal(a.starts, b.starts)


@pytest.mark.parametrize("seed", range(12))
def test_random_instance_is_valid(seed):
    instance = random_instance(seed=seed, num_agents=8)
    assert instance.num_agents == 8
    assert_valid(instance)


def test_random_instance_valid_when_dense_and_crowded():
    for seed in range(5):
        instance = random_instance(seed=seed, num_agents=30, size=10, density=0.45)
        assert_valid(instance)


def test_random_instance_density_near_requested():
    instance = random_instance(seed=3, num_agents=8, size=100, density=0.3)
    assert instance.grid.shape == (100, 100)
    assert abs(instance.grid.obstacles.mean() - 0.3) < 0.02
    empty = random_instance(seed=3, num_agents=8, size=12, density=0.0)
    assert not empty.grid.obstacles.any()


def test_random_instance_sides_follow_paper_distribution():
    sides = []
    for seed in range(400):
        instance = random_instance(seed=seed, num_agents=8)
        assert instance.grid.height == instance.grid.width
        sides.append(instance.grid.height)
    counts = Counter(sides)
    assert set(counts) <= {10, 25, 40}
    assert set(counts) == {10, 25, 40}
    assert 0.4 < counts[10] / 400 < 0.6
    assert 0.17 < counts[25] / 400 < 0.33
    assert 0.17 < counts[40] / 400 < 0.33


def test_random_instance_on_warehouse_is_valid_and_deterministic():
    warehouse = GridMap.builtin("warehouse")
    instance = random_instance_on(warehouse, 16, seed=5)
    assert instance.grid == warehouse
    assert instance.num_agents == 16
    assert_valid(instance)
    again = random_instance_on(warehouse, 16, seed=5)
    assert np.array_equal(again.starts, instance.starts) and np.array_equal(again.goals, instance.goals)
    other = random_instance_on(warehouse, 16, seed=6)
    assert not np.array_equal(other.starts, instance.starts)


def test_random_instance_too_many_agents_raises():
    with pytest.raises(InstanceError) as info:
        random_instance(seed=1, num_agents=10, size=3, density=0.0, max_attempts=5)
    assert "could not place 10 agents after 5 draws" in str(info.value)
    with pytest.raises(InstanceError, match="cannot place 30 agents"):
        random_instance_on(GridMap.from_text("....\n@@@@\n....\n"), 30, seed=0)


def test_random_instance_rejects_bad_arguments():
    with pytest.raises(ScrimpError, match="seed must be an integer"):
        random_instance(seed=1.5)
    with pytest.raises(ScrimpError, match="num_agents must be a positive integer, got 0"):
        random_instance(seed=1, num_agents=0)
    with pytest.raises(ScrimpError, match="size must be an integer >= 2, got 1"):
        random_instance(seed=1, size=1)
    with pytest.raises(ScrimpError, match=r"density must be in \[0, 1\), got 1.0"):
        random_instance(seed=1, density=1.0)


# -------------------------------------------------------------------- bad scenario files
@pytest.mark.parametrize(
    ("header", "what"),
    [("version 2", "unsupported scenario version"), ("version", "unsupported scenario version"), ("vers 1", "expected a 'version 1' header"), ("bucket map", "expected a 'version 1' header")],
)
def test_bad_scen_header(tmp_path, header, what):
    path = write_scen(tmp_path, GOOD_LINES, header=header)
    with pytest.raises(MapFormatError) as info:
        load_scenario(path, 1)
    assert "bad.scen:1:" in str(info.value)
    assert what in str(info.value)


def test_empty_scen_file(tmp_path):
    path = tmp_path / "bad.scen"
    path.write_text("")
    with pytest.raises(MapFormatError, match="bad.scen:1: expected a 'version 1' header"):
        load_scenario(path, 1)


@pytest.mark.parametrize(
    ("lines", "where", "what"),
    [
        ([GOOD_LINES[0], "0\tm.map\t6\t5\t4\t1\t0\t2"], "bad.scen:3", "expected 9 fields"),
        ([GOOD_LINES[0], GOOD_LINES[1] + "\t3"], "bad.scen:3", "expected 9 fields"),
        (["0\tm.map\t6\t5\t0.5\t0\t5\t4\t9"], "bad.scen:2", "coordinates must be integers"),
        (["0\tm.map\t6\t5\t0\t0\t5\tfour\t9"], "bad.scen:2", "coordinates must be integers"),
        (["0\tm.map\t6\t5\t0\t0\t5\t4\tnine"], "bad.scen:2", "length a number"),
        ([GOOD_LINES[0], scen_line(6, 0, 0, 0)], "bad.scen:3", "start (x=6, y=0) is outside the 6x5 map"),
        ([scen_line(0, 0, 0, 5)], "bad.scen:2", "goal (x=0, y=5) is outside the 6x5 map"),
        ([scen_line(-1, 0, 0, 1)], "bad.scen:2", "start (x=-1, y=0) is outside the 6x5 map"),
        ([GOOD_LINES[0], scen_line(1, 1, 0, 1)], "bad.scen:3", "start (x=1, y=1) is on an obstacle"),
        ([scen_line(0, 0, 3, 3)], "bad.scen:2", "goal (x=3, y=3) is on an obstacle"),
        ([scen_line(0, 0, 5, 4), scen_line(4, 1, 0, 2), scen_line(0, 0, 2, 4)], "bad.scen:4", "duplicate start (x=0, y=0), also on line 2"),
        ([scen_line(0, 0, 5, 4), scen_line(4, 1, 0, 2), scen_line(5, 0, 0, 2)], "bad.scen:4", "duplicate goal (x=0, y=2), also on line 3"),
        (["0\tm.map\t7\t5\t0\t0\t5\t4\t9"], "bad.scen:2", "scenario is for a 7x5 map, the map is 6x5"),
    ],
)
def test_bad_scen_lines_name_file_and_line(tmp_path, lines, where, what):
    path = write_scen(tmp_path, lines)
    with pytest.raises(MapFormatError) as info:
        load_scenario(path, len(lines))
    message = str(info.value)
    assert f"{where}:" in message, message
    assert what in message, message


def test_scen_with_unreachable_goal_names_file_and_agent(tmp_path):
    folder = tmp_path / "walled"
    folder.mkdir()
    (folder / "m.map").write_text("type octile\nheight 5\nwidth 6\nmap\n......\n......\n@@@@@@\n......\n......\n")
    path = write_scen(folder, [scen_line(0, 0, 5, 1), scen_line(1, 0, 5, 4)], with_map=False)
    with pytest.raises(MapFormatError) as info:
        load_scenario(path, 2)
    assert str(path) in str(info.value)
    assert "agent 1: goal (4, 5) is unreachable from start (0, 1)" in str(info.value)


def test_scen_more_agents_than_lines(tmp_path):
    path = write_scen(tmp_path, GOOD_LINES)
    with pytest.raises(ScrimpError) as info:
        load_scenario(path, 5)
    assert f"{path}: 5 agents requested but the scenario has only 4" in str(info.value)


@pytest.mark.parametrize("bad", [0, -1, True, 2.0])
def test_scen_num_agents_must_be_positive_integer(tmp_path, bad):
    path = write_scen(tmp_path, GOOD_LINES)
    with pytest.raises(ScrimpError, match="num_agents must be a positive integer"):
        load_scenario(path, bad)


def test_unreadable_scen_names_file(tmp_path):
    missing = tmp_path / "missing.scen"
    with pytest.raises(MapFormatError) as info:
        load_scenario(missing, 1)
    assert f"{missing}: cannot read scenario file" in str(info.value)
    with pytest.raises(MapFormatError, match="missing.scen: cannot read scenario file: No such file"):
        load_instance(missing, 1)  # a missing file says so (not "no scenario lines")
    empty = tmp_path / "empty.scen"
    empty.write_text("version 1\n")
    with pytest.raises(MapFormatError, match="no scenario lines"):
        load_instance(empty, 1)


# -------------------------------------------------------------------- invalid instances
GRID = GridMap.from_text("..@..\n..@..\n")  # 2x5, a wall in column 2


def test_instance_valid_case_keeps_cells():
    instance = Instance(GRID, [[0, 0], [1, 3]], [[1, 1], [0, 4]])
    assert instance.starts.tolist() == [[0, 0], [1, 3]]
    assert instance.goals.tolist() == [[1, 1], [0, 4]]
    assert instance.starts.dtype == np.int64


@pytest.mark.parametrize(
    ("starts", "goals", "message"),
    [
        ([[0, 0], [1, 0]], [[0, 1], [0, 4]], "agent 1: goal (0, 4) is unreachable from start (1, 0)"),
        ([[0, 0], [0, 0]], [[0, 1], [1, 1]], "agents 0 and 1: two starts in cell (0, 0)"),
        ([[0, 0], [1, 0]], [[1, 1], [1, 1]], "agents 0 and 1: two goals in cell (1, 1)"),
        ([[0, 0], [1, 0]], [[0, 1], [0, 2]], "agent 1: goal (0, 2) is on an obstacle"),
        ([[0, 0], [1, 2]], [[0, 1], [1, 1]], "agent 1: start (1, 2) is on an obstacle"),
        ([[0, 0], [2, 0]], [[0, 1], [1, 1]], "agent 1: start (2, 0) is outside the 2x5 map"),
        ([[0, 0], [1, 0]], [[0, 1], [1, -1]], "agent 1: goal (1, -1) is outside the 2x5 map"),
        ([[0, 0]], [[0, 1], [1, 1]], "1 starts but 2 goals"),
        ([[0, 0, 0]], [[0, 1]], "starts must be an (N, 2) array"),
        ([[0.5, 0]], [[0, 1]], "starts cells must be integers"),
        ([[1e300, 0]], [[0, 1]], "starts cells must be integers in the range of int64, got 1e+300"),  # not (-9223372036854775808, 0)
        ([[0, 0]], [[0, -1e19]], "goals cells must be integers in the range of int64, got -1e+19"),
    ],
)
def test_invalid_instance_names_agent(starts, goals, message):
    with pytest.raises(InstanceError) as info:
        Instance(GRID, np.array(starts), np.array(goals))
    assert message in str(info.value)


def test_binary_map_and_scenario_files_are_one_clear_error(tmp_path):
    from scrimp_runtime import GridMap, load_instance, load_scenario
    from scrimp_runtime.errors import MapFormatError

    bad_map = tmp_path / "bad.map"
    bad_map.write_bytes(b"type octile\nheight 2\nwidth 2\nmap\n\xff\xfe\n..\n")
    bad_scen = tmp_path / "bad.scen"
    bad_scen.write_bytes("version 1\n0\tbad.map\t2\t2\t0\t0\t1\t1\t1\n".encode() + "caf\u00e9".encode("latin-1"))
    with pytest.raises(MapFormatError, match="bad.map: not a text map file"):
        GridMap.from_movingai(bad_map)
    with pytest.raises(MapFormatError, match="bad.scen: not a text scenario file"):
        load_scenario(bad_scen, 1)
    with pytest.raises(MapFormatError, match="nothere.scen: cannot read scenario file: No such file"):
        load_instance(tmp_path / "nothere.scen", 1)


def test_map_and_scenario_paths_expand_home(tmp_path, monkeypatch):
    from scrimp_runtime import load_instance, load_map, random_instance

    instance = random_instance(2, 3, 8, 0.1)
    instance.save(tmp_path / "case")
    monkeypatch.setenv("HOME", str(tmp_path))
    assert load_map("~/case.map") == instance.grid
    assert load_instance("~/case.scen", 3) == instance


def _place_agents_by_filtering(obstacles, num_agents, stream):
    """The placement rule written out plainly (the region filtered per agent): the reference."""
    labels = connected_components(obstacles)
    free = np.argwhere(labels >= 0)
    region = labels[free[:, 0], free[:, 1]]
    region_size = np.bincount(region)
    candidates = free[region_size[region] >= 2]
    if len(candidates) < num_agents:
        return None
    starts = candidates[np.argsort(stream.uniform(len(candidates)), kind="stable")[:num_agents]]
    width = obstacles.shape[1]
    taken = np.zeros(obstacles.size, dtype=bool)
    goals = np.empty_like(starts)
    draws = stream.uniform(num_agents)
    for agent, (row, col) in enumerate(starts):
        cells = free[region == labels[row, col]]
        flat = cells[:, 0] * width + cells[:, 1]
        allowed = cells[(flat != row * width + col) & ~taken[flat]]
        if not len(allowed):
            return None
        goals[agent] = allowed[min(int(draws[agent] * len(allowed)), len(allowed) - 1)]
        taken[goals[agent][0] * width + goals[agent][1]] = True
    return starts, goals


@settings(max_examples=150, deadline=None)
@given(st.integers(2, 12), st.integers(2, 12), st.floats(0.0, 0.6), st.integers(1, 40), st.integers(0, 2**40))
def test_agent_placement_is_the_plain_rule(height, width, density, agents, seed):
    """Instances (and so every seeded evaluation set) are exactly those of the plain per-agent filter."""
    from scrimp_runtime.world.scenario import _KeyedStream, _place_agents

    obstacles = np.random.default_rng(seed).random((height, width)) < density
    fast = _place_agents(GridMap(obstacles), agents, _KeyedStream(seed))
    plain = _place_agents_by_filtering(obstacles, agents, _KeyedStream(seed))
    assert (fast is None) == (plain is None)
    if fast is not None:
        assert np.array_equal(fast[0], plain[0]) and np.array_equal(fast[1], plain[1])


# -------------------------------------------------------------------- the map a scenario names
def test_a_scenario_naming_a_file_that_is_not_a_map_names_the_paths_and_quotes_none_of_it(tmp_path):
    """The map field is read from the .scen: the file it leads to was not asked for, so nothing of it is quoted."""
    secret = tmp_path / "secret.txt"
    secret.write_text("s3cret:x:0:0:s3cret:/home:/bin/sh\n")
    folder = tmp_path / "a" / "b"
    path = write_scen(folder, ["0\t../../secret.txt\t6\t5\t0\t0\t5\t4\t9"], with_map=False)
    for load in (lambda: load_instance(path, 1), lambda: load_scenario(path, 1)):
        with pytest.raises(MapFormatError) as info:
            load()
        message = str(info.value)
        assert f"{path}:2: the scenario's map '../../secret.txt' ({folder / '../../secret.txt'}) is not a MovingAI map file" in message, message
        assert "s3cret" not in message, message
    with pytest.raises(MapFormatError, match="cannot read map file: No such file"):  # what the OS says is no line of a file
        load_instance(write_scen(folder, ["0\t../../nothere.map\t6\t5\t0\t0\t5\t4\t9"], with_map=False), 1)


def test_a_scenario_for_another_map_names_both_files(tmp_path):
    path = write_scen(tmp_path, ["0\tm.map\t7\t5\t0\t0\t5\t4\t9"])
    for load, source in ((lambda: load_instance(path, 1), tmp_path / "m.map"), (lambda: load_scenario(path, 1), tmp_path / "m.map"),
                         (lambda: load_instance(path, 1, map_path=tmp_path / "m.map"), tmp_path / "m.map")):
        with pytest.raises(MapFormatError) as info:
            load()
        assert f"{path}:2: scenario is for a 7x5 map, the map is 6x5 ({source})" in str(info.value)
    with pytest.raises(MapFormatError, match=r"bad.scen:2: scenario is for a 7x5 map, the map is 6x5 \(the grid given\)"):
        load_scenario(path, 1, grid=GridMap.parse_movingai(MAP_TEXT))


@pytest.mark.parametrize(
    "line, what",
    [
        ("0\tm.map\t6\t5\t1000000000000000000000000000000\t0\t5\t4\t9", "start (x=1000000000000000000000000000000, y=0) is outside the 6x5 map"),
        ("0\tm.map\t6\t5\t0\t0\t5\t-1000000000000000000000000000000\t9", "goal (x=5, y=-1000000000000000000000000000000) is outside the 6x5 map"),
        ("0\tm.map\t1000000000000000000000000000000\t5\t0\t0\t5\t4\t9", "a map of height 5 and width 1000000000000000000000000000000"),
        ("0\tm.map\t6\t0\t0\t0\t5\t4\t9", "width and height must be >= 1, got 6x0"),
    ],
)
def test_huge_scenario_numbers_are_one_clear_error(tmp_path, line, what):
    path = write_scen(tmp_path, [line], with_map=False)
    with pytest.raises(MapFormatError) as info:
        load_scenario(path, 1)
    assert f"{path}:2: {what}" in str(info.value), str(info.value)


def test_a_scenario_file_must_be_a_regular_file(tmp_path):
    link = tmp_path / "null.scen"
    link.symlink_to("/dev/null")
    with pytest.raises(MapFormatError, match="null.scen: cannot read scenario file: /dev/null is a character device, not a regular file"):
        load_scenario(link, 1)
    with pytest.raises(MapFormatError, match="null.scen: cannot read scenario file: /dev/null is a character device"):
        load_instance(link, 1)


def test_random_instances_are_refused_over_the_map_bound_before_drawing():
    with pytest.raises(ScrimpError, match=r"size 100000: a map of height 100000 and width 100000 \(10000000000 cells\) is over the bound"):
        random_instance(seed=1, size=100000)
