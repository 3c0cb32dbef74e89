"""The real-time LaCAM core (scrimp_runtime/planning/lookahead.py): complete where PIBT circles, every
step a joint move robots can drive, the budget honoured, the same moves from the same inputs."""

from __future__ import annotations

import gc
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from scrimp_runtime import GridMap
from scrimp_runtime.planning.lookahead import RealTimeLaCAM
from scrimp_runtime.planning.pibt import _actions_into, priority_fractions, run_pibt
from scrimp_runtime.world.distance import DistanceCache
from scrimp_runtime.world.rules import check_joint_move, rotation_cycles
from scrimp_runtime.world.scenario import random_instance, random_instance_on


def walk(grid: GridMap, starts, goals, *, seed: int = 0, steps: int = 200, node_budget: int = 64, ms_budget=None):
    """Step the search from ``starts`` until every agent is on its goal (or ``steps``); check every joint move.
    Returns (steps taken or None, the cells per step)."""
    distances = DistanceCache(grid)
    graph = distances.graph
    starts, goals = np.asarray(starts, dtype=np.int64), np.asarray(goals, dtype=np.int64)
    search = RealTimeLaCAM(distances, goals, seed=seed, node_budget=node_budget, ms_budget=ms_budget)
    position = graph.index[starts[:, 0], starts[:, 1]]
    goal_ids = graph.index[goals[:, 0], goals[:, 1]]
    priorities = priority_fractions(seed, np.arange(len(starts)))
    history = [graph.cells[position]]
    for t in range(steps):
        if (position == goal_ids).all():
            return t, history
        following = search.step(position, priorities, step=t)
        cells, after = graph.cells[position], graph.cells[following]
        assert (np.abs(after - cells).sum(axis=1) <= 1).all(), "a move of more than one cell"
        actions = _actions_into(after, cells)
        report = check_joint_move(grid, cells, actions)
        assert report.conflict_free and not report.hit_obstacle.any(), (t, cells.tolist(), after.tolist())
        assert not rotation_cycles(grid, cells, actions).any(), (t, cells.tolist(), after.tolist())
        position = following
        history.append(after)
    return None, history


DEAD_END = GridMap.from_text(".....\n##.##\n##.##\n")  # a corridor with a dead end two cells deep


@pytest.mark.parametrize("seed", range(12))
def test_two_agents_trading_places_in_a_two_cell_dead_end_are_solved_where_pibt_circles(seed):
    starts, goals = [(2, 2), (1, 2)], [(1, 2), (2, 2)]  # both must back out first
    _, solved = run_pibt(DistanceCache(DEAD_END), np.array(starts), np.array(goals), 200, seed=seed, rotations=False)
    assert not solved
    taken, _ = walk(DEAD_END, starts, goals, seed=seed)
    assert taken is not None and taken <= 20


CORRIDOR = GridMap.from_text("#.#####\n.......\n###.###\n")  # a one-cell corridor with two pockets


@pytest.mark.parametrize("seed", range(8))
def test_a_corridor_crossed_both_ways_past_agents_resting_on_their_goals_is_solved(seed):
    starts = [(1, 0), (1, 6), (1, 2), (1, 4)]  # 0 and 1 cross the corridor; 2 and 3 rest on their goals in it
    goals = [(1, 6), (1, 0), (1, 2), (1, 4)]
    taken, _ = walk(CORRIDOR, starts, goals, seed=seed, steps=400)
    assert taken is not None


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), agents=st.integers(2, 10), density=st.sampled_from([0.0, 0.2, 0.35]))
def test_every_step_is_a_joint_move_robots_can_drive(seed, agents, density):
    instance = random_instance(seed=seed, num_agents=agents, size=9, density=density)
    walk(instance.grid, instance.starts, instance.goals, seed=seed, steps=40, node_budget=16)  # the checks are in walk


def test_a_step_keeps_to_its_millisecond_budget():
    grid = GridMap.builtin("warehouse")
    instance = random_instance_on(grid, 96, seed=3)
    distances = DistanceCache(grid)
    graph = distances.graph
    search = RealTimeLaCAM(distances, instance.goals, seed=3, node_budget=10**6, ms_budget=20.0)
    position = graph.index[instance.starts[:, 0], instance.starts[:, 1]]
    priorities = priority_fractions(3, np.arange(96))
    spent = []
    gc.collect()  # the suite's earlier garbage is not this step's: a collection of it took 0.6 s inside one step here
    for t in range(8):
        began = time.perf_counter()
        position = search.step(position, priorities, step=t)
        spent.append(time.perf_counter() - began)
    # the budget plus one configuration generated past it (PIBT over 96 agents) and the step's own work
    assert max(spent) < 0.020 + 0.060, spent


def test_the_same_inputs_give_the_same_moves_and_a_changed_configuration_starts_a_new_search():
    instance = random_instance_on(GridMap.builtin("empty-10"), 8, seed=5)
    _, first = walk(instance.grid, instance.starts, instance.goals, seed=5, steps=30)
    _, again = walk(instance.grid, instance.starts, instance.goals, seed=5, steps=30)
    assert len(first) == len(again) and all(np.array_equal(a, b) for a, b in zip(first, again))
    distances = DistanceCache(instance.grid)
    graph = distances.graph
    search = RealTimeLaCAM(distances, instance.goals, seed=5)
    position = graph.index[instance.starts[:, 0], instance.starts[:, 1]]
    search.step(position, np.zeros(8))
    first_root = search.stack[0]
    search.step(position, np.zeros(8))  # not where the last step sent the team (it stood still): a new search from there
    root = search.current
    while root.parent is not None:
        root = root.parent
    assert root is not first_root and root.config == tuple(int(v) for v in position)


def test_budgets_are_checked():
    distances = DistanceCache(GridMap.builtin("empty-10"))
    with pytest.raises(ValueError, match="node_budget"):
        RealTimeLaCAM(distances, np.array([[0, 0]]), seed=0, node_budget=0)
    with pytest.raises(ValueError, match="ms_budget"):
        RealTimeLaCAM(distances, np.array([[0, 0]]), seed=0, ms_budget=0)


# ---------------------------------------------------------------------------- as Planner's settling mode "lacam"
from scrimp_runtime import Planner  # noqa: E402
from scrimp_runtime.planning.planner import Team  # noqa: E402


def test_planner_trades_places_in_the_dead_end_for_every_seed_with_the_lookahead_and_with_the_shield_where_plain_pibt_circles():
    starts, goals = np.array([(2, 2), (1, 2)]), np.array([(1, 2), (2, 2)])
    lookahead = [Planner(DEAD_END, seed=seed, tie_break="lacam").solve(starts, goals, max_steps=60).metrics for seed in range(8)]
    assert all(m.solved and m.makespan <= 20 for m in lookahead), lookahead
    shield = [Planner(DEAD_END, seed=seed, tie_break="pibt").solve(starts, goals, max_steps=60).metrics for seed in range(8)]
    assert all(m.solved and m.makespan <= 20 for m in shield), shield  # (every agent may swap: pibt.SwapRule)
    assert not any(run_pibt(DistanceCache(DEAD_END), starts, goals, 60, seed=seed, rotations=False)[1] for seed in range(8))


def test_planner_keeps_its_search_while_the_robots_follow_and_starts_again_when_one_does_not():
    instance = random_instance_on(GridMap.builtin("empty-10"), 6, seed=9)
    planner = Planner(instance.grid, seed=9, tie_break="lacam")
    cells = {k: tuple(int(v) for v in instance.starts[k]) for k in range(6)}
    goals = {k: tuple(int(v) for v in instance.goals[k]) for k in range(6)}
    decisions = planner.step({k: (cells[k], goals[k]) for k in cells})
    search = planner._search
    cells = {k: d.next_cell for k, d in decisions.items()}
    decisions = planner.step({k: (cells[k], goals[k]) for k in cells})  # followed: the same search goes on
    assert planner._search is search
    moving = next(k for k, d in decisions.items() if d.next_cell != cells[k])
    cells = {k: (cells[k] if k == moving else d.next_cell) for k, d in decisions.items()}  # one robot held back
    planner.step({k: (cells[k], goals[k]) for k in cells})
    root = search.current
    while root.parent is not None:
        root = root.parent
    graph = planner.distances.graph
    stand = tuple(int(graph.index[cells[k]]) for k in sorted(cells))
    assert planner._search is search and root.config == stand  # a new search, from where they stand
    planner.reset()
    assert planner._search is None


def test_rows_whose_policy_is_all_on_stay_never_move_in_the_lookahead():
    grid = GridMap.builtin("empty-10")
    planner = Planner(grid, seed=0, tie_break="lacam")
    ids = np.array([0, 1, 2])
    cells = np.array([(0, 0), (0, 1), (5, 5)])  # agent 0 must pass the blocked cell (0, 1) on the top row to reach (0, 4)
    goals = np.array([(0, 4), (0, 1), (9, 9)])
    n = 3
    policies = np.full((n, 5), 0.2)
    policies[1] = (1.0, 0, 0, 0, 0)  # a blocked cell: it cannot be pushed
    team = Team(np.zeros(n, np.int64), policies, np.zeros(n), np.zeros((n, 64), np.float32), np.zeros((n, 64), np.float32),
                np.zeros((n, 64), np.float32), None, np.zeros(n))
    from scrimp_runtime.world.episodic_buffer import EpisodicBuffer

    team.buffer = EpisodicBuffer(n)
    team.buffer.reset(cells)
    for step in range(12):
        settled = planner.settle(ids, cells, goals, team, step)
        assert tuple(settled.targets[1]) == (0, 1)
        cells = settled.targets


def test_the_lookahead_decides_alike_in_another_process():
    """Keyed: a fresh interpreter (its own hash seed, its own heap) takes the very joint moves of this one."""
    import subprocess
    import sys

    code = ("import json; from scrimp_runtime import GridMap, Planner, random_instance_on\n"
            "i = random_instance_on(GridMap.builtin('warehouse'), 48, seed=12)\n"
            "r = Planner(i.grid, seed=5, tie_break='lacam').solve(i.starts, i.goals, max_steps=40)\n"
            "print(json.dumps(r.actions.tolist()))")
    instance = random_instance_on(GridMap.builtin("warehouse"), 48, seed=12)
    here = Planner(instance.grid, seed=5, tie_break="lacam").solve(instance.starts, instance.goals, max_steps=40).actions.tolist()
    import json
    import os

    env = dict(os.environ, PYTHONHASHSEED="123")
    there = json.loads(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env).stdout)
    assert there == here and len(here) == 40


def test_a_planner_step_with_a_time_budget_stays_within_it_plus_a_forward_pass():
    """An unbounded node budget with ``lookahead_ms``: each step is bounded by the milliseconds, one forward
    pass of the team and one configuration generated past the deadline (with room for a loaded machine)."""
    instance = random_instance_on(GridMap.builtin("warehouse"), 96, seed=3)
    planner = Planner(instance.grid, seed=3, tie_break="lacam", lookahead_nodes=10**6, lookahead_ms=15.0)
    cells = instance.starts.copy()
    spent = []
    gc.collect()  # the suite's earlier garbage is not this step's: a full collection of it took 0.75 s inside one step on CI
    for _ in range(6):
        began = time.perf_counter()
        decisions = planner.step({k: (tuple(cells[k]), tuple(instance.goals[k])) for k in range(96)})
        spent.append(time.perf_counter() - began)
        cells = np.array([decisions[k].next_cell for k in range(96)])
    assert planner._search.expanded > 6 * 64  # the milliseconds bounded the search, not a node count
    assert max(spent) < 0.015 + 0.080, spent
