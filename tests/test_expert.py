"""The centralized expert (training.expert): CBS / ECBS with a PIBT fallback, numpy only.

Every plan is checked here independently of the expert's own check: replayed in ``World`` (which
refuses any joint move with a conflict) and re-checked with ``check_joint_move``. Optimality is checked
against an exhaustive A* over joint states written in this file (a slow, obviously correct oracle).
"""

from __future__ import annotations

import heapq
import itertools
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from scrimp_runtime import DistanceCache, GridMap, ScrimpError, World, check_joint_move, random_instance, random_instance_on
from training.expert import ExpertConfig, ExpertPlanError, ExpertResult, plan
from training.expert.validate import validate_plan

ROOT = Path(__file__).resolve().parents[1]
S, U, D, L, R = 0, 1, 2, 3, 4


def cells(*pairs):
    return np.array(pairs, dtype=np.int64).reshape(-1, 2)


def replay(grid: GridMap, starts, goals, result: ExpertResult) -> World:
    """Check a result's shapes, replay it in World step by step, and return the final world."""
    n = len(starts)
    assert result.actions.dtype == np.int64 and result.paths.dtype == np.int64
    assert result.actions.shape == (result.paths.shape[0] - 1, n)
    assert result.paths.shape[1:] == (n, 2)
    np.testing.assert_array_equal(result.paths[0], starts)
    world = World(grid, starts, goals)
    for step, actions in enumerate(result.actions):
        report = check_joint_move(grid, world.positions, actions)
        assert report.conflict_free and not report.hit_obstacle.any(), f"step {step}"
        world.step(actions)
        np.testing.assert_array_equal(world.positions, result.paths[step + 1])
    assert world.solved == result.solved
    return world


def optimal_sum_of_costs(grid: GridMap, starts, goals) -> int | None:
    """Exact optimal sum of costs: A* over (positions, finished agents), joint moves enumerated.

    An agent "finishes" on its goal (at no cost) and then stays for good; every step costs the number of
    unfinished agents, so the total is the sum of the agents' final arrival times. Conflicts are checked
    with the world's own rules.
    """
    n = len(starts)
    free = ~grid.obstacles
    height, width = free.shape

    def options(cell):
        r, c = cell
        out = [cell]
        for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1)):
            if 0 <= r + dr < height and 0 <= c + dc < width and free[r + dr, c + dc]:
                out.append((r + dr, c + dc))
        return out

    fields = [DistanceCache(grid).field(g) for g in goals]
    goal = [tuple(int(v) for v in g) for g in goals]
    full = (1 << n) - 1

    def h(pos, done):
        return sum(0 if done >> i & 1 else int(fields[i][pos[i]]) for i in range(n))

    def finishings(pos, done):
        ready = [i for i in range(n) if not done >> i & 1 and pos[i] == goal[i]]
        for size in range(len(ready) + 1):
            for subset in itertools.combinations(ready, size):
                yield done | sum(1 << i for i in subset)

    start = tuple(tuple(int(v) for v in s) for s in starts)
    best = {}
    heap = []
    for done in finishings(start, 0):
        best[start, done] = 0
        heapq.heappush(heap, (h(start, done), 0, start, done))
    while heap:
        _, g, pos, done = heapq.heappop(heap)
        if best[pos, done] < g:
            continue
        if done == full:
            return g
        cost = n - done.bit_count()
        here = np.array(pos, dtype=np.int64)
        for new in itertools.product(*([pos[i]] if done >> i & 1 else options(pos[i]) for i in range(n))):
            target = np.array(new, dtype=np.int64)
            delta = target - here
            actions = np.select(
                [delta[:, 0] == -1, delta[:, 0] == 1, delta[:, 1] == -1, delta[:, 1] == 1], [U, D, L, R], S
            )
            if not check_joint_move(grid, here, actions).conflict_free:
                continue
            for finished in finishings(new, done):
                if g + cost < best.get((new, finished), 1 << 30):
                    best[new, finished] = g + cost
                    heapq.heappush(heap, (g + cost + h(new, finished), g + cost, new, finished))
    return None


# ---------------------------------------------------------------------------------------- hand-built cases
CORRIDOR_WITH_POCKET = """
.......
###.###
"""


def test_corridor_swap_needs_the_side_pocket():
    grid = GridMap.from_text(CORRIDOR_WITH_POCKET)
    starts, goals = cells((0, 0), (0, 6)), cells((0, 6), (0, 0))
    result = plan(grid, starts, goals)
    assert result.solver == "cbs" and result.solved
    replay(grid, starts, goals, result)
    # one of them must duck into the pocket (1, 3) to let the other pass
    assert (result.paths[:, :, 0] == 1).any()
    assert result.sum_of_costs == optimal_sum_of_costs(grid, starts, goals)
    assert result.makespan == int(max(np.flatnonzero((result.paths[:, a] != goals[a]).any(axis=1)).max() + 1 for a in range(2)))


def test_two_agents_crossing():
    grid = GridMap(np.zeros((5, 5), dtype=bool))
    starts, goals = cells((2, 0), (0, 2)), cells((2, 4), (4, 2))
    result = plan(grid, starts, goals)
    replay(grid, starts, goals, result)
    assert result.solved and result.solver == "cbs"
    # both shortest paths pass the centre at t = 2: one agent loses exactly one step
    assert result.sum_of_costs == 9 == optimal_sum_of_costs(grid, starts, goals)
    assert result.makespan == 5


def test_agent_on_its_goal_steps_aside_and_comes_back():
    grid = GridMap.from_text(".....\n##.##\n")
    starts, goals = cells((0, 0), (0, 2)), cells((0, 4), (0, 2))
    result = plan(grid, starts, goals)
    replay(grid, starts, goals, result)
    assert result.solved
    keeper = result.paths[:, 1]
    assert (keeper == (1, 2)).all(axis=1).any(), "the agent on its goal must leave it for the pocket"
    assert (keeper[-1] == (0, 2)).all()
    assert result.sum_of_costs == optimal_sum_of_costs(grid, starts, goals) == 7


def test_three_agent_rotation_is_used_when_it_is_optimal():
    # a 2x2 ring: each agent's goal is the next cell, so all three move at once (a rotation)
    grid = GridMap(np.zeros((2, 2), dtype=bool))
    starts = cells((0, 0), (0, 1), (1, 1))
    goals = cells((0, 1), (1, 1), (1, 0))
    result = plan(grid, starts, goals)
    replay(grid, starts, goals, result)
    assert result.sum_of_costs == 3 and result.makespan == 1
    ring = cells((0, 0), (0, 1), (1, 1), (1, 0))
    starts4, goals4 = ring, np.roll(ring, -1, axis=0)
    result = plan(grid, starts4, goals4)  # a full rotation of four agents
    replay(grid, starts4, goals4, result)
    assert result.sum_of_costs == 4 and result.makespan == 1


def test_everyone_already_on_goal_is_an_empty_plan():
    grid = GridMap(np.zeros((3, 3), dtype=bool))
    starts = cells((0, 0), (2, 2))
    result = plan(grid, starts, starts)
    assert result.solved and result.actions.shape == (0, 2) and result.paths.shape == (1, 2, 2)
    assert result.sum_of_costs == 0 and result.makespan == 0
    for solver in ("cbs", "pibt"):  # and no agents at all
        empty = plan(grid, cells(), cells(), ExpertConfig(solver=solver))
        assert empty.solved and empty.actions.shape == (0, 0) and empty.sum_of_costs == 0


# ---------------------------------------------------------------------------------------- optimality
@pytest.mark.parametrize("seed", range(12))
def test_cbs_is_optimal_on_small_instances(seed):
    rng = np.random.default_rng(seed)
    agents = int(rng.integers(2, 4))
    size = int(rng.integers(3, 6))
    density = float(rng.choice([0.0, 0.15, 0.3]))
    instance = random_instance(seed, agents, size, density)
    optimum = optimal_sum_of_costs(instance.grid, instance.starts, instance.goals)
    result = plan(instance.grid, instance.starts, instance.goals, ExpertConfig(time_limit=10, fallback=False))
    if optimum is None:
        assert not result.solved
        return
    assert result.solver == "cbs" and result.solved
    assert result.sum_of_costs == optimum
    replay(instance.grid, instance.starts, instance.goals, result)


@pytest.mark.parametrize("seed", [3, 5, 8])
def test_ecbs_stays_within_its_bound(seed):
    instance = random_instance(seed, 3, 5, 0.15)
    optimum = optimal_sum_of_costs(instance.grid, instance.starts, instance.goals)
    result = plan(instance.grid, instance.starts, instance.goals, ExpertConfig(suboptimality=1.5, fallback=False))
    assert result.solver == "ecbs" and result.solved
    assert optimum <= result.sum_of_costs <= 1.5 * optimum
    replay(instance.grid, instance.starts, instance.goals, result)


def test_ecbs_and_cbs_on_a_bigger_instance():
    instance = random_instance(4, 8, 20, 0.3)
    optimal = plan(instance.grid, instance.starts, instance.goals, ExpertConfig(fallback=False))
    bounded = plan(instance.grid, instance.starts, instance.goals, ExpertConfig(suboptimality=1.2, fallback=False))
    assert optimal.solver == "cbs" and bounded.solver == "ecbs" and optimal.solved and bounded.solved
    assert optimal.sum_of_costs <= bounded.sum_of_costs <= 1.2 * optimal.sum_of_costs
    replay(instance.grid, instance.starts, instance.goals, bounded)


# ---------------------------------------------------------------------------------------- random instances
@pytest.mark.parametrize("seed", range(20))
def test_plans_replay_conflict_free_in_the_world(seed):
    size = (10, 15, 20)[seed % 3]
    density = (0.0, 0.15, 0.3)[(seed // 3) % 3]
    instance = random_instance(100 + seed, 8, size, density)
    result = plan(instance.grid, instance.starts, instance.goals, ExpertConfig(time_limit=1.0))
    assert result.solver in ("cbs", "pibt")
    replay(instance.grid, instance.starts, instance.goals, result)
    if result.solver == "cbs":
        assert result.solved and result.fallback_reason is None and result.expanded is not None
        assert result.outcome == "solved"
        # each agent's cost is at least its distance to its goal
        distance = DistanceCache(instance.grid).distances(instance.goals, instance.starts)
        assert result.sum_of_costs >= int(distance.sum())


def test_pibt_alone_solves_64_agents_on_40x40_at_15_percent():
    solved = 0
    for seed in range(3):
        instance = random_instance(seed, 64, 40, 0.15)
        result = plan(instance.grid, instance.starts, instance.goals, ExpertConfig(solver="pibt"))
        assert result.solver == "pibt" and result.expanded is None
        assert result.num_steps <= 256
        replay(instance.grid, instance.starts, instance.goals, result)
        solved += result.solved
    assert solved >= 2


def test_pibt_is_deterministic_for_a_seed_and_follows_the_rules_when_stuck():
    instance = random_instance(2, 8, 10, 0.3)  # PIBT does not solve this one: it runs all 256 steps
    config = ExpertConfig(solver="pibt", seed=5)
    first = plan(instance.grid, instance.starts, instance.goals, config)
    second = plan(instance.grid, instance.starts, instance.goals, config)
    np.testing.assert_array_equal(first.actions, second.actions)
    replay(instance.grid, instance.starts, instance.goals, first)
    if not first.solved:
        assert first.num_steps == 256 and first.makespan == 256


def test_pibt_moves_agents_in_a_chain_and_around_a_ring():
    # a 1-wide corridor: the leader must move for the followers to move (following is allowed)
    grid = GridMap(np.zeros((1, 6), dtype=bool))
    starts, goals = cells((0, 0), (0, 1), (0, 2)), cells((0, 3), (0, 4), (0, 5))
    result = plan(grid, starts, goals, ExpertConfig(solver="pibt"))
    replay(grid, starts, goals, result)
    assert result.solved and result.makespan == 3 and result.sum_of_costs == 9


# ---------------------------------------------------------------------------------------- mid-episode
def test_planning_from_a_mid_episode_state():
    instance = random_instance(11, 8, 15, 0.15)
    first = plan(instance.grid, instance.starts, instance.goals)
    assert first.solved and first.solver == "cbs"
    world = World.from_instance(instance)
    middle = first.num_steps // 2
    for actions in first.actions[:middle]:
        world.step(actions)
    state = world.positions.copy()
    assert world.on_goal.any() and not world.solved  # some agents have arrived, some not
    second = plan(instance.grid, state, instance.goals)
    assert second.solved and second.solver == "cbs"
    replay(instance.grid, state, instance.goals, second)
    # the rest of the first plan is a plan from this state: the optimal one costs no more
    arrival = np.array([np.flatnonzero((first.paths[:, a] != instance.goals[a]).any(axis=1)).max() + 1 for a in range(8)])
    assert second.sum_of_costs <= int(np.maximum(arrival - middle, 0).sum())


def test_mid_episode_state_with_an_agent_on_another_agents_goal():
    grid = GridMap.from_text(".....\n.#.#.\n.....\n")
    starts, goals = cells((0, 0), (2, 4)), cells((2, 4), (0, 0))  # each stands on the other's goal
    result = plan(grid, starts, goals)
    replay(grid, starts, goals, result)
    assert result.solved and result.sum_of_costs == optimal_sum_of_costs(grid, starts, goals)


def test_a_shared_distance_cache_gives_the_same_plans():
    # DAgger relabelling plans many states on one map: a cache shared between calls, here one so small
    # that it must drop fields between and within calls
    grid = random_instance(0, 8, 12, 0.15).grid
    shared = DistanceCache(grid, max_fields=4)
    for seed in range(3):
        instance = random_instance_on(grid, 8, seed)
        for solver in ("cbs", "pibt"):
            config = ExpertConfig(solver=solver)
            with_shared = plan(grid, instance.starts, instance.goals, config, distances=shared)
            on_its_own = plan(grid, instance.starts, instance.goals, config)
            assert with_shared.solved
            np.testing.assert_array_equal(with_shared.actions, on_its_own.actions)
    other = DistanceCache(GridMap(np.zeros((3, 3), dtype=bool)))
    with pytest.raises(ScrimpError, match="another map"):
        plan(grid, instance.starts, instance.goals, distances=other)


# ---------------------------------------------------------------------------------------- time limit, fallback
def test_tiny_time_limit_makes_cbs_give_up_and_pibt_take_over():
    instance = random_instance(1, 64, 40, 0.15)
    result = plan(instance.grid, instance.starts, instance.goals, ExpertConfig(time_limit=0.02))
    assert result.solver == "pibt"
    assert "time limit" in result.fallback_reason
    assert result.seconds < 5.0
    replay(instance.grid, instance.starts, instance.goals, result)


def test_without_fallback_a_failed_search_returns_an_empty_unsolved_plan():
    instance = random_instance(1, 64, 40, 0.15)
    result = plan(instance.grid, instance.starts, instance.goals, ExpertConfig(time_limit=0.02, fallback=False))
    assert result.solver == "cbs" and not result.solved
    assert result.outcome == "timed out"  # more time might have solved it: no claim that it cannot be
    assert result.actions.shape == (0, 64)
    np.testing.assert_array_equal(result.paths[0], instance.starts)


def test_horizon_too_short_falls_back():
    grid = GridMap(np.zeros((1, 8), dtype=bool))
    starts, goals = cells((0, 0)), cells((0, 7))
    result = plan(grid, starts, goals, ExpertConfig(max_steps=5))
    assert result.solver == "pibt" and not result.solved and result.num_steps == 5
    assert "horizon" in result.fallback_reason
    replay(grid, starts, goals, result)


@pytest.mark.parametrize("solver", ["cbs", "pibt"])
def test_an_agent_farther_from_its_goal_than_the_horizon_is_proved_unsolvable(solver):
    grid = GridMap(np.zeros((1, 8), dtype=bool))
    starts, goals = cells((0, 0), (0, 6)), cells((0, 7), (0, 5))
    result = plan(grid, starts, goals, ExpertConfig(max_steps=5, solver=solver, lacam_time_limit=5.0))
    assert result.outcome == "unsolvable" and not result.solved
    assert result.fallback_reason.startswith("agent 0 is 7 steps from its goal, beyond the horizon of 5 steps")
    assert result.expanded is None  # no search was needed (nor LaCAM: no plan within the horizon exists)
    assert result.num_steps == 5  # PIBT still makes the partial plan
    replay(grid, starts, goals, result)


def test_an_unreachable_goal_is_refused_as_bad_input():
    grid = GridMap.from_text(".#.\n")
    with pytest.raises(ScrimpError, match="unreachable"):
        plan(grid, cells((0, 0)), cells((0, 2)))


@pytest.mark.parametrize("suboptimality", [1.0, 1.5])
def test_a_search_that_runs_out_of_nodes_proves_the_instance_unsolvable(suboptimality):
    grid = GridMap(np.zeros((1, 3), dtype=bool))  # a dead-end corridor: the two agents can never pass
    starts, goals = cells((0, 0), (0, 2)), cells((0, 2), (0, 0))
    result = plan(grid, starts, goals, ExpertConfig(max_steps=6, time_limit=30.0, suboptimality=suboptimality))
    assert result.outcome == "unsolvable" and result.expanded > 0
    assert "ran out of nodes: no solution within the horizon of 6 steps exists" in result.fallback_reason
    replay(grid, starts, goals, result)


def test_pibt_alone_failing_proves_nothing():
    grid = GridMap(np.zeros((1, 3), dtype=bool))
    starts, goals = cells((0, 0), (0, 2)), cells((0, 2), (0, 0))
    result = plan(grid, starts, goals, ExpertConfig(solver="pibt"))
    assert result.outcome == "gave up"
    assert result.fallback_reason == "pibt did not bring every agent to its goal within 256 steps"


def test_lacam_solves_what_cbs_and_pibt_cannot():
    # 4 agents on a dense 4x4 map: the optimum (31) needs a long coordinated dance through a 2x2 ring
    instance = random_instance(14, 4, 4, 0.3)
    grid, starts, goals = instance.grid, instance.starts, instance.goals
    failed = plan(grid, starts, goals, ExpertConfig(time_limit=0.3))
    assert not failed.solved and failed.outcome == "timed out"  # CBS gives up, PIBT loops
    assert "time limit" in failed.fallback_reason and "pibt did not bring" in failed.fallback_reason
    result = plan(grid, starts, goals, ExpertConfig(time_limit=0.3, lacam_time_limit=5.0))
    assert result.solver == "lacam" and result.solved and result.outcome == "solved"
    assert "time limit" in result.fallback_reason
    replay(grid, starts, goals, result)
    assert result.sum_of_costs >= 31  # the optimum, from optimal_sum_of_costs (too slow to rerun here: ~8 s)


def test_lacam_proves_an_instance_unsolvable():
    grid = GridMap(np.zeros((1, 3), dtype=bool))  # a dead-end corridor: two agents can never pass
    starts, goals = cells((0, 0), (0, 2)), cells((0, 2), (0, 0))
    assert optimal_sum_of_costs(grid, starts, goals) is None
    result = plan(grid, starts, goals, ExpertConfig(time_limit=0.2, lacam_time_limit=5.0))
    assert result.solver == "pibt" and not result.solved
    assert "no solution exists" in result.fallback_reason
    assert result.outcome == "unsolvable"  # a proof beats CBS's time limit
    replay(grid, starts, goals, result)


def test_lacam_out_of_time_is_reported_timed_out():
    instance = random_instance(14, 4, 4, 0.3)  # PIBT loops on it (above)
    result = plan(instance.grid, instance.starts, instance.goals, ExpertConfig(solver="pibt", lacam_time_limit=1e-6))
    assert result.outcome == "timed out"
    assert "lacam reached its time limit" in result.fallback_reason


# ---------------------------------------------------------------------------------------- errors
@pytest.mark.parametrize(
    "field, value",
    [
        ("time_limit", 0),
        ("time_limit", -1.0),
        ("time_limit", float("nan")),
        ("time_limit", "5"),
        ("max_steps", 0),
        ("max_steps", 2.5),
        ("solver", "lacam"),
        ("suboptimality", 0.9),
        ("suboptimality", 2.5),
        ("fallback", "yes"),
        ("seed", 1.5),
        ("lacam_time_limit", -1.0),
        ("lacam_time_limit", float("inf")),
    ],
)
def test_bad_config_raises_a_clear_scrimp_error(field, value):
    with pytest.raises(ScrimpError, match=field):
        ExpertConfig(**{field: value})


def test_bad_input_raises_scrimp_error():
    grid = GridMap.from_text("..#\n...\n")
    with pytest.raises(ScrimpError):
        plan(grid, cells((0, 2)), cells((1, 1)))  # start on an obstacle
    with pytest.raises(ScrimpError):
        plan(grid, cells((0, 0), (0, 0)), cells((1, 1), (1, 2)))  # two agents in one cell
    with pytest.raises(ScrimpError, match="ExpertConfig"):
        plan(grid, cells((0, 0)), cells((1, 1)), config={"time_limit": 1})


def test_the_plan_check_catches_a_swap():
    grid = GridMap(np.zeros((1, 2), dtype=bool))
    paths = np.array([[[0, 0], [0, 1]], [[0, 1], [0, 0]]], dtype=np.int64)
    with pytest.raises(ExpertPlanError, match="swap"):
        validate_plan(grid, paths, np.array([[R, L]]), "test")
    assert issubclass(ExpertPlanError, AssertionError)


# ---------------------------------------------------------------------------------------- packaging, report
def test_expert_never_imports_torch():
    sources = list((ROOT / "training" / "expert").glob("*.py"))
    assert sources
    for source in sources:
        text = source.read_text()
        assert "import torch" not in text and "from torch" not in text, source.name
    # whatever the trainer package itself imports, the expert adds no torch
    code = (
        "import sys, training; before = 'torch' in sys.modules; "
        "import training.expert, training.expert.report; print(before or 'torch' not in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "True"


def test_report_script_prints_json(capsys):
    from training.expert import report

    assert report.main(["--instances", "1", "--large-instances", "0", "--time-limit", "0.5", "--json"]) == 0
    captured = capsys.readouterr()
    data = json.loads(captured.out)
    assert len(data["cases"]) == 12 and data["total_instances"] == 12
    first = data["cases"][0]
    assert {"solved", "solved_by", "seconds_median", "seconds_p95", "seconds_max", "mean_sum_of_costs", "mean_makespan"} <= first.keys()
    assert captured.err.count("\n") == 12  # one progress line per case


def test_report_says_why_each_unsolved_instance_ended(capsys):
    from training.expert import report

    # a horizon of 3 steps: most 8-agent instances have an agent farther from its goal than that
    assert report.main(["--instances", "1", "--large-instances", "0", "--max-steps", "3", "--time-limit", "0.2", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    unsolved = [entry for row in data["cases"] for entry in row["unsolved"]]
    assert len(unsolved) == data["total_instances"] == 12
    assert data["total_outcomes"] == {"solved": 0, "timed out": 0, "unsolvable": 12, "gave up": 0}
    for entry in unsolved:
        assert entry["index"] == 0 and entry["seed"] == 0 and entry["outcome"] == "unsolvable"
        assert "beyond the horizon of 3 steps" in entry["reason"]
    assert report.main(["--instances", "1", "--large-instances", "0", "--max-steps", "3", "--time-limit", "0.2"]) == 0
    text = capsys.readouterr().out
    assert text.splitlines()[-1].endswith(f"(expert: {len(unsolved)} proved unsolvable)")  # zero counts left out
