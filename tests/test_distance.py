"""Distance fields (DistanceCache, bfs_fields, path_length_avoiding) against a plain-Python BFS, and the
blocking counts of the reward built on them."""

from __future__ import annotations

from collections import deque

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from scrimp_runtime.world.distance import UNREACHABLE, DistanceCache, FreeCellGraph, bfs_fields, lengths_avoiding, path_length_avoiding
from scrimp_runtime.errors import ScrimpError
from scrimp_runtime.world.grid import GridMap
from scrimp_runtime.world.rewards import blocking_counts
from scrimp_runtime.world import distance as distance_module

needs_compiled = pytest.mark.skipif(distance_module._bfs is None, reason="the compiled searches were not built here")

MOVES = ((-1, 0), (1, 0), (0, -1), (0, 1))
BIG = int(UNREACHABLE)


def ref_field(obstacles: np.ndarray, goal, removed=None) -> np.ndarray:
    """Plain deque BFS from ``goal``; UNREACHABLE on obstacles, cut-off cells and the ``removed`` cell."""
    height, width = obstacles.shape
    out = np.full((height, width), BIG, dtype=np.int64)
    goal = (int(goal[0]), int(goal[1]))
    out[goal] = 0
    queue = deque([goal])
    while queue:
        r, c = queue.popleft()
        for dr, dc in MOVES:
            nr, nc = r + dr, c + dc
            if (
                0 <= nr < height
                and 0 <= nc < width
                and not obstacles[nr, nc]
                and (nr, nc) != removed
                and out[nr, nc] == BIG
            ):
                out[nr, nc] = out[r, c] + 1
                queue.append((nr, nc))
    return out


def random_map(rng: np.random.Generator, height: int, width: int, density: float) -> np.ndarray:
    return rng.random((height, width)) < density


def free_cells(obstacles: np.ndarray) -> np.ndarray:
    return np.argwhere(~obstacles)


def stored(cache: DistanceCache, slot) -> np.ndarray:
    """Every cell's distance to the goal of ``slot``, read through ``at`` (independent of ``field``)."""
    rows, cols = np.indices(cache.grid.shape)
    return cache.at(slot, rows, cols)


def field_of(cache: DistanceCache, goal) -> np.ndarray:
    """One goal's field through ``slots`` and ``at`` (independent of ``DistanceCache.field``)."""
    return stored(cache, cache.slots(np.asarray(goal).reshape(1, 2))[0])


# ----------------------------------------------------------------------------- fields
def test_unreachable_constant():
    assert UNREACHABLE == np.iinfo(np.int32).max
    assert UNREACHABLE.dtype == np.int32


def test_field_on_a_hand_made_map_with_a_pocket():
    grid = GridMap.from_text("..@.\n.@@.\n....\n@@@@\n..@.")
    cache = DistanceCache(grid)
    X = BIG
    expected = np.array(
        [
            [0, 1, X, 7],
            [1, X, X, 6],
            [2, 3, 4, 5],
            [X, X, X, X],
            [X, X, X, X],  # the bottom row is cut off
        ]
    )
    np.testing.assert_array_equal(field_of(cache, (0, 0)), expected)
    assert field_of(cache, (0, 0)).dtype == np.int32
    # field() of a cached goal: same values, read-only view
    np.testing.assert_array_equal(cache.field((0, 0)), expected)
    with pytest.raises(ValueError):
        cache.field((0, 0))[2, 2] = 0
    # the pocket's own field: everything outside the pocket is unreachable
    pocket = field_of(cache, (4, 0))
    np.testing.assert_array_equal(pocket[4], [0, 1, X, X])
    assert np.all(pocket[:4] == X)


@pytest.mark.parametrize("seed", range(12))
def test_fields_equal_reference_bfs_on_random_maps(seed):
    rng = np.random.default_rng(seed)
    height, width = int(rng.integers(2, 25)), int(rng.integers(2, 25))
    obstacles = random_map(rng, height, width, float(rng.uniform(0.1, 0.5)))  # up to 0.5: many pockets
    free = free_cells(obstacles)
    if not len(free):
        pytest.skip("no free cell")
    grid = GridMap(obstacles)
    cache = DistanceCache(grid)
    goals = free[rng.integers(0, len(free), size=min(40, len(free)))]
    slots = cache.slots(goals)
    assert slots.shape == (len(goals),)
    for goal, slot in zip(goals, slots):
        expected = ref_field(obstacles, goal)
        np.testing.assert_array_equal(stored(cache, slot), expected)
        np.testing.assert_array_equal(cache.field(goal), expected)
        assert np.all(stored(cache, slot)[obstacles] == UNREACHABLE)
    # cells off the map, by one cell or by many, read UNREACHABLE
    rows, cols = np.indices((height + 80, width + 80)) - 40
    off = (rows < 0) | (rows >= height) | (cols < 0) | (cols >= width)
    for slot in slots:
        assert np.all(cache.at(slot, rows, cols)[off] == UNREACHABLE)


def test_cut_off_cells_are_unreachable():
    rng = np.random.default_rng(5)
    obstacles = random_map(rng, 30, 30, 0.42)
    grid = GridMap(obstacles)
    labels = grid.components()
    assert labels.max() >= 3, "test map should have several components"
    cache = DistanceCache(grid)
    free = free_cells(obstacles)
    goals = free[rng.choice(len(free), size=20, replace=False)]
    for goal in goals:
        field = field_of(cache, goal)
        same = labels == labels[tuple(goal)]
        assert np.all(field[~same] == UNREACHABLE)
        assert np.all(field[same] < UNREACHABLE)
        np.testing.assert_array_equal(field, ref_field(obstacles, goal))


def test_distances_per_pair():
    grid = GridMap.from_text("....\n.@@.\n....")
    cache = DistanceCache(grid)
    goals = np.array([[0, 0], [2, 3], [0, 0]])
    cells = np.array([[2, 3], [0, 0], [1, 0]])
    np.testing.assert_array_equal(cache.distances(goals, cells), [5, 5, 1])


# regression: field() used to read self.fields (a view of the old store) before slots() grew the store,
# raising IndexError for every uncached goal that needed a larger store (always on a fresh cache)
def test_field_of_an_uncached_goal_on_a_fresh_cache():
    grid = GridMap.from_text("...\n.@.")
    cache = DistanceCache(grid)
    np.testing.assert_array_equal(cache.field((0, 0)), [[0, 1, 2], [1, BIG, 3]])
    np.testing.assert_array_equal(cache.field((1, 2)), [[3, 2, 1], [4, BIG, 0]])  # store grows again
    assert cache.computed == 2


# ----------------------------------------------------------------------------- caching
def test_goal_is_computed_once():
    grid = GridMap.from_text(".....\n.@.@.\n.....")
    cache = DistanceCache(grid)
    first = cache.slots(np.array([[0, 0]]))
    assert cache.computed == 1 and len(cache) == 1
    again = cache.slots(np.array([[0, 0]]))
    assert cache.computed == 1 and len(cache) == 1
    assert again[0] == first[0]
    cache.field((0, 0))
    cache.distances(np.array([[0, 0]]), np.array([[2, 4]]))
    assert cache.computed == 1


def test_batched_request_with_duplicates_computes_only_missing_distinct_goals():
    grid = GridMap.from_text("\n".join(["......"] * 5))
    cache = DistanceCache(grid)
    cache.slots(np.array([[0, 0]]))
    assert cache.computed == 1
    # 5 distinct goals, one of them cached, plus 2 duplicates (7 entries)
    goals = np.array([[0, 0], [1, 1], [2, 2], [3, 3], [4, 4], [1, 1], [3, 3]])
    slots = cache.slots(goals)
    assert cache.computed == 1 + 4
    assert len(cache) == 5
    assert slots[1] == slots[5] and slots[3] == slots[6]
    assert len(set(slots.tolist())) == 5
    for goal, slot in zip(goals, slots):
        np.testing.assert_array_equal(stored(cache, slot), ref_field(grid.obstacles, goal))


def test_max_fields_bound_one_goal_at_a_time():
    rng = np.random.default_rng(3)
    obstacles = random_map(rng, 15, 15, 0.3)
    grid = GridMap(obstacles)
    cache = DistanceCache(grid, max_fields=3)
    free = free_cells(obstacles)
    goals = free[rng.choice(len(free), size=12, replace=False)]
    for k, goal in enumerate(goals):
        slot = cache.slots(goal.reshape(1, 2))[0]
        assert len(cache) <= 3
        np.testing.assert_array_equal(stored(cache, slot), ref_field(obstacles, goal))
        np.testing.assert_array_equal(cache.field(goal), ref_field(obstacles, goal))
        np.testing.assert_array_equal(cache.distances(goal.reshape(1, 2), free[:5]), ref_field(obstacles, goal)[free[:5, 0], free[:5, 1]])
    assert cache.computed == 12
    # revisit everything in random order: values stay right, bound holds
    for goal in goals[rng.permutation(len(goals))]:
        np.testing.assert_array_equal(cache.field(goal), ref_field(obstacles, goal))
        assert len(cache) <= 3


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**31), st.integers(1, 5), st.booleans())
def test_remembered_slots_always_name_their_goals_across_renumbering(seed, max_fields, tiled):
    """``slots`` remembers the answers for recent goal arrays; whatever the requests (repeated, new,
    more than ``max_fields``, so that slots are dropped and renumbered) every answer names its goals'
    slots now, reads their fields, and a caller changing an answer changes no later one."""
    rng = np.random.default_rng(seed)
    obstacles = random_map(rng, 40, 40, 0.2)
    grid = GridMap(obstacles)
    whole = distance_module.FULL_FIELD_CELLS
    distance_module.FULL_FIELD_CELLS = 16 if tiled else whole  # the tiled layout of large maps, on a small one
    try:
        cache = DistanceCache(grid, max_fields=max_fields)
    finally:
        distance_module.FULL_FIELD_CELLS = whole
    assert cache._lazy == (tiled and distance_module._bfs is not None)
    free = free_cells(obstacles)
    arrays = [free[rng.choice(len(free), size=int(rng.integers(1, 4)))] for _ in range(6)]
    for _ in range(30):
        goals = arrays[int(rng.integers(len(arrays)))]
        slots = cache.slots(goals)
        np.testing.assert_array_equal(cache._goal_of[slots], goals[:, 0] * grid.width + goals[:, 1])
        k = int(rng.integers(len(goals)))
        np.testing.assert_array_equal(cache.at(slots[k], free[:, 0], free[:, 1]), ref_field(obstacles, goals[k])[free[:, 0], free[:, 1]])
        slots[:] = -7  # the caller's own copy


def test_max_fields_a_request_larger_than_the_bound_is_still_served():
    grid = GridMap.from_text("\n".join(["....."] * 4))
    cache = DistanceCache(grid, max_fields=2)
    goals = np.array([[0, 0], [1, 1], [2, 2], [3, 3]])
    slots = cache.slots(goals)
    for goal, slot in zip(goals, slots):
        np.testing.assert_array_equal(stored(cache, slot), ref_field(grid.obstacles, goal))


def test_max_fields_must_be_positive():
    grid = GridMap.from_text("...")
    with pytest.raises(ValueError):
        DistanceCache(grid, max_fields=0)
    for bad in (0, -5, 2.5, True, "1GB"):
        with pytest.raises(ScrimpError, match="max_bytes"):
            DistanceCache(grid, max_bytes=bad)


def test_the_memory_bound_holds_through_lifelong_goal_changes():
    """Bounded by bytes: ever new goals (a lifelong run) never make the store hold more than the bound,
    the values stay exact, and one request larger than the bound is still served."""
    rng = np.random.default_rng(5)
    obstacles = random_map(rng, 20, 20, 0.2)
    grid = GridMap(obstacles)
    probe = DistanceCache(grid, padding=2)
    probe.slots(free_cells(obstacles)[:1])
    bound = probe.nbytes + 6 * probe.field_bytes  # one field, its tables and scratch, and room for six more
    cache = DistanceCache(grid, padding=2, max_bytes=bound)
    free = free_cells(obstacles)
    for _ in range(40):
        goals = free[rng.choice(len(free), size=3, replace=False)]
        slots = cache.slots(goals)
        assert cache.nbytes <= bound and cache.held_bytes <= 7 * probe.field_bytes
        for goal, slot in zip(goals, slots):
            np.testing.assert_array_equal(stored(cache, slot), ref_field(obstacles, goal))
    many = free[:14]
    slots = cache.slots(many)  # fourteen goals at once: served past the bound
    assert cache.nbytes > bound
    for goal, slot in zip(many, slots):
        np.testing.assert_array_equal(stored(cache, slot), ref_field(obstacles, goal))
    cache.clear()  # gives the memory back
    assert len(cache) == 0 and cache.tiles_held == 0 and cache.nbytes < probe.nbytes
    np.testing.assert_array_equal(cache.field(tuple(free[3])), ref_field(obstacles, free[3]))


def test_whole_fields_searched_into_scattered_pool_tiles_are_exact():
    """The searches of one request write straight into the pool: when the request's tiles are not one run in
    order (tiles given back), its fields land in several runs, each exact."""
    rng = np.random.default_rng(11)
    obstacles = random_map(rng, 16, 16, 0.2)
    grid = GridMap(obstacles)
    probe = DistanceCache(grid, padding=2)
    probe.slots(free_cells(obstacles)[:1])
    cache = DistanceCache(grid, padding=2, max_bytes=probe.nbytes + 5 * probe.field_bytes)  # room for six fields
    free = free_cells(obstacles)
    for k in range(6):
        cache.slots(free[k : k + 1])  # one at a time: pool tiles 2..7 in order
    cache.slots(free[[1, 3, 5]])  # read last: 0, 2 and 4 are the oldest
    goals = free[6:9]
    slots = cache.slots(goals)  # three new fields take tiles given back, not one run in order
    tiles = np.concatenate([cache._owned[int(slot)] for slot in slots])
    assert len(tiles) == 3 and (np.diff(tiles) != 1).any()
    for goal, slot in zip(goals, slots):
        np.testing.assert_array_equal(stored(cache, slot), ref_field(obstacles, goal))
    for goal in free[[1, 3, 5]]:
        np.testing.assert_array_equal(cache.field(tuple(goal)), ref_field(obstacles, goal))


@pytest.mark.parametrize("goal", [(1, 1), (0, 2), (-1, 0), (0, -1), (3, 0), (0, 3), (100, 100)])
def test_goal_on_obstacle_or_outside_raises(goal):
    grid = GridMap.from_text("..@\n.@.\n...")
    cache = DistanceCache(grid)
    with pytest.raises(ScrimpError):
        cache.slots(np.array([goal]))
    with pytest.raises(ScrimpError):
        cache.slots(np.array([[0, 0], goal]))  # also in a batch with a good goal
    with pytest.raises(ScrimpError):
        cache.field(goal)


def test_reads_far_off_the_map_and_reads_of_many_shapes():
    rng = np.random.default_rng(11)
    obstacles = random_map(rng, 9, 13, 0.3)
    grid = GridMap(obstacles)
    cache = DistanceCache(grid, padding=2)
    free = free_cells(obstacles)
    goals = free[:6]
    slots = cache.slots(goals)
    computed = cache.computed
    far = cache.at(slots[:, None], np.array([-1000, -33, -32, -1, 9, 41, 10**6]), 0)
    assert far.shape == (6, 7) and np.all(far == UNREACHABLE)
    np.testing.assert_array_equal(cache.slots(goals), slots)
    assert cache.computed == computed  # cached goals are not recomputed
    window = cache.at(slots[:, None, None], free[:6, 0, None, None] + np.arange(-3, 4)[None, :, None],
                      free[:6, 1, None, None] + np.arange(-3, 4)[None, None, :])
    assert window.shape == (6, 7, 7)
    for k, goal in enumerate(goals):
        expected = np.pad(ref_field(obstacles, goal), 3, constant_values=BIG)
        np.testing.assert_array_equal(window[k], expected[free[k, 0] : free[k, 0] + 7, free[k, 1] : free[k, 1] + 7])


def test_clear_forgets_fields():
    grid = GridMap.from_text("...\n...")
    cache = DistanceCache(grid)
    cache.slots(np.array([[0, 0], [1, 2]]))
    cache.clear()
    assert len(cache) == 0
    cache.slots(np.array([[0, 0]]))
    assert cache.computed == 3
    np.testing.assert_array_equal(cache.field((0, 0)), [[0, 1, 2], [1, 2, 3]])


# ----------------------------------------------------------------------------- rebase
# Two rooms walled off from each other by column 4; the right room (rows 0-4, cols 5-8) changes.
LEFT_ROOM = "....@...."
ROOM_BEFORE = [LEFT_ROOM, "....@....", "....@....", "....@....", "....@...."]
ROOM_AFTER = [LEFT_ROOM, "....@.@@.", "....@..@.", "....@@...", "....@...."]


def test_rebase_keeps_fields_outside_the_changed_region_and_recomputes_inside():
    old = GridMap.from_text("\n".join(ROOM_BEFORE))
    new = GridMap.from_text("\n".join(ROOM_AFTER))
    changed = np.zeros(old.shape, dtype=bool)
    changed[:, 5:] = True
    assert np.all(old.obstacles[~changed] == new.obstacles[~changed])
    cache = DistanceCache(old)
    left_goals = np.array([[0, 0], [4, 3], [2, 1]])
    right_goals = np.array([[0, 8], [4, 5]])
    cache.slots(np.concatenate([left_goals, right_goals]))
    assert cache.computed == 5
    cache.rebase(new, changed)
    assert cache.grid is new
    assert len(cache) == 3  # the right room's fields are dropped
    # left goals: kept (no BFS), and exact on the new map
    slots = cache.slots(left_goals)
    assert cache.computed == 5
    for goal, slot in zip(left_goals, slots):
        np.testing.assert_array_equal(stored(cache, slot), ref_field(new.obstacles, goal))
    # right goals: recomputed on the new map
    slots = cache.slots(right_goals)
    assert cache.computed == 7
    for goal, slot in zip(right_goals, slots):
        expected = ref_field(new.obstacles, goal)
        np.testing.assert_array_equal(stored(cache, slot), expected)
        assert not np.array_equal(expected, ref_field(old.obstacles, goal))  # the change mattered
    # the graph follows the new map (path searches use it)
    assert cache.graph.grid is new
    assert cache.graph.num_cells == new.num_free


def test_a_rebase_that_only_renumbers_the_slots_is_not_read_through_remembered_fields():
    """A rebase that drops no goal still renumbers the slots (in the order of the goals' cells): the
    whole fields remembered under the old numbers must not answer for the new ones."""
    old = GridMap.from_text("\n".join(ROOM_BEFORE))
    changed = np.zeros(old.shape, dtype=bool)
    changed[:, 5:] = True
    cache = DistanceCache(old)
    late, early = np.array([[4, 3]]), np.array([[0, 0]])  # slots 0 and 1, against their cells' order
    cache.slots(late), cache.slots(early)
    cache.whole_fields(cache.slots(np.concatenate([late, early])))  # remembered under slots [0, 1]
    cache.rebase(GridMap.from_text("\n".join(ROOM_AFTER)), changed)
    both = np.concatenate([early, late])
    slots = cache.slots(both)
    assert slots.tolist() == [0, 1]  # renumbered: the same slot array now names the goals the other way round
    pool, offsets, (height, width), border = cache.whole_fields(slots)
    for offset, goal in zip(offsets, both):
        field = pool[offset : offset + height * width].reshape(height, width)[border:-border, border:-border]
        np.testing.assert_array_equal(field, ref_field(cache.grid.obstacles, goal))


def test_rebase_needs_same_shape():
    cache = DistanceCache(GridMap.from_text("...\n..."))
    with pytest.raises(ValueError):
        cache.rebase(GridMap.from_text("..\n.."), np.zeros((2, 2), dtype=bool))


# ----------------------------------------------------------------------------- bfs_fields
@pytest.mark.parametrize("chunk", [1, 3, 32])
def test_bfs_fields_direct(chunk):
    rng = np.random.default_rng(21)
    inner = random_map(rng, 11, 8, 0.35)
    blocked = np.ones((13, 10), dtype=bool)
    blocked[1:-1, 1:-1] = inner
    free = np.argwhere(~blocked)
    sources = free[rng.choice(len(free), size=10, replace=False)]
    flat = sources[:, 0] * blocked.shape[1] + sources[:, 1]
    out = bfs_fields(blocked, flat, chunk=chunk)
    assert out.shape == (10, 13, 10) and out.dtype == np.int32
    for source, field in zip(sources, out):
        np.testing.assert_array_equal(field, ref_field(blocked, source))
        assert np.all(field[0] == UNREACHABLE) and np.all(field[:, -1] == UNREACHABLE)


def test_bfs_fields_hand_made():
    blocked = GridMap.from_text("@@@@@\n@...@\n@.@.@\n@@@@@").obstacles
    out = bfs_fields(blocked, np.array([1 * 5 + 1, 2 * 5 + 3]))
    X = BIG
    np.testing.assert_array_equal(out[0], [[X] * 5, [X, 0, 1, 2, X], [X, 1, X, 3, X], [X] * 5])
    np.testing.assert_array_equal(out[1], [[X] * 5, [X, 3, 2, 1, X], [X, 4, X, 0, X], [X] * 5])


# ----------------------------------------------------------------------------- path_length_avoiding
FORMS = ["python", "compiled"]


@pytest.fixture(params=FORMS)
def form(request):
    """Each path_length_avoiding test runs on both forms: the field as a list (Python A*) and as an
    array (the compiled bucket A*, where the extension is built: test_cli_and_packaging fails a
    machine with a compiler that did not build it)."""
    if request.param == "compiled" and distance_module._bfs is None:
        pytest.skip("the compiled searches were not built here")
    return request.param


def field_for(cache: DistanceCache, slot: int, form: str):
    return cache.heuristic(slot) if form == "python" else cache.heuristic_field(slot)


def search(grid: GridMap, start, goal, blocked, bound, form: str = "compiled"):
    cache = DistanceCache(grid)
    slot = int(cache.slots(np.array([goal]))[0])
    return path_length_avoiding(cache.graph, field_for(cache, slot, form), tuple(start), tuple(blocked), bound)


def gap_map(m: int) -> GridMap:
    """3 columns, m+1 rows: col 1 is a wall with gaps at row 0 and row m; cols 0 and 2 are free.

    From (0, 0) to (0, 2) the direct path (through (0, 1)) is 2 moves; with (0, 1) blocked the path goes
    down column 0, through (m, 1) and up column 2: 2m + 2 moves, a detour of 2m.
    """
    rows = [".@."] * (m + 1)
    rows[0] = "..."
    rows[m] = "..."
    return GridMap.from_text("\n".join(rows))


def test_path_length_avoiding_corridor_cut_off(form):
    corridor = GridMap.from_text(".......")
    assert search(corridor, (0, 0), (0, 6), (0, 3), bound=100, form=form) is None
    # a block off the path changes nothing
    assert search(corridor, (0, 2), (0, 6), (0, 0), bound=100, form=form) == 4
    # a block on the goal itself cuts off too
    assert search(corridor, (0, 0), (0, 6), (0, 6), bound=100, form=form) is None


@pytest.mark.parametrize("m", [1, 2, 3, 5, 7])
def test_path_length_avoiding_detour_of_exactly_k(m, form):
    grid = gap_map(m)
    length = 2
    detour = 2 * m
    # our BFS agrees on the lengths
    assert ref_field(grid.obstacles, (0, 2))[0, 0] == length
    assert ref_field(grid.obstacles, (0, 2), removed=(0, 1))[0, 0] == length + detour
    assert search(grid, (0, 0), (0, 2), (0, 1), bound=length + detour, form=form) == length + detour
    assert search(grid, (0, 0), (0, 2), (0, 1), bound=1000, form=form) == length + detour
    # bound respected: one move short of the detour -> None
    assert search(grid, (0, 0), (0, 2), (0, 1), bound=length + detour - 1, form=form) is None
    # without the block (blocked cell off every path) the direct length
    assert search(grid, (0, 0), (0, 2), (m, 1), bound=length, form=form) == length
    assert search(grid, (0, 0), (0, 2), (m, 1), bound=length - 1, form=form) is None


def test_path_length_avoiding_start_cases(form):
    grid = GridMap.from_text("...\n...")
    assert search(grid, (0, 0), (0, 0), (1, 1), bound=0, form=form) == 0  # start on goal
    assert search(grid, (0, 0), (1, 2), (0, 0), bound=10, form=form) is None  # start blocked
    assert search(grid, (0, 0), (1, 2), (1, 1), bound=-1, form=form) is None  # a bound below the distance
    cut = GridMap.from_text(".@.\n.@.")
    cache = DistanceCache(cut)
    slot = int(cache.slots(np.array([[0, 2]]))[0])
    assert path_length_avoiding(cache.graph, field_for(cache, slot, form), (0, 0), (1, 0), 50) is None  # goal unreachable


def _two_rows_to_the_corner():
    """The free-cell graph of a 2x4 map and the field of its goal (0, 3), for the compiled searches' refusals."""
    cache = DistanceCache(GridMap.from_text("....\n...."))
    return cache.graph, cache.heuristic_field(int(cache.slots(np.array([[0, 3]]))[0]))


@needs_compiled
def test_compiled_avoiding_refuses_bad_buffers():
    graph, field = _two_rows_to_the_corner()
    best, stamp, generation = graph.scratch()
    with pytest.raises(ValueError, match="heuristic must hold"):
        distance_module._bfs.avoiding(graph.neighbours, field[:-1], 0, 1, 10, best, stamp, generation)
    with pytest.raises(ValueError, match="start must be"):
        distance_module._bfs.avoiding(graph.neighbours, field, graph.num_cells, 1, 10, best, stamp, generation)
    with pytest.raises(ValueError, match="generation"):
        distance_module._bfs.avoiding(graph.neighbours, field, 0, 1, 10, best, stamp, 0)
    # a "heuristic" that is not the goal's distance field: f would jump, the search says so
    wrong = np.ascontiguousarray(field * 3, dtype=np.int32)
    with pytest.raises(ValueError, match="not the goal's distance field"):
        distance_module._bfs.avoiding(graph.neighbours, wrong, 0, 1, 100, best, stamp, generation)


@pytest.mark.parametrize("seed", range(6))
def test_path_length_avoiding_matches_bfs_on_random_maps(seed, form):
    rng = np.random.default_rng(100 + seed)
    obstacles = random_map(rng, 14, 14, 0.3)
    grid = GridMap(obstacles)
    cache = DistanceCache(grid)
    free = free_cells(obstacles)
    for _ in range(25):
        goal, start, blocked = free[rng.choice(len(free), size=3, replace=False)]
        slot = int(cache.slots(goal.reshape(1, 2))[0])
        bound = int(rng.integers(0, 40))
        got = path_length_avoiding(cache.graph, field_for(cache, slot, form), tuple(start), tuple(blocked), bound)
        true = ref_field(obstacles, goal, removed=tuple(blocked))[tuple(start)]
        expected = None if true == BIG or true > bound else int(true)
        assert got == expected


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(2, 12), st.integers(2, 12), st.floats(0.0, 0.45), st.integers(-2, 60))
def test_compiled_avoiding_equals_bfs_without_the_cell(seed, height, width, density, bound):
    """Property: for any small map, goal, start, removed cell and bound, the compiled A* returns the BFS
    length of the map without that cell when it is within the bound, else None; so does the Python A*."""
    rng = np.random.default_rng(seed)
    obstacles = random_map(rng, height, width, density)
    free = free_cells(obstacles)
    if len(free) < 3:
        return
    grid = GridMap(obstacles)
    cache = DistanceCache(grid)
    goal, start, blocked = free[rng.choice(len(free), size=3, replace=False)]
    slot = int(cache.slots(goal.reshape(1, 2))[0])
    true = ref_field(obstacles, goal, removed=tuple(blocked))[tuple(start)]
    expected = None if true == BIG or true > bound else int(true)
    for form in FORMS if distance_module._bfs is not None else FORMS[:1]:
        assert path_length_avoiding(cache.graph, field_for(cache, slot, form), tuple(start), tuple(blocked), bound) == expected, form


@needs_compiled
@pytest.mark.parametrize("seed", range(4))
def test_lengths_avoiding_in_one_call_equal_one_search_each(seed, monkeypatch):
    """``lengths_avoiding`` runs every pair in one ``_bfs.avoiding_many`` call: the lengths of one
    Python A* per pair, including starts off the graph or on the removed cell, goals cut off, bounds
    too short, and many pairs sharing few goals (so their scratch generations follow each other)."""
    rng = np.random.default_rng(300 + seed)
    obstacles = random_map(rng, 16, 16, 0.3)
    grid = GridMap(obstacles)
    cache = DistanceCache(grid)
    free = free_cells(obstacles)
    pairs = 400
    goals = free[rng.integers(0, len(free), size=5)][rng.integers(0, 5, size=pairs)]
    starts = free[rng.integers(0, len(free), size=pairs)]
    blocked = free[rng.integers(0, len(free), size=pairs)]
    blocked[:20] = starts[:20]  # standing on the removed cell
    starts[20:30] = np.argwhere(obstacles)[:10] if obstacles.sum() >= 10 else starts[20:30]  # off the graph
    bounds = rng.integers(-1, 40, size=pairs)
    slots = cache.slots(goals)
    compiled = lengths_avoiding(cache, slots, starts, blocked, bounds)
    monkeypatch.setattr(distance_module, "_bfs", None)
    python = lengths_avoiding(cache, slots, starts, blocked, bounds)
    np.testing.assert_array_equal(compiled, python)
    assert (compiled >= 0).sum() > 50 and (compiled < 0).sum() > 30  # both outcomes exercised


@needs_compiled
def test_compiled_avoiding_many_refuses_bad_buffers():
    graph, field = _two_rows_to_the_corner()
    one = np.zeros(1, np.int64)

    def call(heuristics=(field,), which=one, starts=one, blocked=one + 1, bounds=one + 10, generation=None, out=None):
        best, stamp, fresh = graph.scratch(len(which))  # a fresh generation per call, as lengths_avoiding takes
        out = np.zeros(len(which), np.int64) if out is None else out
        distance_module._bfs.avoiding_many(graph.neighbours, list(heuristics), which, starts, blocked, bounds, best, stamp,
                                           fresh if generation is None else generation, out)
        return out

    assert call().tolist() == [5]  # (0, 0) to (0, 3) with (0, 1) removed: down, right x 3, up
    assert call(bounds=one + 4).tolist() == [-1]  # past the bound
    with pytest.raises(ValueError, match="every heuristic"):
        call(heuristics=(field[:-1],))
    with pytest.raises(ValueError, match="which must index"):
        call(which=one + 1)
    with pytest.raises(ValueError, match="which must index"):
        call(starts=one + graph.num_cells + 1)
    with pytest.raises(ValueError, match="P int64"):
        call(starts=np.zeros(2, np.int64))
    with pytest.raises(ValueError, match="generation"):
        call(generation=0)
    with pytest.raises(ValueError, match="generation"):
        call(generation=2**32 - 2)
    with pytest.raises(ValueError, match="not the goal's distance field"):
        call(heuristics=(np.ascontiguousarray(field * 3, dtype=np.int32),), bounds=one + 100)
    with pytest.raises(TypeError):
        call(heuristics=(None,))


def test_free_cell_graph():
    grid = GridMap.from_text(".@\n..")
    graph = FreeCellGraph(grid)
    assert graph.num_cells == 3
    np.testing.assert_array_equal(graph.cells, [[0, 0], [1, 0], [1, 1]])
    # neighbours in action order up, down, left, right; K = 3 is the sentinel
    np.testing.assert_array_equal(graph.neighbours, [[3, 1, 3, 3], [0, 3, 3, 2], [3, 3, 1, 3]])
    assert graph.adjacency() == [[1], [0, 2], [1]]


# ----------------------------------------------------------------------------- blocking counts
def counts(grid: GridMap, positions, goals, threshold: int = 10) -> list[int]:
    positions = np.array(positions, dtype=np.int64)
    goals = np.array(goals, dtype=np.int64)
    on_goal = np.all(positions == goals, axis=1)
    return blocking_counts(DistanceCache(grid), positions, goals, on_goal, threshold).tolist()


def test_on_goal_agent_in_a_corridor_cuts_off_another():
    corridor = GridMap.from_text(".......")
    # agent 0 sits on its goal (0, 3); agent 1 must pass through it to reach (0, 6)
    assert counts(corridor, [(0, 3), (0, 0)], [(0, 3), (0, 6)]) == [1, 0]
    # two walkers cut off: count 2
    assert counts(corridor, [(0, 3), (0, 0), (0, 1)], [(0, 3), (0, 6), (0, 5)]) == [2, 0, 0]
    # a walker whose path does not cross the blocker is not blocked
    assert counts(corridor, [(0, 3), (0, 4)], [(0, 3), (0, 6)]) == [0, 0]


def test_on_goal_agent_sitting_on_another_agents_goal_cuts_it_off():
    corridor = GridMap.from_text(".......")
    assert counts(corridor, [(0, 3), (0, 0)], [(0, 3), (0, 3)]) == [1, 0]


def test_on_goal_agent_in_an_open_room_blocks_nobody():
    room = GridMap.from_text("\n".join(["....."] * 5))
    # blocker at the centre, on the straight line between a walker and its goal: detour 2
    assert counts(room, [(2, 2), (2, 0), (0, 2)], [(2, 2), (2, 4), (4, 2)]) == [0, 0, 0]


def test_agents_off_their_goal_block_nobody():
    corridor = GridMap.from_text(".......")
    # agent 0 stands in the corridor but is not on its goal
    assert counts(corridor, [(0, 3), (0, 0)], [(0, 6), (0, 6)]) == [0, 0]
    # blockers get counts, walkers always 0 even when they themselves stand in someone's way
    assert counts(corridor, [(0, 3), (0, 1), (0, 0)], [(0, 3), (0, 6), (0, 6)]) == [2, 0, 0]


@pytest.mark.parametrize("m, blocked", [(4, False), (5, False), (6, True), (8, True)])
def test_blocking_threshold_on_detour_length(m, blocked):
    # agent 0 on its goal in the gap (0, 1); agent 1 at (0, 0) heading to (0, 2): detour 2m
    grid = gap_map(m)
    direct = ref_field(grid.obstacles, (0, 2))[0, 0]
    around = ref_field(grid.obstacles, (0, 2), removed=(0, 1))[0, 0]
    assert around - direct == 2 * m
    assert (around - direct > 10) == blocked
    assert counts(grid, [(0, 1), (0, 0)], [(0, 1), (0, 2)]) == [int(blocked), 0]


def test_blocking_threshold_boundary_is_exclusive():
    # detour exactly 10 (m = 5): not blocked at threshold 10, blocked at threshold 9; detour 12 needs threshold < 12
    grid = gap_map(5)
    assert counts(grid, [(0, 1), (0, 0)], [(0, 1), (0, 2)], threshold=10) == [0, 0]
    assert counts(grid, [(0, 1), (0, 0)], [(0, 1), (0, 2)], threshold=9) == [1, 0]
    grid = gap_map(6)
    assert counts(grid, [(0, 1), (0, 0)], [(0, 1), (0, 2)], threshold=12) == [0, 0]
    assert counts(grid, [(0, 1), (0, 0)], [(0, 1), (0, 2)], threshold=11) == [1, 0]


@pytest.mark.parametrize("form", ["whole fields", "searches", "python"])
def test_blocking_counts_match_brute_force_on_random_maps(form, monkeypatch):
    """Each form: the whole compiled count on whole fields (``_bfs.blocking``), the numpy filter with
    the compiled A* per pair (``avoiding_many``), and the Python A*."""
    import scrimp_runtime.world.rewards as rewards_module

    if form != "python" and distance_module._bfs is None:
        pytest.skip("the compiled searches were not built here")
    if form == "searches":
        monkeypatch.setattr(rewards_module, "blocking_on_whole_fields", lambda *args: None)
    if form == "python":
        monkeypatch.setattr(distance_module, "_bfs", None)  # the Python A* decides every pair
    rng = np.random.default_rng(8)
    blocked = 0
    for _ in range(30):
        obstacles = random_map(rng, 12, 12, 0.35)
        grid = GridMap(obstacles)
        labels = grid.components()
        biggest = np.argmax(np.bincount(labels[labels >= 0]))
        cells = np.argwhere(labels == biggest)
        if len(cells) < 12:
            continue
        num = 10
        picks = cells[rng.choice(len(cells), size=2 * num, replace=False)]
        positions, goals = picks[:num].copy(), picks[num:].copy()
        on_goal = rng.random(num) < 0.5
        goals[on_goal] = positions[on_goal]
        threshold = int(rng.integers(0, 6))
        got = blocking_counts(DistanceCache(grid), positions, goals, on_goal, threshold)
        expected = np.zeros(num, dtype=np.int64)
        for i in np.flatnonzero(on_goal):
            for j in np.flatnonzero(~on_goal):
                before = ref_field(obstacles, goals[j])[tuple(positions[j])]
                if tuple(goals[j]) == tuple(positions[i]):
                    expected[i] += 1
                    continue
                after = ref_field(obstacles, goals[j], removed=tuple(positions[i]))[tuple(positions[j])]
                if after == BIG or after - before > threshold:
                    expected[i] += 1
        np.testing.assert_array_equal(got, expected)
        blocked += int(expected.sum())
        some = rng.choice(num, size=int(rng.integers(0, num + 1)), replace=False)  # counted for these only
        mine = blocking_counts(DistanceCache(grid), positions, goals, on_goal, threshold, of=some)
        np.testing.assert_array_equal(mine, np.where(np.isin(np.arange(num), some), expected, 0))
    assert blocked >= 20  # the maps had blocking agents to count


# ----------------------------------------------------------------------------- speed sanity
@pytest.mark.slow
def test_1024_goals_on_a_256x256_map():
    rng = np.random.default_rng(0)
    obstacles = random_map(rng, 256, 256, 0.3)
    grid = GridMap(obstacles)
    free = free_cells(obstacles)
    goals = free[rng.choice(len(free), size=1024, replace=False)]
    cache = DistanceCache(grid)
    slots = cache.slots(goals)
    assert cache.computed == 1024 and len(cache) == 1024
    for k in (0, 511, 1023):
        np.testing.assert_array_equal(stored(cache, slots[k]), ref_field(obstacles, goals[k]))


def test_padding_below_one_is_refused():
    for bad in (0, 33, 2.5, True):
        with pytest.raises(ScrimpError, match="padding must be an integer in 1..32"):
            DistanceCache(GridMap.from_text("...\n..."), padding=bad)


def test_the_compiled_blocking_count_refuses_buffers_that_do_not_fit():
    if distance_module._bfs is None:
        pytest.skip("the compiled searches were not built here")
    bfs = distance_module._bfs
    pool = np.full(2 * 25, np.iinfo(np.int32).max, dtype=np.int32)  # two 5x5 fields
    one = np.array([6], dtype=np.int64)
    counts = np.zeros(1, dtype=np.int64)
    with pytest.raises(IndexError, match="outside the pool"):
        bfs.blocking(pool, 5, 25, np.array([26], dtype=np.int64), one, one, 10, counts)  # its field runs past the pool
    with pytest.raises(IndexError, match="outside the pool"):
        bfs.blocking(pool, 5, 25, np.array([0], dtype=np.int64), np.array([25], dtype=np.int64), one, 10, counts)
    with pytest.raises(IndexError, match="blocker's cell is outside"):
        bfs.blocking(pool, 5, 25, np.array([0], dtype=np.int64), one, np.array([-1], dtype=np.int64), 10, counts)
    with pytest.raises(ValueError, match="offsets and walkers"):
        bfs.blocking(pool, 5, 25, np.array([0, 0], dtype=np.int64), one, one, 10, counts)  # two offsets, one walker
    with pytest.raises(ValueError, match="offsets and walkers"):
        bfs.blocking(pool, 5, 24, np.array([0], dtype=np.int64), one, one, 10, counts)  # not a grid of that width
    with pytest.raises(ValueError, match="offsets and walkers"):
        bfs.blocking(pool, 5, 25, np.array([0], dtype=np.int64), one, one, -1, counts)


def test_a_threshold_the_compiled_count_does_not_take_gets_the_numpy_count(monkeypatch):
    import scrimp_runtime.world.rewards as rewards_module

    grid = GridMap.from_text(".....\n.###.\n.....")
    positions, goals, on_goal = np.array([[0, 2], [0, 0]]), np.array([[0, 2], [0, 4]]), np.array([True, False])
    compiled = blocking_counts(DistanceCache(grid), positions, goals, on_goal, -1)
    monkeypatch.setattr(rewards_module, "blocking_on_whole_fields", lambda *args: None)
    np.testing.assert_array_equal(compiled, blocking_counts(DistanceCache(grid), positions, goals, on_goal, -1))
    np.testing.assert_array_equal(compiled, [1, 0])  # any detour is longer than -1 extra moves


def test_whole_fields_are_read_in_place_on_small_maps_only():
    small = DistanceCache(GridMap.from_text("....\n.@..\n...."))
    slots = small.slots(np.array([[0, 0], [2, 3]]))
    pool, offsets, (height, width), border = small.whole_fields(slots)
    for slot, offset, goal in zip(slots, offsets, [(0, 0), (2, 3)]):
        field = pool[offset : offset + height * width].reshape(height, width)[border:-border, border:-border]
        np.testing.assert_array_equal(field, small.field(goal))
    large = DistanceCache(_large_map())
    assert large.whole_fields(large.slots(np.argwhere(~large.grid.obstacles)[:2])) is None


@pytest.mark.parametrize("bound", ["bytes", "fields"])
def test_the_remembered_whole_fields_follow_every_change_of_the_cache(bound, monkeypatch):
    """``whole_fields`` remembers its answer for a slot array. Three goals read in turn, with room for
    two: each read gives back the tiles of the goal read longest ago (``bytes``), or drops that goal and
    renumbers the slots (``fields``), and must then not be served the old answer."""
    calls = {"_give_back": 0, "_compact": 0}
    for name in calls:
        def counted(self, *args, _original=getattr(DistanceCache, name), _name=name):
            calls[_name] += 1
            return _original(self, *args)
        monkeypatch.setattr(DistanceCache, name, counted)
    obstacles = random_map(np.random.default_rng(9), 14, 14, 0.2)
    grid = GridMap(obstacles)
    probe = DistanceCache(grid, padding=2)
    probe.slots(free_cells(obstacles)[:1])
    if bound == "bytes":
        cache = DistanceCache(grid, padding=2, max_bytes=probe.nbytes + probe.field_bytes)  # room for two fields
    else:
        cache = DistanceCache(grid, padding=2, max_fields=2)
    goals = free_cells(obstacles)[[0, 40, 80]]
    for turn in range(9):
        goal = goals[turn % 3 : turn % 3 + 1]
        for _ in range(2):  # the second read is the remembered one
            pool, offsets, (height, width), border = cache.whole_fields(cache.slots(goal))
            assert not offsets.flags.writeable
            field = pool[offsets[0] : offsets[0] + height * width].reshape(height, width)[border:-border, border:-border]
            np.testing.assert_array_equal(field, ref_field(obstacles, goal[0]))
    assert calls["_give_back"] >= 6 and (calls["_compact"] >= 3 if bound == "fields" else calls["_compact"] == 0)


def test_a_walker_already_cut_off_is_not_counted_as_blocked():
    # agent 1 at (0, 0) is walled off from its goal (0, 4); agent 0 sits on its goal (0, 3)
    grid = GridMap.from_text("..@..")
    cache = DistanceCache(grid)
    positions = np.array([[0, 3], [0, 0]])
    goals = np.array([[0, 3], [0, 4]])
    counts = blocking_counts(cache, positions, goals, np.array([True, False]))
    np.testing.assert_array_equal(counts, [0, 0])


# ----------------------------------------------------------------------------- large maps (searches towards the readers)


def _large_map(seed: int = 4, side: int = 300) -> GridMap:
    grid = GridMap(random_map(np.random.default_rng(seed), side, side, 0.2))
    assert grid.num_free > distance_module.FULL_FIELD_CELLS  # the partial, searched kind
    return grid


def _reference_fields(grid: GridMap, goals: np.ndarray) -> np.ndarray:
    blocked = grid.padded(1)
    sources = (goals[:, 0] + 1) * blocked.shape[1] + goals[:, 1] + 1
    return bfs_fields(blocked, sources, compiled=False)[:, 1:-1, 1:-1]


def _windows(cache: DistanceCache, slots: np.ndarray, cells: np.ndarray, radius: int = 2) -> np.ndarray:
    span = np.arange(-radius, radius + 1)
    return cache.at(slots[:, None, None], cells[:, 0, None, None] + span[None, :, None], cells[:, 1, None, None] + span[None, None, :])


def _expected_windows(fields: np.ndarray, cells: np.ndarray, radius: int = 2) -> np.ndarray:
    padded = np.pad(fields, ((0, 0), (radius, radius), (radius, radius)), constant_values=BIG)
    side = 2 * radius + 1
    return np.stack([padded[k, r : r + side, c : c + side] for k, (r, c) in enumerate(cells)])


@needs_compiled
def test_large_map_reads_are_exact_and_an_agent_on_a_shortest_path_is_seldom_searched_again():
    grid = _large_map()
    rng = np.random.default_rng(0)
    free = free_cells(grid.obstacles)
    goals, cells = free[rng.choice(len(free), 6, replace=False)], free[rng.choice(len(free), 6, replace=False)]
    fields = _reference_fields(grid, goals)
    cache = DistanceCache(grid, padding=2)
    slots = cache.slots(goals)
    assert cache.computed == 0  # nothing is searched before it is read
    np.testing.assert_array_equal(_windows(cache, slots, cells), _expected_windows(fields, cells))
    assert cache.computed == 6
    assert cache.held_bytes < 6 * cache.field_bytes // 2  # far less than six whole fields
    # each agent walks 40 moves down its goal's field, reading its window every step: the first search
    # settled what a shortest path needs, but a window cell behind a wall can lie past its margin
    moves = np.array([[-1, 0], [1, 0], [0, -1], [0, 1]])
    for _ in range(40):
        for k in range(6):
            here = fields[k][tuple(cells[k])]
            if 0 < here < BIG:
                for move in moves:
                    r, c = cells[k] + move
                    if 0 <= r < grid.height and 0 <= c < grid.width and fields[k][r, c] == here - 1:
                        cells[k] = (r, c)
                        break
        np.testing.assert_array_equal(_windows(cache, slots, cells), _expected_windows(fields, cells))
    assert cache.computed <= 6 + 2  # of 240 window reads
    # a read far from where the agents were: searched again, and exact
    far = free[rng.choice(len(free), 6, replace=False)]
    np.testing.assert_array_equal(cache.at(slots, far[:, 0], far[:, 1]), fields[np.arange(6), far[:, 0], far[:, 1]])
    np.testing.assert_array_equal(cache.field(goals[0]), fields[0])  # a whole field on demand
    fresh = DistanceCache(grid, padding=2)  # a scalar read that must search
    assert int(fresh.at(int(fresh.slots(goals[1:2])[0]), int(far[1, 0]), int(far[1, 1]))) == fields[1][tuple(far[1])]
    assert fresh.at(fresh.slots(goals[1:2]), [[-5], [grid.height]], 0).shape == (2, 1)  # off the map, no search
    np.testing.assert_array_equal(cache.distances(goals, far), fields[np.arange(6), far[:, 0], far[:, 1]])


@needs_compiled
def test_large_map_memory_stays_under_the_bound_through_lifelong_goal_changes():
    grid = _large_map(seed=6)
    rng = np.random.default_rng(1)
    free = free_cells(grid.obstacles)
    bound = 4 << 20  # 4 MiB: the scratch and room for a few hundred tiles
    cache = DistanceCache(grid, padding=2, max_bytes=bound)
    for _ in range(6):  # six rounds of 24 new goals, each read around a random cell
        goals, cells = free[rng.choice(len(free), 24, replace=False)], free[rng.choice(len(free), 24, replace=False)]
        slots = cache.slots(goals)
        got = _windows(cache, slots, cells)
        np.testing.assert_array_equal(got, _expected_windows(_reference_fields(grid, goals), cells))
        assert cache.nbytes <= bound
    assert len(cache) <= 6 * 24


@needs_compiled
def test_large_map_two_search_threads_read_the_same():
    grid = _large_map(seed=8)
    rng = np.random.default_rng(2)
    free = free_cells(grid.obstacles)
    goals, cells = free[rng.choice(len(free), 9, replace=False)], free[rng.choice(len(free), 9, replace=False)]
    one, two = DistanceCache(grid, padding=2), DistanceCache(grid, padding=2, threads=2)
    np.testing.assert_array_equal(_windows(two, two.slots(goals), cells), _windows(one, one.slots(goals), cells))
    assert two.computed == 9
    with pytest.raises(ScrimpError, match="threads"):
        DistanceCache(grid, threads=0)


@pytest.mark.parametrize("seed", range(4))
def test_the_numpy_forms_give_the_compiled_fields(seed, monkeypatch):
    """Without the extension (no compiler at install) every field is the same: the numpy BFS, batched."""
    rng = np.random.default_rng(seed)
    obstacles = random_map(rng, int(rng.integers(3, 70)), int(rng.integers(3, 70)), float(rng.uniform(0.1, 0.45)))
    free = free_cells(obstacles)
    if not len(free):
        pytest.skip("no free cell")
    grid = GridMap(obstacles)
    goals = free[rng.integers(0, len(free), size=min(12, len(free)))]
    blocked = grid.padded(1)
    sources = (goals[:, 0] + 1) * blocked.shape[1] + goals[:, 1] + 1
    np.testing.assert_array_equal(bfs_fields(blocked, sources, compiled=True), bfs_fields(blocked, sources, compiled=False))
    compiled = DistanceCache(grid)
    expected = [stored(compiled, slot) for slot in compiled.slots(goals)]
    monkeypatch.setattr(distance_module, "_bfs", None)
    plain = DistanceCache(grid)
    for slot, want, goal in zip(plain.slots(goals), expected, goals):
        np.testing.assert_array_equal(stored(plain, slot), want)
        np.testing.assert_array_equal(want, ref_field(obstacles, goal))
