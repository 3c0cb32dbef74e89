"""The one PIBT (scrimp_runtime.planning.pibt): the collision shield of Planner, the baseline, the expert's fallback."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from scrimp_runtime import DistanceCache, GridMap, Planner, random_instance
from scrimp_runtime.errors import ScrimpError
from scrimp_runtime.planning.pibt import run_pibt, shield, solve_reference
from scrimp_runtime.world.rules import STAY, check_joint_move, rotation_cycles

from .forms import reference_form


@st.composite
def dense_states(draw):
    """A random instance (up to one agent per two free cells), random policies and priorities."""
    seed = draw(st.integers(0, 10_000))
    size = draw(st.integers(3, 12))
    density = draw(st.sampled_from([0.0, 0.15, 0.3, 0.45]))
    agents = draw(st.integers(1, 60))
    try:
        instance = random_instance(seed, agents, size, density)
    except ScrimpError:
        instance = random_instance(seed, 2, 6, 0.0)
    rng = np.random.default_rng(seed)
    n = instance.num_agents
    preference = rng.dirichlet(np.ones(5), size=n)
    frozen = rng.random(n) < draw(st.sampled_from([0.0, 0.2]))  # agents whose preference is all on "stay"
    preference[frozen] = np.eye(5)[STAY]
    priorities = rng.random(n) * draw(st.sampled_from([1.0, 20.0]))
    ids = np.sort(rng.choice(10_000, n, replace=False))
    return instance, preference, priorities, ids, frozen, seed


@settings(max_examples=200, deadline=None)
@given(dense_states(), st.booleans(), st.sampled_from([None, 0.0, 0.5, 1.0]))
def test_the_shield_never_returns_a_conflict_an_obstacle_or_a_rotation(state, by_distance, swapping):
    """Also with agents that may start a swap (``swappers``, the lifelong settling's stuck agents)."""
    instance, preference, priorities, ids, frozen, seed = state
    distances = DistanceCache(instance.grid)
    swappers = None if swapping is None else np.random.default_rng(seed).random(instance.num_agents) < swapping
    actions, first = shield(distances, instance.starts, instance.goals, None if by_distance else preference, priorities,
                            seed=seed, step=3, agent_ids=ids, swappers=swappers)
    report = check_joint_move(instance.grid, instance.starts, actions)
    assert report.conflict_free
    assert not report.hit_obstacle.any()  # a move into an obstacle is never a candidate
    assert not rotation_cycles(instance.grid, instance.starts, actions).any()
    if not by_distance:
        assert np.all(actions[frozen] == STAY)  # all on "stay": never pushed
        assert np.all(first[~frozen] == np.argmax(np.where(_usable(instance, preference), preference, -1), axis=1)[~frozen])
    # the highest-priority agent gets its first choice when no agent stands there now (nobody outranks it),
    # unless it may start a swap: LaCAM*'s swap lets it step aside for a neighbour that must pass (its "clear")
    from scrimp_runtime.world.rules import ACTION_DELTAS

    top = int(np.argmax(priorities))
    wanted = instance.starts[top] + ACTION_DELTAS[first[top]]
    if (first[top] == STAY or not np.any(np.all(instance.starts == wanted, axis=1))) and (swappers is None or not swappers[top]):
        assert actions[top] == first[top]


def test_a_top_agent_that_may_swap_steps_aside_for_a_neighbour_entering_its_goal():
    """The case hypothesis found: agent 2 must enter agent 0's cell, its goal; agent 0 (the top priority,
    allowed to swap) clears the way as LaCAM*'s swap does (case c) instead of taking its free first choice."""
    grid = GridMap(np.zeros((3, 3), dtype=bool))
    starts, goals = np.array([[1, 0], [2, 1], [0, 0]]), np.array([[2, 0], [0, 1], [1, 0]])
    preference = np.array([[0.08, 0.08, 0.22, 0.13, 0.49], [0.08, 0.06, 0.63, 0.21, 0.01], [0.0, 0.73, 0.06, 0.06, 0.15]])
    priorities, ids = np.array([0.6, 0.05, 0.04]), np.array([1812, 3445, 4654])
    distances = DistanceCache(grid)
    plain, first = shield(distances, starts, goals, preference, priorities, seed=957, step=3, agent_ids=ids)
    assert plain[0] == first[0] == 4  # without swaps: its first choice, right
    swapping, _ = shield(distances, starts, goals, preference, priorities, seed=957, step=3, agent_ids=ids, swappers=np.array([True, True, False]))
    assert swapping[0] != first[0] and check_joint_move(grid, starts, swapping).conflict_free


@pytest.mark.skipif(__import__("scrimp_runtime.planning.pibt", fromlist=["_pibt"])._pibt is None,
                    reason="the compiled shield was not built here")
@settings(max_examples=200, deadline=None)
@given(dense_states(), st.sampled_from(["dirichlet", "ties", "zeros", "uniform"]), st.booleans())
def test_the_compiled_shield_equals_the_python_form(state, kind, equal_priorities):
    """Both compiled forms against the Python ranking and ``joint_move``: ``_pibt.shield_on_fields``
    (the map keeps whole fields) and ``_pibt.shield`` (the next cells and distances read in numpy, as on
    maps with partial fields) give the same joint move and first choices, with preferences that tie
    (exactly equal entries, zeros that are not candidates) and priorities that tie (the order then goes
    by id)."""
    import scrimp_runtime.planning.pibt as pibt

    instance, preference, priorities, ids, frozen, seed = state
    rng = np.random.default_rng(seed + 1)
    if kind == "ties":
        preference = np.round(preference * 2) / 2  # many equal entries, some zero
        preference[:, STAY] = np.maximum(preference[:, STAY], 0.5)
    elif kind == "zeros":
        preference = preference * (rng.random(preference.shape) < 0.5)
    elif kind == "uniform":  # every move ties on preference: distance, then a free cell, then the draw decide
        preference = np.ones_like(preference)
    if kind != "uniform":
        preference[np.arange(len(preference)), rng.integers(0, 5, len(preference))] = np.inf  # a proposal first, as the shield ranks it
    if equal_priorities:
        priorities = np.floor(priorities)
    distances = DistanceCache(instance.grid)
    args = (distances, instance.starts, instance.goals, preference, priorities)
    on_fields = shield(*args, seed=seed, step=5, agent_ids=ids)
    partial = DistanceCache(instance.grid)
    partial.whole_fields = lambda slots: None  # as a map with partial fields answers
    compiled = shield(partial, *args[1:], seed=seed, step=5, agent_ids=ids)
    reference = reference_form(pibt, "_pibt", shield, *args, seed=seed, step=5, agent_ids=ids)
    for form in (on_fields, compiled):
        np.testing.assert_array_equal(form[0], reference[0])
        np.testing.assert_array_equal(form[1], reference[1])


@pytest.mark.skipif(__import__("scrimp_runtime.planning.pibt", fromlist=["_pibt"])._pibt is None,
                    reason="the compiled shield was not built here")
def test_the_compiled_shield_refuses_buffers_that_disagree_and_cells_out_of_range():
    from scrimp_runtime.planning import _pibt

    here, order = np.array([0, 1], np.int64), np.array([1, 0], np.int64)
    cells, distance = np.array([[0, 1, 2, 2, 2], [1, 0, 2, 2, 2]], np.int64), np.zeros((2, 5), np.int64)
    draws, preference = np.zeros((2, 5)), np.ones((2, 5))
    target, first = np.empty(2, np.int64), np.empty(2, np.int64)
    _pibt.shield(here, cells, distance, draws, preference, order, 2, 2**31 - 1, target, first)
    assert set(target.tolist()) <= {0, 1} and len(set(target.tolist())) == 2
    with pytest.raises(ValueError, match="buffer sizes disagree"):
        _pibt.shield(here, cells[:1], distance, draws, preference, order, 2, 2**31 - 1, target, first)
    with pytest.raises(IndexError, match="out of range"):
        _pibt.shield(np.array([0, 5], np.int64), cells, distance, draws, preference, order, 2, 2**31 - 1, target, first)
    with pytest.raises(IndexError, match="next cell"):
        _pibt.shield(here, cells + 3, distance, draws, preference, order, 2, 2**31 - 1, target, first)


@pytest.mark.skipif(__import__("scrimp_runtime.planning.pibt", fromlist=["_pibt"])._pibt is None,
                    reason="the compiled shield was not built here")
def test_the_shield_on_fields_refuses_buffers_that_disagree_and_reads_out_of_range():
    from scrimp_runtime.planning import _pibt

    grid = GridMap.from_text("....\n.#..\n....\n")
    distances = DistanceCache(grid)
    positions, goals = np.array([[0, 0], [2, 3]], np.int64), np.array([[2, 3], [0, 0]], np.int64)
    pool, offsets, (_, width), border = distances.whole_fields(distances.slots(goals))
    index = distances.graph.bordered_index
    k = distances.graph.num_cells
    draws, preference, order = np.zeros((2, 5)), np.ones((2, 5)), np.array([1, 0], np.int64)
    actions, first = np.empty(2, np.int64), np.empty(2, np.int64)

    def call(**change):
        given = dict(positions=positions, pool=pool, offsets=offsets, width=width, border=border, index=index, index_width=index.shape[1],
                     draws=draws, preference=preference, order=order, k=k, unreachable=2**31 - 1, actions=actions, first=first) | change
        _pibt.shield_on_fields(*given.values())

    call()
    assert actions.tolist() == first.tolist() == [2, 1]  # both step toward their goals: down and up (nothing in the way)
    with pytest.raises(ValueError, match="buffer sizes disagree"):
        call(draws=draws[:1])
    with pytest.raises(ValueError, match="border >= 1"):
        call(border=0)
    with pytest.raises(IndexError, match="outside the map"):
        call(positions=np.array([[0, 0], [3, 3]], np.int64))
    with pytest.raises(IndexError, match="outside the map"):
        call(positions=np.array([[0, 0], [-1, 3]], np.int64))
    with pytest.raises(IndexError, match="outside the pool"):
        call(offsets=offsets + len(pool))
    with pytest.raises(IndexError, match="out of range"):  # an agent on an obstacle: no compact cell
        call(positions=np.array([[1, 1], [2, 3]], np.int64))
    with pytest.raises(IndexError, match="out of range"):
        call(order=np.array([2, 0], np.int64))


def _usable(instance, preference):
    """Actions that stay on the map and off obstacles (stay always)."""
    from scrimp_runtime.world.rules import ACTION_DELTAS

    targets = instance.starts[:, None, :] + ACTION_DELTAS[None, :, :]
    return ~instance.grid.blocked_near(targets) & (preference > 0)


def test_an_agent_resting_on_its_goal_is_pushed_aside_for_a_higher_priority_one():
    grid = GridMap.from_text("###.###\n.......\n")
    starts = np.array([[1, 2], [1, 3]])
    goals = np.array([[1, 6], [1, 3]])  # agent 1 rests on its goal, right in agent 0's corridor
    preference = np.array([[0.01, 0.01, 0.01, 0.01, 0.96], [0.96, 0.01, 0.01, 0.01, 0.01]])  # 0 wants right, 1 wants to stay
    actions, first = shield(DistanceCache(grid), starts, goals, preference, np.array([5.0, 0.3]), seed=0, step=0)
    assert first.tolist() == [4, 0]
    assert actions[0] == 4 and actions[1] != STAY  # pushed: up into the niche or right along the corridor
    # the same proposals with the resting agent first in priority: it keeps its cell, the other waits
    actions, _ = shield(DistanceCache(grid), starts, goals, preference, np.array([0.3, 5.0]), seed=0, step=0)
    assert actions.tolist() == [STAY, STAY]


# ---------------------------------------------------------------------------- liveness with the bundled model
CORRIDOR = ("###.###\n.......\n", [(1, 0), (1, 3)], [(1, 6), (1, 3)])  # one agent rests on its goal in the corridor
CORRIDOR_TWO = ("###.#.###\n.........\n", [(1, 0), (1, 3), (1, 5)], [(1, 8), (1, 3), (1, 5)])  # two rest in it
GAP = ("...#...\n.......\n...#...\n", [(0, 0), (1, 0), (2, 0), (0, 6), (1, 6), (2, 6)], [(0, 6), (1, 6), (2, 6), (0, 0), (1, 0), (2, 0)])


def _solved(case, tie_break, seed):
    text, starts, goals = case
    result = Planner(GridMap.from_text(text), seed=seed, tie_break=tie_break, greedy=True).solve(np.array(starts), np.array(goals), max_steps=64)
    return result.metrics.solved


@pytest.mark.parametrize("case", [CORRIDOR, CORRIDOR_TWO, GAP], ids=["resting-in-corridor", "two-resting", "opposite-flows-through-gap"])
def test_the_shield_solves_what_value_tie_breaking_deadlocks_on(case):
    seeds = range(6)
    assert all(_solved(case, "pibt", seed) for seed in seeds)
    assert not all(_solved(case, "value", seed) for seed in seeds)  # the instance really is a trap for the paper's mode


def test_the_remembered_priority_fractions_are_each_team_s_keyed_draw():
    """``priority_fractions`` remembers the last teams' fractions: every answer is still the keyed draw
    of its own seed and ids (more teams than it remembers, seeds and ids in turn), and read-only."""
    from scrimp_runtime.planning.pibt import priority_fractions
    from scrimp_runtime.world.keyed_random import Stream, keyed_uniform

    rng = np.random.default_rng(4)
    teams = [np.sort(rng.choice(1000, size=int(rng.integers(1, 20)), replace=False)).astype(np.int64) for _ in range(12)]
    for turn in range(60):
        seed, ids = int(rng.integers(0, 3)), teams[int(rng.integers(0, len(teams)))]
        got = priority_fractions(seed, ids)
        np.testing.assert_array_equal(got, keyed_uniform(seed, int(Stream.PIBT), ids, -1))
        assert not got.flags.writeable
    np.testing.assert_array_equal(priority_fractions(1, [3, 5]), keyed_uniform(1, int(Stream.PIBT), np.array([3, 5]), -1))  # a list of ids


def test_the_shield_names_each_outcome_by_its_first_choice_and_the_action_taken():
    from scrimp_runtime.planning.pibt import _OUTCOME_OF
    from scrimp_runtime.planning.tie_breaking import LOST_ALTERNATIVE, LOST_STAYED, NO_CONFLICT, PUSHED

    for first in range(5):
        for action in range(5):
            expected = (NO_CONFLICT if action == first else PUSHED if first == STAY else LOST_STAYED if action == STAY else LOST_ALTERNATIVE)
            assert _OUTCOME_OF[first, action] == expected, (first, action)


def test_planner_reports_how_the_shield_settled_each_agent():
    text, starts, goals = CORRIDOR_TWO
    planner = Planner(GridMap.from_text(text), seed=0, tie_break="pibt", greedy=True)
    cells = [tuple(c) for c in starts]
    seen = set()
    for _ in range(8):
        decisions = planner.step({k: (cells[k], goals[k]) for k in range(3)})
        for d in decisions.values():
            seen.add(d.conflict)
            if d.conflict == "lost: stayed":
                assert d.action == STAY
            elif d.conflict in ("pushed aside", "lost: took an alternative"):
                assert d.action != STAY
            elif d.conflict == "none":  # it got its first choice: the most probable action (greedy)
                assert d.action == int(np.argmax(d.probabilities)) or d.action == STAY
        cells = [decisions[k].next_cell for k in range(3)]
    assert seen - {"none"} and seen <= {"none", "pushed aside", "lost: took an alternative", "lost: stayed"}


def test_shield_decisions_are_keyed_the_same_in_another_process():
    code = (
        "import json, numpy as np\n"
        "from scrimp_runtime import Planner, random_instance\n"
        "i = random_instance(5, 40, 14, 0.3)\n"
        "r = Planner(i.grid, seed=9, tie_break='pibt').solve(i.starts, i.goals, max_steps=40)\n"
        "print(json.dumps(r.actions.tolist()))\n"
    )
    there = json.loads(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout)
    instance = random_instance(5, 40, 14, 0.3)
    here = Planner(instance.grid, seed=9, tie_break="pibt").solve(instance.starts, instance.goals, max_steps=40).actions.tolist()
    assert here == there and len(here) > 5
    other_seed = Planner(instance.grid, seed=10, tie_break="pibt").solve(instance.starts, instance.goals, max_steps=40).actions.tolist()
    assert other_seed != here


def test_planner_refuses_unknown_modes():
    grid = GridMap.builtin("empty-10")
    with pytest.raises(ScrimpError, match="tie_break must be one of pibt, value, random, stop"):
        Planner(grid, tie_break="shield")
    with pytest.raises(ScrimpError, match="shield_priority"):
        Planner(grid, tie_break="pibt", shield_priority="age")


# ---------------------------------------------------------------------------- the baseline and the expert
def test_the_baseline_solves_a_crowded_instance_and_its_paths_follow_the_rules():
    instance = random_instance(4, 64, 20, 0.15)
    paths, solved = solve_reference(instance, 256)
    assert solved and np.array_equal(paths[0], instance.starts) and np.array_equal(paths[-1], instance.goals)
    for before, after in zip(paths[:-1], paths[1:]):
        step = after - before
        assert np.all(np.abs(step).sum(axis=1) <= 1)
        assert len({tuple(c) for c in after.tolist()}) == len(after)  # no vertex conflict
        swapped = {(tuple(a), tuple(b)) for a, b in zip(before.tolist(), after.tolist()) if a != b}
        assert not any((b, a) in swapped for a, b in swapped)  # no swap


def test_the_expert_falls_back_to_this_pibt():
    from training.expert import ExpertConfig, plan

    instance = random_instance(11, 48, 20, 0.3)
    result = plan(instance.grid, instance.starts, instance.goals, ExpertConfig(solver="pibt", seed=4, max_steps=100))
    distances = DistanceCache(instance.grid)
    ids, solved = run_pibt(distances, instance.starts, instance.goals, 100, seed=4)
    assert np.array_equal(result.paths, distances.graph.cells[ids]) and result.solved == solved


# ---------------------------------------------------------------------------- the candidate order "closer"
from scrimp_runtime.planning.pibt import closer_first  # noqa: E402


def test_closer_first_keeps_a_proposal_that_does_not_move_away_then_orders_by_distance_and_the_policy_among_ties():
    grid = GridMap.from_text("....\n.#..\n....\n")
    distances = DistanceCache(grid)
    cells, goals = np.array([[0, 1], [2, 2], [0, 0]]), np.array([[2, 3], [2, 3], [2, 3]])
    # actions 0 stay, 1 up, 2 down, 3 left, 4 right; preferences: the policy's order, the proposal's +inf
    preference = np.array([[0.1, 0.2, 0.3, np.inf, 0.05],  # agent 0 proposes left (away from its goal)
                           [0.2, 0.1, 0.0, 0.3, np.inf],  # agent 1 proposes right (closer); down is off the map
                           [1.0, 0.0, 0.0, 0.0, 0.0]])    # agent 2: all on stay (a blocked row)
    ranked = closer_first(preference, np.array([3, 4, 0]), distances, cells, goals)
    order = np.argsort(-ranked, axis=1, kind="stable")
    assert order[0][0] == 4 and ranked[0, 2] == 0  # right (closer) first, not the proposal; down is the wall at (1, 1)
    assert list(order[0][:3]) == [4, 0, 3] and ranked[0, 1] == 0  # then stay (as far), then left (farther); up is off the map
    assert order[1][0] == 4 and ranked[1, 2] == 0  # a closer proposal stays first; off the map: left out
    assert (ranked[2, 1:] == 0).all() and ranked[2, 0] > 0  # a row all on stay never moves


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 5000), agents=st.integers(2, 30), size=st.integers(6, 12), density=st.sampled_from([0.0, 0.15, 0.3]),
       mode=st.sampled_from(["pibt", "lacam"]), priority=st.sampled_from(["distance", "pibt"]))
def test_the_closer_order_never_returns_a_conflicting_or_rotating_joint_move(seed, agents, size, density, mode, priority):
    instance = random_instance(seed, min(agents, size * size // 4), size, density)
    planner = Planner(instance.grid, seed=seed, tie_break=mode, candidate_order="closer", shield_priority=priority)
    cells = instance.starts
    for _ in range(6):
        decisions = planner.step({k: (tuple(cells[k]), tuple(instance.goals[k])) for k in range(len(cells))})
        actions = np.array([decisions[k].action for k in range(len(cells))])
        report = check_joint_move(instance.grid, cells, actions)
        assert report.conflict_free and not report.hit_obstacle.any() and not rotation_cycles(instance.grid, cells, actions).any()
        cells = report.targets


def test_a_planner_refuses_an_unknown_candidate_order():
    with pytest.raises(ScrimpError, match="candidate_order must be None .the mode.s. or one of policy, closer, guided"):
        Planner(GridMap.builtin("empty-10"), candidate_order="nearest")


def test_closer_first_breaks_ties_between_equally_close_moves_by_the_policy():
    grid = GridMap.from_text("...\n...\n...\n")
    distances = DistanceCache(grid)
    cells, goals = np.array([[1, 1]]), np.array([[2, 2]])  # down and right are both one step closer
    for preferred, other in ((2, 4), (4, 2)):
        preference = np.full((1, 5), 0.1)
        preference[0, preferred] = 0.5
        ranked = closer_first(preference, np.array([0]), distances, cells, goals)  # the proposal: stay (does not move away)
        assert list(np.argsort(-ranked[0], kind="stable")[:3]) == [0, preferred, other]


def test_the_shield_alone_swaps_out_of_a_dead_end_where_plain_pibt_deadlocks():
    """A stands in the dead end (0, 0) and wants (0, 1); B wants A's cell. Plain PIBT never gets both there;
    the shield alone (every agent may start LaCAM*'s swap in one-shot runs) and its floor ``pibt-swap`` do."""
    from scrimp_runtime.planning.pibt import solve_reference_swap
    from scrimp_runtime.world.scenario import Instance

    grid = GridMap.from_text("....\n#..#\n")
    instance = Instance(grid, np.array([[0, 0], [1, 2]]), np.array([[0, 1], [0, 0]]))
    assert not solve_reference(instance, 40)[1]
    paths, solved = solve_reference_swap(instance, 40)
    assert solved and np.array_equal(paths[-1], instance.goals)
    result = Planner(grid, seed=0, tie_break="pibt").solve(instance.starts, instance.goals, max_steps=40)
    assert result.metrics.solved
    lifelong = Planner(grid, seed=0, tie_break="pibt", lifelong=True)  # in lifelong runs only agents stuck 4 steps may swap
    assert lifelong.swappers(np.array([0.0, 4.0])).tolist() == [False, True]


def test_who_may_swap_under_each_settling():
    grid = GridMap.builtin("empty-10")
    waits = np.array([0.0, 3.0, 4.0, 9.0])
    assert Planner(grid, tie_break="pibt").swappers(waits).tolist() == [True] * 4
    for mode in ("auto", "lacam", "value"):  # the lookahead swaps in its own search; "auto"'s shield fallback for large teams never
        assert Planner(grid, tie_break=mode).swappers(waits) is None
    assert Planner(grid, tie_break="auto", lifelong=True).swappers(waits).tolist() == [False, False, True, True]
    shield_planner = Planner(grid, tie_break="pibt")
    assert (shield_planner.shield_priority, shield_planner.candidate_order) == ("pibt", "guided")
    assert (Planner(grid, tie_break="pibt", shield_priority="distance", candidate_order="policy").candidate_order) == "policy"


@pytest.mark.parametrize("family, side, agents, seed", [("maze", 19, 24, 500), ("maze", 19, 12, 501), ("warehouse", 24, 40, 503)])
def test_the_shield_with_swaps_takes_the_same_steps_with_and_without_the_extension(family, side, agents, seed, monkeypatch):
    """The compiled shield reads the swap rule's distances from the whole fields (``_pibt.shield_on_fields``);
    whole runs of the shield alone equal its Python form (``joint_move`` with ``SwapRule``) step for step."""
    from scrimp_runtime.planning import pibt
    from scrimp_runtime.world.families import family_map
    from scrimp_runtime.world.scenario import random_instance_on

    if pibt._pibt is None:
        pytest.skip("the compiled shield was not built here")
    instance = random_instance_on(family_map(family, side, seed), agents, seed)
    compiled = Planner(instance.grid, seed=0, tie_break="pibt").solve(instance.starts, instance.goals, max_steps=80)
    monkeypatch.setattr(pibt, "_pibt", None)
    python = Planner(instance.grid, seed=0, tie_break="pibt").solve(instance.starts, instance.goals, max_steps=80)
    assert np.array_equal(compiled.paths, python.paths)
    unswapped = Planner(instance.grid, seed=0, tie_break="pibt")
    monkeypatch.setattr(unswapped, "swappers", lambda waits: None)
    assert not np.array_equal(unswapped.solve(instance.starts, instance.goals, max_steps=80).paths, python.paths)  # the swaps fired


def test_the_compiled_shield_refuses_swap_buffers_that_disagree():
    from scrimp_runtime.planning import pibt

    if pibt._pibt is None:
        pytest.skip("the compiled shield was not built here")
    distances = DistanceCache(GridMap.from_text(".....\n##.##\n"))
    graph = distances.graph
    positions, goals = np.array([[0, 1], [0, 3]]), np.array([[0, 3], [0, 1]])
    pool, offsets, (_, width), border = distances.whole_fields(distances.slots(goals))
    index = graph.bordered_index
    args = (np.ascontiguousarray(positions), pool, offsets, width, border, index, index.shape[1], np.full(10, 0.5), np.ones(10),
            np.array([0, 1]), graph.num_cells, 2147483647, np.empty(2, np.int64), np.empty(2, np.int64))
    swap = (graph.neighbours, np.array([3, 1], np.int64), np.ascontiguousarray(graph.cells, dtype=np.int64), np.ones(2, np.uint8))
    pibt._pibt.shield_on_fields(*args, *swap)  # sizes that agree
    with pytest.raises(ValueError, match="swap buffer sizes"):
        pibt._pibt.shield_on_fields(*args, *swap[:3], np.ones(3, np.uint8))
    with pytest.raises(IndexError, match="goal cell"):
        pibt._pibt.shield_on_fields(*args, swap[0], np.array([3, 99], np.int64), *swap[2:])


def test_revisits_remembers_each_team_s_configurations_until_its_goals_change():
    from scrimp_runtime.planning import pibt

    memory = pibt.Revisits()
    cells = np.array([[0, 1], [2, 3]])
    assert memory.returns(cells).tolist() == [False]
    memory.note(cells, team=b"a")
    assert memory.returns(cells).tolist() == [True]
    assert memory.returns(cells.astype(np.int32)).tolist() == [True]  # the cells, whatever their integer type
    assert memory.returns(cells[::-1]).tolist() == [False]  # who stands where: another configuration
    memory.note(cells[::-1], team=b"a")
    assert memory.returns(cells).tolist() == [True]
    memory.note(cells[::-1], team=b"b")  # new goals: a new instance, nothing of the old one counts
    assert memory.returns(cells).tolist() == [False] and memory.returns(cells[::-1]).tolist() == [True]
    worlds = pibt.Revisits(groups=2)  # two teams of two side by side, each with its own memory
    worlds.note(np.array([[0, 0], [0, 1], [5, 5], [5, 6]]))
    assert worlds.returns(np.array([[0, 0], [0, 1], [5, 6], [5, 5]])).tolist() == [True, False]
    worlds.clear([1, 1])
    assert worlds.returns(np.array([[0, 0], [0, 1], [5, 5], [5, 6]])).tolist() == [True, False]


def test_revisits_starts_again_from_empty_when_full(monkeypatch):
    from scrimp_runtime.planning import pibt

    monkeypatch.setattr(pibt, "REVISIT_MEMORY", 3)
    memory = pibt.Revisits()
    for k in range(3):
        memory.note(np.array([[0, k]]))
    assert memory.returns(np.array([[0, 0]])).tolist() == [True]
    memory.note(np.array([[0, 3]]))  # full: forget, then remember this one
    assert memory.returns(np.array([[0, 0]])).tolist() == [False] and memory.returns(np.array([[0, 3]])).tolist() == [True]


def test_avoid_revisits_settles_again_only_the_teams_that_would_return(monkeypatch):
    """Two teams of two agents: team 0's first joint move returns it to where it stood, team 1's does not. Team 0 takes
    the rows of the first try that leads it somewhere new, its agent off its goal deciding first; team 1 keeps its rows."""
    from scrimp_runtime.planning import pibt

    memory = pibt.Revisits(groups=2)
    here = np.array([[0, 0], [0, 1], [5, 5], [5, 6]])
    memory.note(here)
    calls = []

    def settle(priorities, swappers):
        calls.append((np.array(priorities), swappers))
        k = len(calls) - 1  # team 0: the first call stands still, each try after it moves k cells down; team 1 always moves right
        return here + [[k, 0], [k, 0], [0, 1], [0, 1]], np.full(4, k)

    on_goal = np.array([True, False, False, False])
    priorities = np.array([0.5, 3.0, 1.0, 2.0])
    swappers = np.ones(4, dtype=bool)
    cells, tag = pibt.avoid_revisits(settle, memory, on_goal, priorities, swappers, seed=0, step=0, agent_ids=np.arange(4))
    assert tag.tolist() == [1, 1, 0, 0] and np.array_equal(cells, here + [[1, 0], [1, 0], [0, 1], [0, 1]])
    assert len(calls) == 2
    tried, tried_swappers = calls[1]
    assert tried[0] == 0.5 and tried[1] > priorities.max() and tried[2:].tolist() == [1.0, 2.0]  # team 0's agent off its goal first
    assert tried_swappers is swappers  # the first try keeps the swaps; the second goes without them
    stuck = []
    cells, tag = pibt.avoid_revisits(lambda p, s: (stuck.append(s) or here, np.zeros(4)), memory, on_goal, priorities, swappers,
                                     seed=0, step=1, agent_ids=np.arange(4))
    assert np.array_equal(cells, here) and len(stuck) == 1 + pibt.REVISIT_TRIES  # every try returns: the first move stays
    assert stuck[2] is None and stuck[3] is swappers
    assert pibt.avoid_revisits(settle, None, on_goal, priorities, swappers, seed=0, step=0, agent_ids=np.arange(4))[1].tolist() == [2] * 4


def test_the_shield_alone_does_not_step_back_and_forth_for_ever_in_a_maze(monkeypatch):
    """On these 9x9 mazes PIBT with swaps, having no memory, steps a few agents back and forth between the same
    configurations until the step limit; settled again in other orders where a joint move would return the team to
    a configuration it stood on (``pibt.avoid_revisits``), the shield alone and its floor ``pibt-swap`` solve them."""
    from scrimp_runtime.planning import pibt
    from scrimp_runtime.world.families import family_map
    from scrimp_runtime.world.scenario import random_instance_on

    floor = random_instance_on(family_map("maze", 9, 21), 4, 21)
    distances = DistanceCache(floor.grid)
    ids, solved = run_pibt(distances, floor.starts, floor.goals, 100, 0, rotations=False, swap=True)
    assert not solved
    repeats = [p.tobytes() for p in ids[-20:]]
    assert len(set(repeats)) < len(repeats) // 2  # the same few configurations, over and over
    paths, solved = pibt.solve_reference_swap(floor, 100)
    assert solved and np.array_equal(paths[-1], floor.goals)
    assert all(check_joint_move(floor.grid, a, np.array([pibt._ACTION_OF_DELTA[d[0] + 1, d[1] + 1] for d in b - a])).conflict_free
               for a, b in zip(paths[:-1], paths[1:]))
    instance = random_instance_on(family_map("maze", 9, 97), 4, 97)
    result = Planner(instance.grid, seed=0, tie_break="pibt").solve(instance.starts, instance.goals, max_steps=100)
    assert result.metrics.solved
    monkeypatch.setattr(pibt, "REVISIT_TRIES", 0)  # no other order: the first joint move, as before the rule
    assert not Planner(instance.grid, seed=0, tie_break="pibt").solve(instance.starts, instance.goals, max_steps=100).metrics.solved


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000), st.sampled_from(["maze", "warehouse", "rooms"]), st.integers(2, 14), st.booleans())
def test_the_shield_alone_with_its_memory_never_returns_a_conflict_in_whole_runs(seed, family, agents, lifelong):
    """Whole runs of the shield alone on corridor maps, where joint moves are settled again in other orders to
    avoid a configuration the team stood on (``pibt.avoid_revisits``): every joint move conflict-free, into no
    obstacle, with no rotation."""
    from scrimp_runtime.world.families import family_map
    from scrimp_runtime.world.rules import ACTION_DELTAS
    from scrimp_runtime.world.scenario import random_instance_on

    try:
        instance = random_instance_on(family_map(family, 9, seed), agents, seed)
    except ScrimpError:
        return  # not that many free cells in one component
    planner = Planner(instance.grid, seed=seed, tie_break="pibt", lifelong=lifelong)
    cells = instance.starts.copy()
    for _ in range(60):
        decisions = planner.step({k: (tuple(cells[k]), tuple(instance.goals[k])) for k in range(agents)})
        actions = np.array([decisions[k].action for k in range(agents)])
        report = check_joint_move(instance.grid, cells, actions)
        assert report.conflict_free and not report.hit_obstacle.any()
        assert not rotation_cycles(instance.grid, cells, actions).any()
        cells = cells + ACTION_DELTAS[actions]
        if np.array_equal(cells, instance.goals):
            break


def test_a_planner_forgets_the_configurations_when_the_goals_change_or_it_is_reset():
    grid = GridMap.builtin("empty-10")
    planner = Planner(grid, seed=0, tie_break="pibt")
    agents = {0: ((0, 0), (0, 5)), 1: ((9, 9), (9, 5))}
    decisions = planner.step(agents)
    agents = {k: (d.next_cell, agents[k][1]) for k, d in decisions.items()}
    planner.step(agents)
    assert len(planner.revisits.seen[0]) == 2
    planner.step({0: (agents[0][0], (5, 5)), 1: agents[1]})  # a new goal: only where the team stands now counts
    assert len(planner.revisits.seen[0]) == 1
    planner.reset()
    assert len(planner.revisits.seen[0]) == 0


def test_the_guided_floor_is_a_reference_planner_with_the_shield_s_rules_by_guide_cost():
    """``pibt-guided`` (one-shot): PIBT by guide cost with the swaps and the memory, the floor of
    ``Planner(tie_break="pibt", candidate_order="guided")``: it loads as a reference, solves the maze the
    memoryless floor loops in, and takes other steps than the floor by distance."""
    from scrimp_runtime.evaluation import load_reference
    from scrimp_runtime.planning import pibt
    from scrimp_runtime.world.families import family_map
    from scrimp_runtime.world.rules import ACTION_DELTAS
    from scrimp_runtime.world.scenario import random_instance_on

    solve = load_reference("pibt-guided")
    assert solve is pibt.solve_reference_guided
    for family, side, agents, seed in (("maze", 9, 4, 21), ("warehouse", 16, 24, 3)):
        instance = random_instance_on(family_map(family, side, seed), agents, seed)
        paths, solved = solve(instance, 200)
        assert solved and np.array_equal(paths[-1], instance.goals) and np.array_equal(paths[0], instance.starts)
        moves = paths[1:] - paths[:-1]
        actions = np.array([[pibt._ACTION_OF_DELTA[d[0] + 1, d[1] + 1] for d in step] for step in moves])
        for cells, step_actions in zip(paths[:-1], actions):
            assert check_joint_move(instance.grid, cells, step_actions).conflict_free
            assert not rotation_cycles(instance.grid, cells, step_actions).any()
        assert np.array_equal(cells + ACTION_DELTAS[step_actions], paths[-1])
    by_distance, _ = pibt.solve_reference_swap(instance, 200)
    assert not np.array_equal(by_distance, paths)  # the guide costs changed the steps


from scrimp_runtime.planning.pibt import StuckFirst, next_waits, outcome_codes  # noqa: E402

DEAD_END = """
#########
#.......#
#####...#
#####...#
#########
"""


def _dead_end_jam(stuck_first: StuckFirst | None, steps: int):
    """A one-lane dead end packed with two agents going out (deepest) and two going in (at its mouth), the two
    going in deciding first: each step ``(cells, ever on goal)``."""
    grid = GridMap.from_text(DEAD_END)
    distances = DistanceCache(grid)
    cells = np.array([[1, 1], [1, 2], [1, 3], [1, 4]])
    goals = np.array([[3, 7], [3, 6], [1, 1], [1, 2]])
    priorities = np.array([1.0, 2.0, 4.0, 3.0])  # fixed: the first one going in ranks highest
    waits, ever = np.zeros(4), np.zeros(4, dtype=bool)
    ids = np.arange(4)
    for t in range(steps):
        def settle(ranked, t=t, cells=cells):
            return shield(distances, cells, goals, None, ranked, seed=0, step=t)

        actions, first = settle(priorities) if stuck_first is None else stuck_first.settle(settle, ids, cells, goals, priorities, waits)
        moved = cells + np.array([[0, 0], [-1, 0], [1, 0], [0, -1], [0, 1]])[actions]
        assert check_joint_move(grid, cells, actions).conflict_free
        waits = next_waits(waits, outcome_codes(first, actions))
        cells = moved
        ever |= np.all(cells == goals, axis=1)
    return cells, ever


def test_a_packed_dead_end_stays_jammed_under_pibt_and_stuck_first_clears_it():
    start = np.array([[1, 1], [1, 2], [1, 3], [1, 4]])
    cells, ever = _dead_end_jam(None, 60)
    assert np.array_equal(cells, start) and not ever.any()  # nobody ever moves: the top agent's pushes all fail
    cells, ever = _dead_end_jam(StuckFirst(after=4), 60)
    assert ever.all()  # put first, the deepest agent pushes the line out; then everyone reaches its goal


def test_stuck_first_lets_go_of_an_agent_that_arrived_or_left():
    rule = StuckFirst(after=2)
    rule.agent, rule.goal = 7, (1, 1)
    seen = []

    def settle(ranked):
        seen.append(np.asarray(ranked).copy())
        return np.zeros(2, dtype=np.int64), np.zeros(2, dtype=np.int64)

    rule.settle(settle, np.array([3, 7]), np.array([[0, 0], [2, 2]]), np.array([[0, 1], [1, 1]]), np.array([5.0, 1.0]), np.zeros(2))
    assert seen[0].tolist() == [5.0, 6.0] and rule.agent == 7  # still on its way: ranked above everyone
    rule.settle(settle, np.array([3, 7]), np.array([[0, 0], [2, 2]]), np.array([[0, 1], [4, 4]]), np.array([5.0, 1.0]), np.zeros(2))
    assert seen[1].tolist() == [5.0, 1.0] and rule.agent is None  # its goal changed (it arrived): let go
