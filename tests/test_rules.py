"""Joint-move rules: vertex and swap conflicts, following, rotations, bumps, the stop rule, action masks.

Conventions: cell = (row, col), row grows downward; actions 0 stay, 1 up (-1, 0), 2 down (+1, 0),
3 left (0, -1), 4 right (0, +1).
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import scrimp_runtime.world.rules as rules_module
from scrimp_runtime import (
    ACTION_DELTAS,
    ACTION_NAMES,
    NUM_ACTIONS,
    ConflictError,
    GridMap,
    ScrimpError,
    World,
    check_joint_move,
    resolve_by_stopping,
    valid_action_mask,
)
from scrimp_runtime.world.rules import OPPOSITE_ACTION, rotation_cycles, validate_actions

from .forms import reference_form

S, U, D, L, R = 0, 1, 2, 3, 4

OPEN_3X3 = GridMap.from_text("...\n...\n...")


def cells(*pairs: tuple[int, int]) -> np.ndarray:
    return np.array(pairs, dtype=np.int64).reshape(-1, 2)


def acts(*values: int) -> np.ndarray:
    return np.array(values, dtype=np.int64)


def groups_as_sets(report) -> set[frozenset[int]]:
    return {frozenset(int(a) for a in group) for group in report.vertex_groups}


def pairs_as_set(report) -> set[tuple[int, int]]:
    return {(int(i), int(j)) for i, j in report.swap_pairs}


def world(grid: GridMap, starts: np.ndarray, goals: np.ndarray | None = None) -> World:
    """A World on ``grid``; goals default to the start cells (always reachable, distinct)."""
    return World(grid, starts, starts if goals is None else goals)


# ------------------------------------------------------------------------------ the tables
def test_action_tables_follow_pogema_order():
    assert NUM_ACTIONS == 5
    assert ACTION_NAMES == ("stay", "up", "down", "left", "right")
    np.testing.assert_array_equal(ACTION_DELTAS, [[0, 0], [-1, 0], [1, 0], [0, -1], [0, 1]])
    np.testing.assert_array_equal(OPPOSITE_ACTION, [S, D, U, R, L])


# ------------------------------------------------------------------------------ swap conflicts
def test_swap_is_reported_as_a_pair_and_not_as_a_vertex_conflict():
    positions = cells((1, 0), (1, 1), (2, 2))
    report = check_joint_move(OPEN_3X3, positions, acts(R, L, S))
    np.testing.assert_array_equal(report.targets, [[1, 1], [1, 0], [2, 2]])
    np.testing.assert_array_equal(report.swap_pairs, [[0, 1]])
    np.testing.assert_array_equal(report.vertex_group, [-1, -1, -1])
    assert report.vertex_groups == []
    np.testing.assert_array_equal(report.hit_obstacle, [False, False, False])
    np.testing.assert_array_equal(report.in_conflict, [True, True, False])
    assert report.conflict_free is False


def test_swap_pair_is_ordered_low_index_first():
    # agent 0 is the one moving left, agent 2 the one moving right: the pair is still (0, 2)
    positions = cells((0, 2), (2, 2), (0, 1))
    report = check_joint_move(OPEN_3X3, positions, acts(L, S, R))
    np.testing.assert_array_equal(report.swap_pairs, [[0, 2]])


def test_vertical_swap_is_reported():
    report = check_joint_move(OPEN_3X3, cells((0, 1), (1, 1)), acts(D, U))
    np.testing.assert_array_equal(report.swap_pairs, [[0, 1]])
    assert report.vertex_groups == []


def test_world_refuses_a_swap_and_changes_nothing():
    w = world(OPEN_3X3, cells((1, 0), (1, 1)), cells((1, 1), (1, 0)))
    before = w.positions.copy()
    with pytest.raises(ConflictError, match="swap conflict of agents 0 and 1"):
        w.step([R, L])
    np.testing.assert_array_equal(w.positions, before)
    assert w.time == 0
    assert isinstance(ConflictError("x"), ScrimpError)


# ------------------------------------------------------------------------------ vertex conflicts
def test_two_agents_into_one_cell_form_one_vertex_group():
    positions = cells((0, 1), (1, 0), (2, 2))
    report = check_joint_move(OPEN_3X3, positions, acts(D, R, S))
    np.testing.assert_array_equal(report.targets, [[1, 1], [1, 1], [2, 2]])
    np.testing.assert_array_equal(report.vertex_group, [0, 0, -1])
    assert [g.tolist() for g in report.vertex_groups] == [[0, 1]]
    assert len(report.swap_pairs) == 0
    assert report.conflict_free is False


def test_four_agents_into_the_centre_form_one_group():
    positions = cells((0, 1), (1, 0), (1, 2), (2, 1))
    report = check_joint_move(OPEN_3X3, positions, acts(D, R, L, U))
    np.testing.assert_array_equal(report.vertex_group, [0, 0, 0, 0])
    assert [g.tolist() for g in report.vertex_groups] == [[0, 1, 2, 3]]


def test_two_separate_contested_cells_form_two_groups():
    grid = GridMap.from_text("....\n....\n....")
    # agents 0, 1 into (0, 1); agents 2, 3 into (2, 2); agent 4 free
    positions = cells((0, 0), (0, 2), (2, 1), (2, 3), (1, 3))
    report = check_joint_move(grid, positions, acts(R, L, R, L, S))
    assert groups_as_sets(report) == {frozenset({0, 1}), frozenset({2, 3})}
    assert sorted(set(report.vertex_group.tolist())) == [-1, 0, 1]  # dense ids
    assert report.vertex_group[4] == -1
    assert report.vertex_group[0] == report.vertex_group[1] != report.vertex_group[2] == report.vertex_group[3]


def test_moving_into_an_agent_that_stays_is_a_vertex_conflict():
    positions = cells((1, 0), (1, 1))
    report = check_joint_move(OPEN_3X3, positions, acts(R, S))
    np.testing.assert_array_equal(report.targets, [[1, 1], [1, 1]])
    np.testing.assert_array_equal(report.vertex_group, [0, 0])
    assert len(report.swap_pairs) == 0
    w = world(OPEN_3X3, positions)
    with pytest.raises(ConflictError, match=r"vertex conflict of agents \[0, 1\] in cell \(1, 1\)"):
        w.step([R, S])
    np.testing.assert_array_equal(w.positions, positions)
    assert w.time == 0


# ------------------------------------------------------------------------------ following and rotations
@pytest.mark.parametrize("length", [3, 4])
def test_train_of_agents_following_each_other_all_move(length):
    grid = GridMap.from_text(".....")
    positions = cells(*[(0, c) for c in range(length)])
    actions = np.full(length, R)
    report = check_joint_move(grid, positions, actions)
    assert report.conflict_free
    np.testing.assert_array_equal(report.targets, positions + [0, 1])
    np.testing.assert_array_equal(report.in_conflict, np.zeros(length, bool))
    w = world(grid, positions)
    outcome = w.step(actions)
    np.testing.assert_array_equal(w.positions, positions + [0, 1])
    np.testing.assert_array_equal(outcome.moved, np.ones(length, bool))
    np.testing.assert_array_equal(outcome.hit_obstacle, np.zeros(length, bool))
    assert w.time == 1


def test_train_turning_a_corner_is_allowed():
    # head goes down, the others follow along the row, into the cell ahead of them as it is vacated
    positions = cells((0, 0), (0, 1), (0, 2))
    report = check_joint_move(OPEN_3X3, positions, acts(R, R, D))
    assert report.conflict_free
    np.testing.assert_array_equal(report.targets, [[0, 1], [0, 2], [1, 2]])


def test_rotation_of_four_agents_on_a_2x2_block():
    grid = GridMap.from_text("..\n..")
    positions = cells((0, 0), (0, 1), (1, 1), (1, 0))  # clockwise order
    actions = acts(R, D, L, U)  # each into the next agent's cell
    report = check_joint_move(grid, positions, actions)
    assert report.conflict_free
    np.testing.assert_array_equal(report.vertex_group, [-1, -1, -1, -1])
    assert len(report.swap_pairs) == 0
    np.testing.assert_array_equal(report.targets, [[0, 1], [1, 1], [1, 0], [0, 0]])
    w = world(grid, positions)
    outcome = w.step(actions)
    np.testing.assert_array_equal(w.positions, [[0, 1], [1, 1], [1, 0], [0, 0]])
    np.testing.assert_array_equal(outcome.moved, [True, True, True, True])


def test_counter_clockwise_rotation_on_a_2x2_block():
    grid = GridMap.from_text("..\n..")
    positions = cells((0, 0), (1, 0), (1, 1), (0, 1))
    report = check_joint_move(grid, positions, acts(D, R, U, L))
    assert report.conflict_free
    np.testing.assert_array_equal(report.targets, [[1, 0], [1, 1], [0, 1], [0, 0]])


# ------------------------------------------------------------------------------ bumps
def test_bumps_on_all_four_edges():
    positions = cells((0, 1), (2, 1), (1, 0), (1, 2))
    actions = acts(U, D, L, R)
    report = check_joint_move(OPEN_3X3, positions, actions)
    np.testing.assert_array_equal(report.hit_obstacle, [True, True, True, True])
    np.testing.assert_array_equal(report.targets, positions)
    assert report.conflict_free
    w = world(OPEN_3X3, positions)
    outcome = w.step(actions)
    np.testing.assert_array_equal(w.positions, positions)
    np.testing.assert_array_equal(outcome.hit_obstacle, [True, True, True, True])
    np.testing.assert_array_equal(outcome.moved, [False, False, False, False])
    assert w.time == 1


@pytest.mark.parametrize(
    "start, action",
    [((0, 0), U), ((0, 0), L), ((2, 2), D), ((2, 2), R), ((0, 2), U), ((0, 2), R), ((2, 0), D), ((2, 0), L)],
)
def test_bumps_at_corners(start, action):
    report = check_joint_move(OPEN_3X3, cells(start), acts(action))
    assert report.hit_obstacle.tolist() == [True]
    assert report.targets.tolist() == [list(start)]


def test_bumps_into_obstacles_from_all_four_sides():
    grid = GridMap.from_text("...\n.@.\n...")
    positions = cells((0, 1), (1, 0), (1, 2), (2, 1))
    actions = acts(D, R, L, U)  # all into the obstacle at the centre
    report = check_joint_move(grid, positions, actions)
    np.testing.assert_array_equal(report.hit_obstacle, [True, True, True, True])
    np.testing.assert_array_equal(report.targets, positions)
    assert report.conflict_free  # the obstacle is nobody's target
    w = world(grid, positions)
    outcome = w.step(actions)
    np.testing.assert_array_equal(w.positions, positions)
    np.testing.assert_array_equal(outcome.hit_obstacle, [True, True, True, True])
    np.testing.assert_array_equal(outcome.moved, [False, False, False, False])


def test_moves_next_to_an_obstacle_do_not_bump():
    grid = GridMap.from_text("...\n.@.\n...")
    positions = cells((0, 0), (2, 2))
    report = check_joint_move(grid, positions, acts(R, U))
    np.testing.assert_array_equal(report.hit_obstacle, [False, False])
    np.testing.assert_array_equal(report.targets, [[0, 1], [1, 2]])


def test_agent_staying_on_its_goal_is_on_goal():
    w = World(OPEN_3X3, cells((1, 1), (0, 0)), cells((1, 1), (2, 2)))
    assert w.on_goal.tolist() == [True, False]
    outcome = w.step([S, S])
    assert outcome.on_goal.tolist() == [True, False]
    assert outcome.moved.tolist() == [False, False]
    assert outcome.hit_obstacle.tolist() == [False, False]
    assert w.solved is False
    w.step([S, R])
    w.step([S, R])  # agent 1: (0, 0) -> (0, 1) -> (0, 2)
    outcome = w.step([S, D])
    outcome = w.step([S, D])
    assert w.positions.tolist() == [[1, 1], [2, 2]]
    assert outcome.on_goal.tolist() == [True, True]
    assert w.solved is True
    assert w.time == 5


def test_train_whose_head_bumps_an_obstacle_makes_the_follower_run_into_it():
    grid = GridMap.from_text("...@")
    positions = cells((0, 0), (0, 1), (0, 2))  # agent 2 is the head, moving into the obstacle
    actions = acts(R, R, R)
    report = check_joint_move(grid, positions, actions)
    np.testing.assert_array_equal(report.hit_obstacle, [False, False, True])
    np.testing.assert_array_equal(report.targets, [[0, 1], [0, 2], [0, 2]])
    # the follower of the head runs into it; the last agent follows into a cell that is vacated
    np.testing.assert_array_equal(report.vertex_group, [-1, 0, 0])
    assert len(report.swap_pairs) == 0
    w = world(grid, positions)
    with pytest.raises(ConflictError):
        w.step(actions)
    np.testing.assert_array_equal(w.positions, positions)


def test_following_into_a_cell_whose_occupant_bumps_is_a_vertex_conflict():
    # agent 1 bumps into the top edge; agent 0 wanted its cell
    report = check_joint_move(OPEN_3X3, cells((1, 1), (0, 1)), acts(U, U))
    np.testing.assert_array_equal(report.hit_obstacle, [False, True])
    np.testing.assert_array_equal(report.vertex_group, [0, 0])


# ------------------------------------------------------------------------------ the stop rule
def test_resolve_swap_stops_both():
    positions = cells((1, 0), (1, 1), (2, 2))
    executed, stopped, report = resolve_by_stopping(OPEN_3X3, positions, acts(R, L, U))
    np.testing.assert_array_equal(executed, [S, S, U])
    np.testing.assert_array_equal(stopped, [True, True, False])
    assert report.conflict_free
    np.testing.assert_array_equal(report.targets, [[1, 0], [1, 1], [1, 2]])


def test_resolve_stops_only_the_agent_that_wanted_to_move():
    positions = cells((1, 0), (1, 1))
    executed, stopped, report = resolve_by_stopping(OPEN_3X3, positions, acts(R, S))
    np.testing.assert_array_equal(executed, [S, S])
    np.testing.assert_array_equal(stopped, [True, False])
    assert report.conflict_free
    np.testing.assert_array_equal(report.targets, positions)


def test_resolve_vertex_conflict_stops_every_mover_of_the_group():
    positions = cells((0, 1), (1, 0), (1, 2), (2, 1))
    executed, stopped, report = resolve_by_stopping(OPEN_3X3, positions, acts(D, R, L, S))
    # agents 0, 1, 2 move into the centre; agent 3 stays (not contested)
    np.testing.assert_array_equal(executed, [S, S, S, S])
    np.testing.assert_array_equal(stopped, [True, True, True, False])
    assert report.conflict_free


def test_resolve_cascades_down_a_train():
    grid = GridMap.from_text(".....\n.....")
    # agents 0, 1, 2 a train moving right along row 0; agent 3 moves up into the head's target (0, 3);
    # agent 4 moves freely, agent 5 stays.
    positions = cells((0, 0), (0, 1), (0, 2), (1, 3), (1, 0), (1, 4))
    actions = acts(R, R, R, U, R, S)
    first = check_joint_move(grid, positions, actions)
    np.testing.assert_array_equal(first.in_conflict, [False, False, True, True, False, False])
    executed, stopped, report = resolve_by_stopping(grid, positions, actions)
    np.testing.assert_array_equal(stopped, [True, True, True, True, False, False])
    np.testing.assert_array_equal(executed, [S, S, S, S, R, S])
    assert report.conflict_free
    np.testing.assert_array_equal(report.targets, [[0, 0], [0, 1], [0, 2], [1, 3], [1, 1], [1, 4]])
    np.testing.assert_array_equal(report.hit_obstacle, np.zeros(6, bool))


def test_resolve_cascade_after_a_head_bump():
    grid = GridMap.from_text("...@")
    positions = cells((0, 0), (0, 1), (0, 2))
    executed, stopped, report = resolve_by_stopping(grid, positions, acts(R, R, R))
    # the head bumped (not stopped: its move could not change its cell); both followers are stopped;
    # none of the three moved, so all three executed "stay"
    np.testing.assert_array_equal(stopped, [True, True, False])
    np.testing.assert_array_equal(executed, [S, S, S])
    np.testing.assert_array_equal(report.hit_obstacle, [False, False, True])
    np.testing.assert_array_equal(report.targets, positions)
    assert report.conflict_free


def test_resolve_leaves_a_conflict_free_move_untouched():
    grid = GridMap.from_text("..\n..")
    positions = cells((0, 0), (0, 1), (1, 1), (1, 0))
    actions = acts(R, D, L, U)
    executed, stopped, report = resolve_by_stopping(grid, positions, actions)
    np.testing.assert_array_equal(executed, actions)
    np.testing.assert_array_equal(stopped, [False] * 4)
    np.testing.assert_array_equal(report.targets, [[0, 1], [1, 1], [1, 0], [0, 0]])


def test_resolve_does_not_modify_its_input():
    positions = cells((1, 0), (1, 1))
    actions = acts(R, L)
    resolve_by_stopping(OPEN_3X3, positions, actions)
    np.testing.assert_array_equal(actions, [R, L])
    np.testing.assert_array_equal(positions, [[1, 0], [1, 1]])


def test_resolved_move_is_executed_by_world():
    grid = GridMap.from_text(".....\n.....")
    positions = cells((0, 0), (0, 1), (0, 2), (1, 3), (1, 0), (1, 4))
    executed, _, report = resolve_by_stopping(grid, positions, acts(R, R, R, U, R, S))
    w = world(grid, positions)
    w.step(executed)
    np.testing.assert_array_equal(w.positions, report.targets)


# ------------------------------------------------------------------------------ valid-action mask
def test_valid_action_mask_obstacles_edges_and_going_back():
    grid = GridMap.from_text(".@.\n...\n...")
    positions = cells((0, 0), (1, 1), (2, 2), (1, 0))
    last = acts(S, R, D, U)
    mask = valid_action_mask(grid, positions, last)
    expected = [
        # stay   up     down   left   right
        [True, False, True, False, False],  # (0,0): edge up/left, obstacle right
        [True, False, True, False, True],  # (1,1): obstacle up, left goes back (last: right)
        [True, False, False, True, False],  # (2,2): edges down/right, up goes back (last: down)
        [True, True, False, False, True],  # (1,0): edge left, down goes back (last: up)
    ]
    np.testing.assert_array_equal(mask, expected)
    assert mask.dtype == bool


@pytest.mark.parametrize("last, back", [(U, D), (D, U), (L, R), (R, L)])
def test_valid_action_mask_forbids_exactly_the_opposite_of_the_last_action(last, back):
    mask = valid_action_mask(OPEN_3X3, cells((1, 1)), acts(last))
    expected = np.ones(5, bool)
    expected[back] = False
    np.testing.assert_array_equal(mask[0], expected)


def test_valid_action_mask_after_staying_allows_everything_open():
    mask = valid_action_mask(OPEN_3X3, cells((1, 1)), acts(S))
    np.testing.assert_array_equal(mask, [[True] * 5])


def test_stay_is_valid_even_when_boxed_in():
    grid = GridMap.from_text("@@@\n@.@\n@@@")
    for last in range(5):
        mask = valid_action_mask(grid, cells((1, 1)), acts(last))
        np.testing.assert_array_equal(mask, [[True, False, False, False, False]])


def test_valid_action_mask_ignores_other_agents():
    mask = valid_action_mask(OPEN_3X3, cells((1, 1), (1, 2)), acts(S, S))
    np.testing.assert_array_equal(mask[0], [True] * 5)


# ------------------------------------------------------------------------------ validate_actions
@pytest.mark.parametrize("actions", [[0, 1], [0, 1, 2, 3], [[0], [1], [2]], 0])
def test_validate_actions_wrong_shape(actions):
    with pytest.raises(ScrimpError, match=r"shape \(3,\)"):
        validate_actions(actions, 3)


def test_validate_actions_out_of_range_names_the_agent():
    with pytest.raises(ScrimpError, match="agent 2: action 5 is out of range 0..4"):
        validate_actions([0, 4, 5], 3)
    with pytest.raises(ScrimpError, match="agent 0: action -1"):
        validate_actions([-1, 0, 9], 3)
    with pytest.raises(ScrimpError, match="agent 1"):
        validate_actions(np.array([3, 7], dtype=np.uint8), 2)


@pytest.mark.parametrize("actions", [[0.0, 1.5, 2.0], [0.0, np.nan, 1.0], [0.0, np.inf, 1.0], ["0", "1", "2"]])
def test_validate_actions_rejects_non_integers(actions):
    with pytest.raises(ScrimpError, match="integers"):
        validate_actions(actions, 3)


def test_validate_actions_accepts_integer_floats_and_returns_int64():
    out = validate_actions([0.0, 4.0, 2.0], 3)
    assert out.dtype == np.int64
    np.testing.assert_array_equal(out, [0, 4, 2])
    out = validate_actions(np.array([1, 3], dtype=np.int32), 2)
    assert out.dtype == np.int64
    np.testing.assert_array_equal(out, [1, 3])
    with pytest.raises(ScrimpError, match="agent 1: action 5"):
        validate_actions([1.0, 5.0], 2)


def test_world_step_validates_actions():
    w = world(OPEN_3X3, cells((0, 0), (2, 2)))
    with pytest.raises(ScrimpError, match="agent 1"):
        w.step([0, 7])
    with pytest.raises(ScrimpError, match="shape"):
        w.step([0])
    assert w.time == 0


# ------------------------------------------------------------------------------ property test
def brute_force(obstacles: np.ndarray, positions: list[tuple[int, int]], actions: list[int]):
    """Plain-Python oracle: targets, bumps, vertex groups (as sets) and swap pairs (i < j)."""
    height, width = obstacles.shape
    deltas = [(0, 0), (-1, 0), (1, 0), (0, -1), (0, 1)]
    targets, hits = [], []
    for (r, c), a in zip(positions, actions):
        nr, nc = r + deltas[a][0], c + deltas[a][1]
        if 0 <= nr < height and 0 <= nc < width and not obstacles[nr][nc]:
            targets.append((nr, nc))
            hits.append(False)
        else:
            targets.append((r, c))
            hits.append(True)
    n = len(positions)
    groups = set()
    for i in range(n):
        members = frozenset(j for j in range(n) if targets[j] == targets[i])
        if len(members) > 1:
            groups.add(members)
    swaps = set()
    for i in range(n):
        for j in range(i + 1, n):
            if targets[i] == positions[j] and targets[j] == positions[i] and positions[i] != positions[j]:
                swaps.add((i, j))
    return targets, hits, groups, swaps


@st.composite
def joint_moves(draw):
    height = draw(st.integers(3, 8))
    width = draw(st.integers(3, 8))
    density = draw(st.sampled_from([0.0, 0.1, 0.25, 0.4]))
    flags = draw(st.lists(st.floats(0, 1, exclude_max=True), min_size=height * width, max_size=height * width))
    obstacles = (np.array(flags) < density).reshape(height, width)
    free = [tuple(int(v) for v in cell) for cell in np.argwhere(~obstacles)]
    if not free:
        obstacles[0, 0] = False
        free = [(0, 0)]
    n = draw(st.integers(1, min(8, len(free))))
    starts = draw(st.lists(st.sampled_from(free), min_size=n, max_size=n, unique=True))
    actions = draw(st.lists(st.integers(0, 4), min_size=n, max_size=n))
    # Bias towards interactions: some agents aim at a neighbouring agent's cell (swaps, trains,
    # rotations and contested cells are then common rather than rare).
    aims = draw(st.lists(st.integers(-1, 3), min_size=n, max_size=n))
    occupied = set(starts)
    for i, (r, c) in enumerate(starts):
        if aims[i] < 0:
            continue
        towards = [a for a, (dr, dc) in zip((U, D, L, R), ((-1, 0), (1, 0), (0, -1), (0, 1))) if (r + dr, c + dc) in occupied]
        if towards:
            actions[i] = towards[aims[i] % len(towards)]
    return obstacles, starts, actions


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(joint_moves(), st.sampled_from(["compiled", "dense", "sorted"]))
def test_rules_match_brute_force_and_stop_rule_is_safe(case, form):
    """Each form of ``check_joint_move``: the compiled one (``_rules``, where it was built), the numpy
    one with map-sized tables, and the numpy one with the sorted lookups it uses on large maps (here on
    these small ones)."""
    rules = rules_module
    if form == "compiled" and rules._rules is None:
        return  # (not built here: the numpy forms are what runs)
    limit, compiled = rules.DENSE_JOINT_MOVE_CELLS, rules._rules
    rules.DENSE_JOINT_MOVE_CELLS = 0 if form == "sorted" else limit
    rules._rules = compiled if form == "compiled" else None
    try:
        _rules_match_brute_force_and_stop_rule_is_safe(case)
    finally:
        rules.DENSE_JOINT_MOVE_CELLS, rules._rules = limit, compiled


def _rules_match_brute_force_and_stop_rule_is_safe(case):
    obstacles, starts, actions = case
    grid = GridMap(obstacles)
    positions = np.array(starts, dtype=np.int64)
    action_array = np.array(actions, dtype=np.int64)
    n = len(starts)

    # (b) the report equals the oracle
    targets, hits, groups, swaps = brute_force(obstacles, starts, actions)
    report = check_joint_move(grid, positions, action_array)
    assert [tuple(t) for t in report.targets.tolist()] == targets
    assert report.hit_obstacle.tolist() == hits
    assert groups_as_sets(report) == groups
    # group ids follow the contested cells' row-major order (tie-breaking settles them in that order)
    firsts = [report.targets[g[0]].tolist() for g in report.vertex_groups]
    assert firsts == sorted(firsts)
    assert pairs_as_set(report) == swaps
    assert all(i < j for i, j in report.swap_pairs.tolist())
    ids = sorted(set(report.vertex_group.tolist()) - {-1})
    assert ids == list(range(len(groups)))  # dense numbering, one id per contested cell
    cells = [tuple(report.targets[report.vertex_group == g][0].tolist()) for g in ids]
    assert cells == sorted(cells)  # numbered by the contested cell, in row-major order
    assert report.conflict_free == (not groups and not swaps)
    in_conflict = {a for g in groups for a in g} | {a for p in swaps for a in p}
    assert set(np.flatnonzero(report.in_conflict).tolist()) == in_conflict

    # (c) following into a vacated cell (its occupant leaves it, not towards the follower, and
    # nobody else enters it) is a conflict neither for the oracle nor for the rules
    occupant_of = {cell: k for k, cell in enumerate(starts)}
    for i in range(n):
        j = occupant_of.get(targets[i])
        if j is None or j == i:
            continue
        leaves = targets[j] != starts[j]
        not_back = targets[j] != starts[i]
        alone = sum(1 for k in range(n) if targets[k] == targets[i]) == 1
        if leaves and not_back and alone:
            assert i not in in_conflict
            assert not report.in_conflict[i]

    # (a) the stop rule gives a safe, executable joint move
    executed, stopped, resolved = resolve_by_stopping(grid, positions, action_array)
    assert resolved.conflict_free
    final = [tuple(t) for t in resolved.targets.tolist()]
    assert len(set(final)) == n  # no two agents in one cell
    for i in range(n):
        for j in range(i + 1, n):
            assert not (final[i] == starts[j] and final[j] == starts[i] and starts[i] != final[i])
    for r, c in final:
        assert 0 <= r < grid.height and 0 <= c < grid.width
        assert not obstacles[r, c]
    # the executed move is the executed actions' move; it changes only the actions of stopped agents
    # and of agents that bumped into an obstacle or the edge (both stay)
    ex_targets, _, ex_groups, ex_swaps = brute_force(obstacles, starts, executed.tolist())
    assert ex_targets == final and not ex_groups and not ex_swaps
    for i in range(n):
        if stopped[i]:
            assert executed[i] == S
            assert targets[i] != starts[i]  # only agents that wanted (and could) move are stopped
        elif resolved.hit_obstacle[i]:
            assert executed[i] == S and final[i] == starts[i]
        else:
            assert executed[i] == actions[i]
            assert final[i] == targets[i]
    # every agent in a conflict of the proposed move that wanted to move was stopped
    for a in in_conflict:
        if targets[a] != starts[a]:
            assert stopped[a]
    # and World executes it
    w = World(grid, positions, positions)
    w.step(executed)
    assert [tuple(p) for p in w.positions.tolist()] == final


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(joint_moves())
def test_rotation_cycles_match_walking_the_followers(case):
    obstacles, starts, actions = case
    grid = GridMap(obstacles)
    positions = np.array(starts, dtype=np.int64)
    executed, _, report = resolve_by_stopping(grid, positions, np.array(actions, dtype=np.int64))
    cycles = rotation_cycles(grid, positions, executed)
    # oracle: walk from each mover to the agent whose cell it enters; a cycle returns to the start
    where = {tuple(p): k for k, p in enumerate(starts)}
    targets = [tuple(t) for t in report.targets.tolist()]
    for i in range(len(starts)):
        k, seen = i, 0
        while k is not None and targets[k] != tuple(starts[k]) and seen <= len(starts):
            k = where.get(targets[k])
            seen += 1
            if k == i:
                break
        assert bool(cycles[i]) == (k == i and targets[i] != tuple(starts[i]))
    if cycles.any():  # holding the cycle and cascading leaves a joint move without any cycle
        held = executed.copy()
        held[cycles] = 0
        held, _, _ = resolve_by_stopping(grid, positions, held)
        assert not rotation_cycles(grid, positions, held).any()


def test_a_two_by_two_rotation_is_a_cycle_and_a_train_is_not():
    grid = GridMap(np.zeros((4, 6), dtype=bool))
    positions = np.array([[0, 0], [0, 1], [1, 1], [1, 0], [3, 0], [3, 1], [3, 2]])
    actions = np.array([R, D, L, U, R, R, R])  # a rotation, and a train of three heading right
    assert rotation_cycles(grid, positions, actions).tolist() == [True] * 4 + [False] * 3


# ------------------------------------------------------------------------------ the compiled check
compiled_rules = pytest.mark.skipif(rules_module._rules is None, reason="the compiled joint-move check was not built here")


def assert_same_report(got, want) -> None:
    for name in ("targets", "hit_obstacle", "vertex_group", "swap_pairs"):
        a, b = getattr(got, name), getattr(want, name)
        assert a.dtype == b.dtype and a.shape == b.shape, name
        np.testing.assert_array_equal(a, b, err_msg=name)


@compiled_rules
@settings(max_examples=150, deadline=None)
@given(st.integers(1, 40), st.integers(1, 40), st.integers(0, 120), st.integers(0, 2**31), st.booleans())
def test_the_compiled_check_equals_the_numpy_forms(height, width, agents, seed, aim):
    """Teams of up to 120 agents on maps up to 40x40 (crowded, most moves aimed at a neighbour when
    ``aim``): the same arrays, dtypes and shapes as the numpy form with map-sized tables and with the
    sorted lookups."""
    rng = np.random.default_rng(seed)
    obstacles = rng.random((height, width)) < rng.choice([0.0, 0.2, 0.4])
    free = np.argwhere(~obstacles)
    positions = free[rng.permutation(len(free))[: min(agents, len(free))]].astype(np.int64)
    actions = rng.integers(0, NUM_ACTIONS, len(positions))
    if aim and len(positions):  # towards a neighbouring agent: swaps, trains and contested cells
        occupied = {tuple(p) for p in positions.tolist()}
        for i, (r, c) in enumerate(positions.tolist()):
            towards = [a for a in range(1, 5) if (r + ACTION_DELTAS[a][0], c + ACTION_DELTAS[a][1]) in occupied]
            if towards and rng.random() < 0.7:
                actions[i] = towards[rng.integers(len(towards))]
    grid = GridMap(obstacles)
    got = check_joint_move(grid, positions, actions)
    assert_same_report(got, reference_form(rules_module, "_rules", check_joint_move, grid, positions, actions))
    limit = rules_module.DENSE_JOINT_MOVE_CELLS
    rules_module.DENSE_JOINT_MOVE_CELLS = 0
    try:
        assert_same_report(got, reference_form(rules_module, "_rules", check_joint_move, grid, positions, actions))
    finally:
        rules_module.DENSE_JOINT_MOVE_CELLS = limit


@compiled_rules
@pytest.mark.parametrize("positions, actions", [
    (cells((0, 0), (1, 1)), acts(5, 0)),  # an action out of range
    (cells((0, 0), (1, 1)), acts(-1, 0)),  # (numpy reads -1 as the last action)
    (cells((0, 0), (3, 1)), acts(0, 0)),  # a position off the map
    (cells((0, 0), (1, -1)), acts(1, 0)),
    (cells((1, 1), (1, 1)), acts(0, 2)),  # two agents on one cell
    (cells((1, 1), (0, 1), (1, 1)), acts(1, 2, 0)),
    (cells((0, 0), (1, 1)), np.array([1.0, 2.0])),  # actions that are not integers
    (cells((0, 0), (1, 1)), np.array([True, False])),
    (cells((0, 0), (1, 1)), acts(1, 2).reshape(2, 1)),  # of another shape
    (cells((0, 0), (1, 1)), acts(1, 2, 0)),  # one more than the agents
    (cells((0, 0), (1, 1)), np.array([2**63 + 1, 0], dtype=np.uint64)),  # beyond int64
    (np.array([0, 0, 1, 1]), acts(1, 2)),  # positions of another shape
])
def test_the_compiled_check_leaves_what_the_rules_do_not_define_to_the_numpy_form(positions, actions):
    """Inputs outside the rules' preconditions get the numpy form's answer, a report or an error alike."""
    def outcome(function):
        try:
            return function()
        except Exception as error:  # noqa: BLE001 - the error itself is the answer compared
            return type(error)

    got = outcome(lambda: check_joint_move(OPEN_3X3, positions, actions))
    want = outcome(lambda: reference_form(rules_module, "_rules", check_joint_move, OPEN_3X3, positions, actions))
    if isinstance(want, type):
        assert got is want
    else:
        assert_same_report(got, want)


@compiled_rules
def test_the_compiled_check_refuses_buffers_that_disagree():
    from scrimp_runtime.world import _rules

    padded = OPEN_3X3.padded(1).view(np.uint8)
    positions, actions = cells((0, 0), (1, 1), (2, 2)), acts(0, 2, 0)
    out = lambda n, pairs: (np.empty((n, 2), np.int64), np.empty(n, np.uint8), np.empty(n, np.int64), np.empty((pairs, 2), np.int64))  # noqa: E731
    assert _rules.check_joint_move(positions, actions, padded, 3, 3, *out(3, 1)) == 0
    with pytest.raises(ValueError, match="buffer sizes disagree"):
        _rules.check_joint_move(positions, actions[:2], padded, 3, 3, *out(3, 1))  # fewer actions than agents
    with pytest.raises(ValueError, match="buffer sizes disagree"):
        _rules.check_joint_move(positions, actions, padded, 3, 4, *out(3, 1))  # the padded grid of another map
    with pytest.raises(ValueError, match="buffer sizes disagree"):
        _rules.check_joint_move(positions, actions, padded, 3, 3, *out(2, 1))
    with pytest.raises(ValueError, match="buffer sizes disagree"):
        _rules.check_joint_move(positions, actions, padded, 3, 3, *out(3, 0))  # no room for a swap pair
    with pytest.raises(ValueError, match="buffer sizes disagree"):
        _rules.check_joint_move(positions, actions, padded, 0, 3, *out(3, 1))
