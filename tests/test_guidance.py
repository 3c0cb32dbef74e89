"""Congestion-aware guidance (scrimp_runtime/planning/guidance.py): guide fields priced by the traffic planned
against each move, compiled and Python forms equal, flow kept exact, and the "auto" settling of Planner
that switches to it once a team is in a lifelong run."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from scrimp_runtime import GridMap, Planner, random_instance_on
from scrimp_runtime.errors import ScrimpError
from scrimp_runtime.planning import guidance as guidance_module
from scrimp_runtime.planning.guidance import CongestionGuidance, guide_field, guide_path
from scrimp_runtime.planning.lifelong import PlannerStepper, run_lifelong
from scrimp_runtime.world.distance import UNREACHABLE, DistanceCache
from scrimp_runtime.world.families import family_map
from scrimp_runtime.world.tasks import TaskStream

# two lanes joined at both ends: row 0 and row 2, the middle row blocked but for its two end cells
LANES = GridMap.from_text("..........\n.########.\n..........\n")


def _grid(seed: int, side: int, density: float) -> GridMap:
    rng = np.random.default_rng(seed)
    return GridMap(rng.random((side, side)) < density)


@pytest.mark.skipif(guidance_module._guide is None, reason="the compiled guide searches are not built")
@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31), side=st.integers(2, 14), density=st.floats(0.0, 0.5), weight=st.sampled_from([0.0, 0.5, 1.0, 3.0]))
def test_the_compiled_field_and_path_are_the_python_ones(seed, side, density, weight):
    grid = _grid(seed, side, density)
    graph = DistanceCache(grid).graph
    if graph.num_cells == 0:
        return
    rng = np.random.default_rng(seed + 1)
    flow = rng.integers(0, 4, size=(graph.num_cells + 1, 4)).astype(np.int32)
    goal, start = (int(v) for v in rng.integers(0, graph.num_cells, size=2))
    fast, slow = guide_field(graph.neighbours, flow, goal, weight), guide_field(graph.neighbours, flow, goal, weight, compiled=False)
    assert np.array_equal(fast, slow)
    assert fast[graph.num_cells] == np.inf and fast[goal] == 0
    for a, b in zip(guide_path(graph.neighbours, fast, start), guide_path(graph.neighbours, fast, start, compiled=False)):
        assert np.array_equal(a, b)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31), side=st.integers(2, 12), density=st.floats(0.0, 0.4))
def test_without_traffic_the_guide_field_is_the_bfs_distance_and_its_path_a_shortest_one(seed, side, density):
    grid = _grid(seed, side, density)
    distances = DistanceCache(grid)
    graph = distances.graph
    if graph.num_cells == 0:
        return
    rng = np.random.default_rng(seed)
    goal, start = (int(v) for v in rng.integers(0, graph.num_cells, size=2))
    field = guide_field(graph.neighbours, np.zeros((graph.num_cells + 1, 4), np.int32), goal, 1.0)
    bfs = distances.field(tuple(graph.cells[goal])).astype(np.float64)
    bfs = np.where(bfs >= UNREACHABLE, np.inf, bfs)[graph.cells[:, 0], graph.cells[:, 1]]
    assert np.array_equal(field[:-1].astype(np.float64), bfs)
    cells, directions = guide_path(graph.neighbours, field, start)
    assert len(cells) == (bfs[start] if np.isfinite(bfs[start]) else 0)
    if len(cells):
        assert cells[0] == start and graph.neighbours[cells[-1], directions[-1]] == goal


def test_a_path_planned_one_way_sends_the_agent_going_the_other_way_down_the_other_lane():
    distances = DistanceCache(LANES)
    guide = CongestionGuidance(distances)
    east, west = np.array([[0, 0], [0, 9]]), np.array([[0, 9], [0, 0]])
    guide.update(np.array([1]), east[:1], east[1:])  # agent 1: (0, 0) -> (0, 9), along row 0
    guide.update(np.array([1, 2]), np.array([[0, 0], [0, 9]]), np.array([[0, 9], [0, 0]]))  # agent 2: (0, 9) -> (0, 0)
    rows = {a: set(distances.graph.cells[guide._guides[a].cells][:, 0].tolist()) for a in (1, 2)}
    assert rows[1] == {0} and 2 in rows[2]  # row 0 costs agent 2 nine steps of contraflow: it takes row 2
    costs = guide.costs(np.array([2]), west[:1], west[1:])  # at (0, 9): stay, up, down, left, right
    assert costs[0, 2] < costs[0, 3] and costs[0, 1] == costs[0, 4] == UNREACHABLE  # down (towards row 2) before left
    alone = CongestionGuidance(distances)
    alone.update(np.array([2]), west[:1], west[1:])
    assert set(distances.graph.cells[alone._guides[2].cells][:, 0].tolist()) == {0}  # alone it takes row 0


def test_the_flow_follows_the_agents_along_their_paths_and_is_empty_when_they_are_gone():
    grid = family_map("warehouse", 16, 3)
    distances = DistanceCache(grid)
    guide = CongestionGuidance(distances)
    instance = random_instance_on(grid, 12, 5)
    ids = np.arange(100, 112)
    guide.update(ids, instance.starts, instance.goals)
    lengths = sum(len(g.cells) for g in guide._guides.values())
    assert guide.flow.sum() == lengths and guide.computed == 12
    cells = instance.starts.copy()
    walked = 0
    for agent in range(12):  # every agent one cell along its own path
        g = guide._guides[int(ids[agent])]
        if len(g.cells) > 1:
            cells[agent] = distances.graph.cells[g.cells[1]]
            walked += 1
    guide.update(ids, cells, instance.goals)
    assert guide.flow.sum() == lengths - walked and guide.computed == 12  # the same goals: no new field
    guide.update(ids[:6], cells[:6], instance.goals[:6])  # six left
    assert len(guide) == 6 and guide.flow.sum() == sum(len(g.cells) - g.at for g in guide._guides.values())
    guide.update(ids[:0], cells[:0], instance.goals[:0])
    assert len(guide) == 0 and guide.flow.sum() == 0 and (guide.flow >= 0).all()


def test_past_its_memory_bound_an_agent_is_ranked_by_distance():
    grid = family_map("warehouse", 16, 3)
    distances = DistanceCache(grid)
    instance = random_instance_on(grid, 5, 2)
    guide = CongestionGuidance(distances, max_bytes=2 * (distances.graph.num_cells + 1) * 4)  # room for two fields
    ids = np.arange(5)
    guide.update(ids, instance.starts, instance.goals)
    assert guide.guided(ids).tolist() == [True, True, False, False, False]
    around = instance.starts[:, None, :] + np.array([[0, 0], [-1, 0], [1, 0], [0, -1], [0, 1]])[None]
    bfs = distances.at(distances.slots(instance.goals)[:, None], around[..., 0], around[..., 1])
    assert np.array_equal(guide.costs(ids, instance.starts, instance.goals)[2:], bfs[2:].astype(np.float64))


def test_bad_guidance_inputs_are_refused():
    distances = DistanceCache(LANES)
    for weight in (-1.0, float("nan"), True, "1"):
        with pytest.raises(ScrimpError, match="contraflow weight"):
            CongestionGuidance(distances, weight=weight)
    guide = CongestionGuidance(distances)
    with pytest.raises(ScrimpError, match="free cell"):
        guide.update(np.array([0]), np.array([[1, 3]]), np.array([[0, 0]]))  # an obstacle
    graph = distances.graph
    with pytest.raises(ScrimpError, match="not a cell"):
        guide_field(graph.neighbours, guide.flow, graph.num_cells, 1.0)
    with pytest.raises(ScrimpError, match="not a cell"):
        guide_path(graph.neighbours, np.zeros(graph.num_cells + 1, np.float32), -1)


# ---------------------------------------------------------------------------- Planner's "auto" settling
def test_auto_settles_a_one_shot_instance_exactly_as_the_lookahead():
    grid = family_map("maze", 13, 4)
    instance = random_instance_on(grid, 10, 4)
    auto, lacam = Planner(grid, seed=3), Planner(grid, seed=3, tie_break="lacam")
    assert auto.tie_break == "auto" and (auto.mode, auto.shield_priority, auto.candidate_order) == ("lacam", "distance", "policy")
    a, b = auto.solve(instance.starts, instance.goals, 60), lacam.solve(instance.starts, instance.goals, 60)
    assert np.array_equal(a.paths, b.paths) and not auto.lifelong and auto.guidance is None


def test_auto_turns_lifelong_at_the_first_new_goal_of_a_known_agent_and_reset_turns_it_back():
    grid = family_map("warehouse", 16, 3)
    instance = random_instance_on(grid, 9, 1)
    planner = Planner(grid, seed=0)
    team = {k: (tuple(instance.starts[k]), tuple(instance.goals[k])) for k in range(8)}
    planner.step(team)
    planner.step({**team, 8: (tuple(instance.starts[8]), tuple(instance.goals[8]))})  # (nobody moved: the planner is not executed here)
    assert not planner.lifelong  # a new agent is not a new goal
    team[3] = (team[3][0], tuple(instance.goals[8]))  # agent 3 gets a new goal
    planner.step(team)
    assert planner.lifelong and (planner.mode, planner.shield_priority, planner.candidate_order) == ("pibt", "pibt", "guided")
    assert planner.guidance is not None and len(planner.guidance) == 8
    planner.reset()
    assert not planner.lifelong and planner.mode == "lacam" and len(planner.guidance) == 0
    fixed = Planner(grid, seed=0, lifelong=False, shield_priority="value")
    fixed.step(team)
    team[3] = (team[3][0], tuple(instance.goals[2]))
    fixed.step(team)
    team[3] = (team[3][0], tuple(instance.goals[8]))
    assert not fixed.lifelong and fixed.mode == "lacam" and fixed.shield_priority == "value"
    forced = Planner(grid, seed=0, lifelong=True, candidate_order="closer")
    assert forced.mode == "pibt" and forced.shield_priority == "pibt" and forced.candidate_order == "closer"
    with pytest.raises(ScrimpError, match="lifelong must be"):
        Planner(grid, lifelong="yes")


def test_the_guided_settling_beats_plain_pibt_in_a_crowded_lifelong_warehouse():
    """A measured property, not a constant: on three 24x24 warehouses with 48 agents over 96 steps (seeds no
    figure uses), the "auto" settling delivers more tasks than PIBT by distance on every one."""
    from scrimp_runtime.planning.lifelong import PIBTStepper

    for seed in (71, 72, 73):
        grid = family_map("warehouse", 24, seed)
        instance = random_instance_on(grid, 48, seed)
        stream = TaskStream(grid, instance.starts, seed, first=instance.goals)
        auto = run_lifelong(PlannerStepper(Planner(grid, seed=0)), grid, instance.starts, stream, 96)
        plain = run_lifelong(PIBTStepper(grid), grid, instance.starts, stream, 96)
        assert auto.arrivals.sum() > plain.arrivals.sum(), seed


def test_auto_settles_a_team_too_large_for_the_lookahead_with_the_shield(monkeypatch):
    import scrimp_runtime.planning.planner as planner_module

    grid = family_map("rooms", 16, 2)
    instance = random_instance_on(grid, 12, 2)
    monkeypatch.setattr(planner_module, "COMPILED_MAX_FIELD_ENTRIES", 12 * grid.num_free - 1)  # one entry short
    auto = Planner(grid, seed=1)
    a = auto.solve(instance.starts, instance.goals, 40)
    assert auto.swappers(np.zeros(12)) is None  # the fallback shield: the lookahead's priority and order, no swaps
    shield = Planner(grid, seed=1, tie_break="pibt", shield_priority="distance", candidate_order="policy")
    monkeypatch.setattr(shield, "swappers", lambda waits: None)
    b = shield.solve(instance.starts, instance.goals, 40)
    assert np.array_equal(a.paths, b.paths) and auto.mode == "lacam"  # (the mode asked for; the team's size chose the shield)
    monkeypatch.setattr(planner_module, "COMPILED_MAX_FIELD_ENTRIES", 12 * grid.num_free)
    fits = Planner(grid, seed=1).solve(instance.starts, instance.goals, 40)
    lacam = Planner(grid, seed=1, tie_break="lacam").solve(instance.starts, instance.goals, 40)
    assert np.array_equal(fits.paths, lacam.paths) and fits.paths.shape != b.paths.shape  # (the two settlings differ here)


def test_a_stuck_pair_that_must_trade_places_backs_off_with_the_swap_and_deadlocks_without():
    """A at the dead end (0, 0) wants (0, 1); B wants A's cell. PIBT alone never gets both there in 40 steps
    (found by a search over small maps); an agent denied its first choice ``swap_after`` steps in a row may
    start LaCAM*'s swap, and each reaches its goal."""
    from scrimp_runtime.planning.lifelong import GuidedPIBTStepper

    grid = GridMap.from_text("....\n#..#\n")
    cells, goals = np.array([[0, 0], [1, 2]]), np.array([[0, 1], [0, 0]])
    for swap_after, expected in ((None, False), (4, True)):
        stepper, here, reached = GuidedPIBTStepper(grid, swap_after=swap_after), cells.copy(), np.zeros(2, dtype=bool)
        for t in range(40):
            here = stepper(here, goals, t)
            reached |= np.all(here == goals, axis=1)
        assert bool(reached.all()) == expected, swap_after


def test_a_field_is_searched_again_after_refresh_steps_with_the_same_goal_and_the_flow_stays_exact():
    grid = family_map("warehouse", 16, 3)
    distances = DistanceCache(grid)
    instance = random_instance_on(grid, 6, 4)
    ids = np.arange(6)
    guide = CongestionGuidance(distances, refresh_steps=3)
    for _ in range(3):
        guide.update(ids, instance.starts, instance.goals)
    assert guide.computed == 6  # (first fields at the first update; ages 1 and 2 since)
    guide.update(ids, instance.starts, instance.goals)
    assert guide.computed == 12 and guide.flow.sum() == sum(len(g.cells) - g.at for g in guide._guides.values())
    never = CongestionGuidance(distances, refresh_steps=None)
    for _ in range(20):
        never.update(ids, instance.starts, instance.goals)
    assert never.computed == 6
    with pytest.raises(ScrimpError, match="refresh_steps"):
        CongestionGuidance(distances, refresh_steps=0)


def test_fields_due_again_share_a_budget_of_cells_a_step_the_longest_unrefreshed_first():
    """A team whose fields were searched in the same step does not search them all again in one step: as many
    a step as ``refresh_cells`` allows, the oldest first (then in the order of ids); a new goal never waits."""
    grid = family_map("warehouse", 16, 3)
    distances = DistanceCache(grid)
    instance = random_instance_on(grid, 6, 4)
    ids, cells, goals = np.arange(6), instance.starts, instance.goals
    cells_per_field = distances.graph.num_cells + 1
    guide = CongestionGuidance(distances, refresh_steps=3, refresh_cells=2 * cells_per_field)
    assert guide.refreshes_per_step == 2
    for _ in range(3):
        guide.update(ids, cells, goals)
    searched = []
    for _ in range(3):  # 6 due at once: 2 a step, in the order of ids (equal ages)
        ages = {a: g.age for a, g in guide._guides.items()}
        guide.update(ids, cells, goals)
        searched.append(sorted(a for a, g in guide._guides.items() if g.age == 0 and ages[a] > 0))
    assert searched == [[0, 1], [2, 3], [4, 5]] and guide.computed == 12
    moved = goals.copy()
    moved[5] = cells[5]  # a new goal: searched at once, past the budget
    before = guide.computed
    guide.update(ids, cells, moved)
    assert guide._guides[5].goal == distances.graph.index[cells[5][0], cells[5][1]] and guide.computed >= before + 1
    assert guide.flow.sum() == sum(len(g.cells) - g.at for g in guide._guides.values())
    unbounded = CongestionGuidance(distances, refresh_steps=3, refresh_cells=None)
    for _ in range(4):
        unbounded.update(ids, cells, goals)
    assert unbounded.computed == 12  # all six again at once
    with pytest.raises(ScrimpError, match="refresh_cells"):
        CongestionGuidance(distances, refresh_cells=0)


def test_forgetting_agents_takes_their_planned_moves_out_of_the_flow_and_makes_them_joiners():
    distances = DistanceCache(LANES)
    ids, cells, goals = np.array([4, 7]), np.array([[0, 0], [2, 9]]), np.array([[0, 9], [2, 0]])
    both, alone = CongestionGuidance(distances), CongestionGuidance(distances)
    both.update(ids, cells, goals)
    alone.update(ids[1:], cells[1:], goals[1:])
    assert both.flow.sum() > alone.flow.sum() > 0
    both.forget(np.array([4, 99]))  # an id never seen is no error
    assert np.array_equal(both.flow, alone.flow) and len(both) == 1
    both.update(ids, cells, goals)  # seen again: a joiner, guided on its turn (this step: the budget has room)
    assert both.guided(ids).tolist() == [True, True]
