"""Lifelong runs (scrimp_runtime/world/tasks.py, scrimp_runtime/planning/lifelong.py): task streams that no
planner influences, throughput counted exactly, every joint move checked, the free-flow bound."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from scrimp_runtime import GridMap, Planner, random_instance_on
from scrimp_runtime.errors import ScrimpError
from scrimp_runtime.planning.lifelong import GuidedPIBTStepper, LaCAMStepper, PIBTStepper, PlannerStepper, run_lifelong
from scrimp_runtime.world.distance import DistanceCache
from scrimp_runtime.world.families import family_map
from scrimp_runtime.world.tasks import TaskStream, free_flow_arrivals

CORRIDOR = GridMap.from_text(".....\n")


class _Fixed(TaskStream):
    """A hand-made stream: agent k's goals cycle through ``cycle[k]``."""

    def __init__(self, grid, starts, cycle):
        super().__init__(grid, starts, seed=0)
        self.cycle = cycle

    def goal(self, agent, index):
        return self.cycle[agent][index % len(self.cycle[agent])]


def _walker(grid):
    """A stepper for one agent: one cell along a shortest path (no team, no conflicts)."""
    distances = DistanceCache(grid)

    def step(cells, goals, t):
        here, goal = tuple(cells[0]), tuple(goals[0])
        best = min(((here[0] + dr, here[1] + dc) for dr, dc in ((0, 0), (-1, 0), (1, 0), (0, -1), (0, 1))
                    if 0 <= here[0] + dr < grid.height and 0 <= here[1] + dc < grid.width and not grid.obstacles[here[0] + dr, here[1] + dc]),
                   key=lambda c: int(distances.distances(np.array([goal]), np.array([c]))[0]))
        return np.array([best])

    return step


def test_throughput_on_a_hand_made_stream_is_counted_exactly():
    stream = _Fixed(CORRIDOR, np.array([[0, 0]]), {0: [(0, 4), (0, 0)]})
    result = run_lifelong(_walker(CORRIDOR), CORRIDOR, np.array([[0, 0]]), stream, steps=10)
    assert result.arrivals.tolist() == [2]  # at steps 4 and 8; the third goal would need step 12
    assert result.throughput == pytest.approx(0.2) and result.free_flow.tolist() == [2] and result.free_flow_share == 1.0
    assert result.starved == 0
    assert run_lifelong(_walker(CORRIDOR), CORRIDOR, np.array([[0, 0]]), stream, steps=3).starved == 1


def test_a_task_stream_is_keyed_stays_in_the_agents_region_and_never_repeats_the_goal_before():
    grid = GridMap.from_text("...#..\n...#..\n...#.#\n")  # two regions; (2, 5) is a wall
    starts = np.array([[0, 0], [0, 4], [1, 1]])
    stream = TaskStream(grid, starts, seed=3)
    again = TaskStream(grid, starts, seed=3)
    labels = grid.components()
    for k in range(3):
        goals = [stream.goal(k, j) for j in range(40)]
        assert goals == [again.goal(k, j) for j in reversed(range(40))][::-1]  # in any order of asking
        assert all(labels[g] == labels[tuple(starts[k])] for g in goals)
        assert goals[0] != tuple(starts[k]) and all(a != b for a, b in zip(goals, goals[1:]))
    assert [stream.goal(0, j) for j in range(40)] != [TaskStream(grid, starts, seed=4).goal(0, j) for j in range(40)]
    assert len({stream.goal(1, j) for j in range(40)}) == 5  # its region's five cells, all drawn


def test_a_task_stream_is_the_same_in_another_process():
    code = ("import json; from scrimp_runtime import GridMap; from scrimp_runtime.world.tasks import TaskStream\n"
            "import numpy as np; g = GridMap.builtin('warehouse')\n"
            "s = TaskStream(g, np.array([[0, 0], [5, 1]]), seed=11)\n"
            "print(json.dumps([[list(s.goal(k, j)) for j in range(20)] for k in range(2)]))")
    grid = GridMap.builtin("warehouse")
    stream = TaskStream(grid, np.array([[0, 0], [5, 1]]), seed=11)
    there = json.loads(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout)
    assert there == [[list(stream.goal(k, j)) for j in range(20)] for k in range(2)]


def test_an_agent_alone_in_a_one_cell_region_gets_no_task_and_bad_streams_are_refused():
    grid = GridMap.from_text(".#..\n##..\n")
    stream = TaskStream(grid, np.array([[0, 0], [0, 2]]), seed=0)
    assert not stream.has_tasks(0) and stream.goal(0, 5) == (0, 0) and stream.has_tasks(1)
    assert free_flow_arrivals(DistanceCache(grid), stream, 50)[0] == 0
    with pytest.raises(ScrimpError, match="free cells"):
        TaskStream(grid, np.array([[0, 1]]), seed=0)
    with pytest.raises(ScrimpError, match="on the map"):
        TaskStream(grid, np.array([[5, 0]]), seed=0)
    with pytest.raises(ScrimpError, match="seed"):
        TaskStream(grid, np.array([[0, 0]]), seed=1.5)
    with pytest.raises(ScrimpError, match="not in this stream"):
        stream.goal(2, 0)


def test_every_planner_of_a_comparison_gets_the_same_tasks():
    grid = family_map("warehouse", 24, 5)
    instance = random_instance_on(grid, 24, seed=5)
    seen = {}
    for name, stepper in (("pibt", PIBTStepper(grid)), ("shield", PlannerStepper(Planner(grid, seed=0, tie_break="pibt")))):
        goals_seen = [[] for _ in range(24)]

        def recording(cells, goals, t, stepper=stepper, goals_seen=goals_seen):
            for k, g in enumerate(goals.tolist()):
                if not goals_seen[k] or goals_seen[k][-1] != tuple(g):
                    goals_seen[k].append(tuple(g))
            return stepper(cells, goals, t)

        result = run_lifelong(recording, grid, instance.starts, TaskStream(grid, instance.starts, 5), steps=60)
        seen[name] = (goals_seen, result)
    stream = TaskStream(grid, instance.starts, 5)
    for name, (goals_seen, result) in seen.items():
        for k in range(24):  # each agent worked through a prefix of its own stream, one goal per arrival
            assert goals_seen[k] == [stream.goal(k, j) for j in range(len(goals_seen[k]))]
            assert result.arrivals[k] <= len(goals_seen[k]) <= result.arrivals[k] + 1  # (an arrival at the last step: its next goal unseen)
    assert seen["pibt"][1].arrivals.sum() > 0 and seen["shield"][1].arrivals.sum() > 0


def test_a_planner_reset_after_a_lifelong_run_moves_as_a_fresh_one():
    """The default settling turns lifelong at the first new goal and starts its guidance then; after reset()
    the team is one-shot again, and the guidance must stay untouched until the team turns lifelong again,
    as a fresh planner's is (it was updated in the one-shot steps, and the lifelong moves differed)."""
    grid = family_map("warehouse", 20, 1)
    instance = random_instance_on(grid, 24, seed=1)

    def moves(planner):
        stepper, seen = PlannerStepper(planner), []  # (PlannerStepper resets the planner)

        def recording(cells, goals, t):
            seen.append(stepper(cells, goals, t))
            return seen[-1]

        result = run_lifelong(recording, grid, instance.starts, TaskStream(grid, instance.starts, 1), steps=32)
        return np.array(seen), result

    used = Planner(grid, seed=0)
    _, first = moves(used)
    assert first.arrivals.sum() > 0 and len(used.guidance) > 0  # the run turned lifelong and guided
    again, _ = moves(used)
    fresh, _ = moves(Planner(grid, seed=0))
    assert np.array_equal(again, fresh)


def test_the_default_settling_puts_a_gridlocked_agent_first_and_the_gridlock_clears():
    """Seed 5's instance 2 of the 64-agent mazes: without pibt.StuckFirst 16 agents never arrive (a packed
    one-lane dead end); with it, as Planner settles lifelong runs by default, every agent arrives."""
    instance = parse_lifelong_case("maze/21/64").instances(3, 5)[2]
    starved = {}
    for on in (False, True):
        planner = Planner(instance.grid, seed=0)
        stepper = PlannerStepper(planner)
        if not on:
            planner.stuck_first.after = 10**9  # never put first
        stream = TaskStream(instance.grid, instance.starts, instance.seed, first=instance.goals)
        starved[on] = run_lifelong(stepper, instance.grid, instance.starts, stream, 256).starved
    assert starved[False] >= 10 and starved[True] == 0


def test_a_joint_move_the_rules_forbid_stops_the_run_with_the_step_named():
    grid = GridMap.from_text("...\n...\n")
    starts = np.array([[0, 0], [0, 1]])
    stream = TaskStream(grid, starts, seed=0)
    with pytest.raises(ScrimpError, match="step 0: agent 0 moves .* more than one cell"):
        run_lifelong(lambda c, g, t: np.array([[1, 1], [0, 1]]), grid, starts, stream, steps=3)
    with pytest.raises(ScrimpError, match="step 0: the stepper's joint move has a conflict"):
        run_lifelong(lambda c, g, t: np.array([[0, 1], [0, 0]]), grid, starts, stream, steps=3)  # a swap
    with pytest.raises(ScrimpError, match="answered"):
        run_lifelong(lambda c, g, t: np.array([[0, 0]]), grid, starts, stream, steps=3)
    with pytest.raises(ScrimpError, match="steps >= 1"):
        run_lifelong(lambda c, g, t: c, grid, starts, stream, steps=0)


STEPPERS = {
    "pibt": lambda grid: PIBTStepper(grid),
    "lacam": lambda grid: LaCAMStepper(grid),
    "pibt-guided": lambda grid: GuidedPIBTStepper(grid),
    "SCRIMP auto": lambda grid: PlannerStepper(Planner(grid, seed=0)),
    "SCRIMP lacam": lambda grid: PlannerStepper(Planner(grid, seed=0, tie_break="lacam")),
    "SCRIMP pibt": lambda grid: PlannerStepper(Planner(grid, seed=0, tie_break="pibt")),
    "SCRIMP pibt closer": lambda grid: PlannerStepper(Planner(grid, seed=0, tie_break="pibt", candidate_order="closer")),
}


@settings(max_examples=16, deadline=None)
@given(seed=st.integers(0, 2**31), family=st.sampled_from(["maze", "warehouse", "city", "rooms"]), agents=st.integers(2, 40),
       method=st.sampled_from(sorted(STEPPERS)))
def test_every_lifelong_joint_move_is_legal_and_no_agent_beats_its_free_flow(seed, family, agents, method):
    grid = family_map(family, 16, seed)
    agents = min(agents, len(grid.free_cells()) // 3)
    instance = random_instance_on(grid, agents, seed)
    result = run_lifelong(STEPPERS[method](grid), grid, instance.starts, TaskStream(grid, instance.starts, seed), steps=30)  # checks every move
    assert (result.arrivals <= result.free_flow).all()  # alone on shortest paths is the most any agent can do


# ---------------------------------------------------------------------------- scrimp-eval --lifelong
from scrimp_runtime.evaluation import LifelongCase, evaluate_lifelong, lifelong_cases, main as eval_main, parse_lifelong_case  # noqa: E402


def test_lifelong_cases_parse_and_regenerate_bit_identically():
    assert parse_lifelong_case("warehouse/40/128") == LifelongCase("warehouse", 40, 128)
    assert parse_lifelong_case("random/20/64/0.3") == LifelongCase("random", 20, 64, 0.3)
    for bad, words in (("warehouse/40", "FAMILY/SIDE/AGENTS"), ("forest/40/8", "family must be one of"), ("maze/5/8", "side must be >= 9"),
                       ("random/20/8", "FAMILY/SIDE/AGENTS"), ("maze/21/x", r"'maze/21/x': the number of agents must be >= 1 \(an integer\), got 'x'"),
                       ("random/20/8/1.5", "density")):
        with pytest.raises(ScrimpError, match=words):
            parse_lifelong_case(bad)
    case = LifelongCase("maze", 21, 16)
    first, again = case.instances(3, 0), case.instances(3, 0)
    assert [i.seed for i in first] == [i.seed for i in again] and all(i.seed < 2**32 for i in first)  # held out: training uses bit 62
    assert all((a.grid.obstacles == b.grid.obstacles).all() and (a.starts == b.starts).all() for a, b in zip(first, again))
    assert len({i.grid.obstacles.tobytes() for i in first}) == 3  # a new map per instance
    assert {c.family for c in lifelong_cases()} == {"warehouse", "maze", "random", "rooms", "city"}


def test_scrimp_eval_lifelong_reports_throughput_beside_its_floor(capsys, tmp_path):
    argv = ["--lifelong", "--lifelong-case", "warehouse/16/10", "--lifelong-case", "random/12/6/0.2", "--episodes", "2", "--steps", "24",
            "--no-progress", "--json", "--reference", "lacam", "--out", str(tmp_path)]
    assert eval_main(argv) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["mode"] == "lifelong" and result["steps"] == 24
    rows = {(r["method"], r["case"]): r for r in result["cases"]}
    assert set(rows) == {(m, c) for m in ("SCRIMP", "pibt", "lacam") for c in ("warehouse 16x16 / 10 agents", "random 12x12 20% / 6 agents")}
    for row in rows.values():
        assert 0 < row["throughput"] <= row["free_flow_throughput"] and 0 < row["free_flow_share"] <= 1 and row["episodes"] == 2
    assert (tmp_path / "results.json").exists() and "| SCRIMP | warehouse 16x16 / 10 agents |" in (tmp_path / "results.md").read_text()


def test_scrimp_eval_lifelong_refuses_what_it_cannot_run(capsys):
    for argv, words in ((["--lifelong", "--paper"], "not with --paper"), (["--lifelong", "--reference", "expert", "--lifelong-case", "maze/9/2"],
                        "no lifelong form of the reference planner 'expert'"), (["--lifelong", "--steps", "0"], "--steps must be >= 1"),
                        (["--lifelong-case", "maze/9"], "a lifelong case is")):
        assert eval_main(argv + ["--no-progress"]) == 2
        assert words in capsys.readouterr().err


def test_lifelong_rows_are_the_same_in_one_process_and_in_two():
    cases = [(case, case.instances(2, 4)) for case in (LifelongCase("rooms", 16, 8),)]
    one = evaluate_lifelong(cases, None, steps=20, workers=1, progress=False)
    two = evaluate_lifelong(cases, None, steps=20, workers=2, progress=False)
    strip = [{k: v for k, v in row.items() if k != "seconds_per_step"} for row in one]
    assert strip == [{k: v for k, v in row.items() if k != "seconds_per_step"} for row in two]
