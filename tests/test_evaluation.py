"""scrimp-eval: seeded instance sets, the table, the command line (a random model; quality is issue 5's)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from scrimp_runtime.evaluation import Case, main, paper_cases, parse_case
from scrimp_runtime.world.scenario import load_instance

torch = pytest.importorskip("torch")
from exporter.export import export_package  # noqa: E402
from training.network import SCRIMPNet, network_config  # noqa: E402


@pytest.fixture(scope="module")
def package(tmp_path_factory):
    torch.manual_seed(0)
    folder = tmp_path_factory.mktemp("eval") / "model"
    export_package(SCRIMPNet(network_config("compact")), folder)
    return folder


def test_instance_sets_regenerate_bit_identically():
    case = parse_case("8/10/0.3")
    a, b = case.instances(5, 0), case.instances(5, 0)
    assert all(x == y for x, y in zip(a, b))
    assert not all(x == y for x, y in zip(a, case.instances(5, 1)))
    assert len(paper_cases()) == 18 and paper_cases()[0] == Case(8, 10, 0.0)
    with pytest.raises(Exception, match="AGENTS/SIDE/DENSITY"):
        parse_case("8x10")


def test_cli_writes_json_markdown_and_instances(package, tmp_path, capsys):
    out = tmp_path / "out"
    code = main(["--model", str(package), "--case", "4/8/0.0", "--case", "4/8/0.3", "--episodes", "2", "--expert",
                 "--out", str(out), "--write-instances", str(tmp_path / "sets"), "--no-progress"])
    assert code == 0
    result = json.loads((out / "results.json").read_text())
    rows = result["cases"]
    assert [r["method"] for r in rows] == ["SCRIMP", "SCRIMP", "pibt", "pibt", "expert", "expert"]
    assert all(r["episodes"] == 2 for r in rows)
    assert rows[4]["SR"] == 100.0 and rows[4]["CO"] == 0.0  # the expert solves these small instances
    assert rows[2]["CO"] == 0.0  # PIBT never bumps into an obstacle
    assert rows[4]["outcomes"] == {"solved": 2, "timed out": 0, "unsolvable": 0, "gave up": 0} and rows[4]["unsolved"] == []
    assert "outcomes" not in rows[0]  # the model's rows have none
    assert "| SCRIMP | 4 agents / 8x8 / 0% |" in (out / "results.md").read_text()
    assert "EL: episode length in steps, over the solved episodes only" in (out / "results.md").read_text()
    written = sorted(p.name for p in (tmp_path / "sets").iterdir())
    assert len(written) == 8  # 2 cases x 2 episodes x (.map + .scen)
    again = Case(4, 8, 0.0).instances(2, 0)[0]
    assert load_instance(tmp_path / "sets" / written[1], 4) == again  # the first .scen of the first case


def test_cli_errors(capsys):
    assert main(["--episodes", "1"]) == 2
    assert "nothing to evaluate" in capsys.readouterr().err
    assert main(["--scen", "x.scen"]) == 2
    assert "--scen needs --map" in capsys.readouterr().err
    for case in ("8/10/nan", "8/10/1.5", "0/10/0.1", "8/1/0.1", "8/10"):
        assert main(["--case", case, "--episodes", "1"]) == 2
        assert "case" in capsys.readouterr().err
    assert main(["--case", "4/8/0.0", "--episodes", "1", "--reference", "no-such-planner", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "no reference planner 'no-such-planner' is installed" in err and "expert" in err  # lists what is


def test_bad_team_sizes_with_scenario_files_are_refused(tmp_path, capsys):
    from scrimp_runtime import random_instance

    random_instance(1, 4, 8, 0.1).save(tmp_path / "case")
    for agents, message in (("x", "comma-separated list of team sizes"), ("4,0", "team sizes must be >= 1")):
        assert main(["--map", str(tmp_path / "case.map"), "--scen", str(tmp_path / "case.scen"), "--agents", agents]) == 2
        assert message in capsys.readouterr().err


def test_the_expert_is_found_through_its_entry_point():
    from scrimp_runtime.evaluation import load_reference, reference_planners
    from training.expert.reference import solve

    assert reference_planners()["expert"].value == "training.expert.reference:solve"
    assert load_reference("expert") is solve


def test_expert_row_matches_a_hand_computed_episode(package):
    from scrimp_runtime import GridMap, Instance
    from scrimp_runtime.evaluation import evaluate_cases

    # a corridor with a side pocket: agent 0 goes (0,0)->(0,4) in 4 moves; agent 1 is already on its goal
    grid = GridMap.from_text(".....\n.@@@.")
    instance = Instance(grid, np.array([[0, 0], [1, 4]]), np.array([[0, 4], [1, 4]]))
    rows = evaluate_cases([(Case(2, 5, 0.3, "hand"), [instance])], package, expert=True, progress=False)
    expert = rows[1]
    assert expert["method"] == "expert" and expert["episodes"] == 1
    assert expert["EL"] == 4 and expert["SR"] == 100.0 and expert["MR"] == 2 and expert["CO"] == 0.0
    assert expert["sum_of_costs"] == 4 and expert["makespan"] == 4 and expert["ISR"] == 1.0
    scrimp = rows[0]
    assert scrimp["method"] == "SCRIMP" and 1 <= scrimp["MR"] <= 2 and scrimp["episodes"] == 1


def test_reference_rows_say_why_each_unsolved_instance_ended(package, monkeypatch):
    from scrimp_runtime import GridMap, Instance, evaluation
    from training.expert import reference

    monkeypatch.setattr(evaluation, "MAX_STEPS", 8)
    monkeypatch.setattr(reference, "TIME_LIMIT", 1e-6)  # CBS stops at once; PIBT still plans
    monkeypatch.setattr(reference, "LACAM_TIME_LIMIT", 0.0)  # (LaCAM would prove the second unsolvable: test_expert)
    instances = [
        Instance(GridMap(np.zeros((5, 5), dtype=bool)), np.array([[0, 0], [4, 4]]), np.array([[0, 4], [4, 0]])),  # easy
        Instance(GridMap(np.zeros((1, 3), dtype=bool)), np.array([[0, 0], [0, 2]]), np.array([[0, 2], [0, 0]])),  # no passing
        Instance(GridMap(np.zeros((2, 12), dtype=bool)), np.array([[0, 0], [1, 0]]), np.array([[0, 11], [1, 1]])),  # 11 > 8 steps
    ]
    rows = evaluation.evaluate_cases([(Case(2, 12, 0.0, "hand"), instances)], package, expert=True, references=("pibt",), progress=False)
    pibt, expert = rows[1], rows[2]
    assert expert["method"] == "expert" and expert["outcomes"] == {"solved": 1, "timed out": 1, "unsolvable": 1, "gave up": 0}
    timed_out, unsolvable = expert["unsolved"]
    assert timed_out["index"] == 1 and timed_out["seed"] is None and timed_out["outcome"] == "timed out"
    assert timed_out["reason"].startswith("cbs reached its time limit")
    assert unsolvable["index"] == 2 and unsolvable["outcome"] == "unsolvable"
    assert unsolvable["reason"].startswith("agent 0 is 11 steps from its goal, beyond the horizon of 8 steps")
    # a planner that only says (paths, solved) proves nothing: its failures "gave up"
    assert pibt["outcomes"] == {"solved": 1, "timed out": 0, "unsolvable": 0, "gave up": 2}
    assert [entry["reason"] for entry in pibt["unsolved"]] == [None, None]
    table = evaluation.markdown_table(rows)
    assert "- expert, hand: 1 solved, 1 timed out, 1 proved unsolvable\n" in table
    assert "- pibt, hand: 1 solved, 2 gave up\n" in table
    assert "- SCRIMP" not in table


@pytest.mark.parametrize(
    "answer, message",
    [
        ((False, "gave up"), "returns \\(paths, solved\\) or \\(paths, solved, outcome, reason\\), got 3 items"),
        ((False, "lost", None), "one of solved, timed out, unsolvable, gave up.*got 'lost'"),
        ((False, "solved", None), "'solved' exactly when solved; got 'solved' with solved=False"),
        ((True, "timed out", None), "got 'timed out' with solved=True"),
    ],
)
def test_a_reference_planners_bad_outcome_is_refused(monkeypatch, answer, message):
    from scrimp_runtime import GridMap, Instance, ScrimpError, evaluation

    instance = Instance(GridMap(np.zeros((1, 2), dtype=bool)), np.array([[0, 0]]), np.array([[0, 1]]))
    paths = np.array([[[0, 0]], [[0, 1]]])
    monkeypatch.setitem(evaluation._WORKER, "reference", lambda instance, max_steps: (paths, *answer))
    with pytest.raises(ScrimpError, match=message):
        evaluation._run_reference(instance)


def test_two_workers_give_the_same_results_as_one(package):
    from scrimp_runtime.evaluation import evaluate_cases

    cases = [(Case(4, 8, 0.15), Case(4, 8, 0.15).instances(3, 2))]
    one = evaluate_cases(cases, package, workers=1, progress=False)
    two = evaluate_cases(cases, package, workers=2, progress=False)
    keys = ("EL", "MR", "CO", "SR", "ISR", "sum_of_costs", "makespan")
    assert [{k: r[k] for k in keys} for r in one] == [{k: r[k] for k in keys} for r in two]


def test_hold_goals_reaches_the_planner_and_the_report(capsys):
    from scrimp_runtime.evaluation import evaluate_cases

    case = Case(32, 20, 0.3)
    cases = [(case, case.instances(3, 0))]
    keys = ("EL", "MR", "sum_of_costs", "makespan")
    # (under the candidate order "policy": the shield's own order, "closer", never puts a draw off the goal first)
    default, held, sampled = (evaluate_cases(cases, None, tie_break="pibt", hold_goals=h, candidate_order="policy", progress=False, references=())[0]
                              for h in (None, True, False))
    assert {k: default[k] for k in keys} == {k: held[k] for k in keys} != {k: sampled[k] for k in keys}
    for flag, expected in ((["--hold-goals", "off"], False), ([], True)):
        assert main(["--case", "4/8/0.0", "--episodes", "1", "--tie-break", "pibt", "--no-baseline", "--json", "--no-progress", *flag]) == 0
        assert json.loads(capsys.readouterr().out)["hold_goals"] is expected
    assert main(["--case", "4/8/0.0", "--episodes", "1", "--tie-break", "value", "--no-baseline", "--json", "--no-progress"]) == 0
    assert json.loads(capsys.readouterr().out)["hold_goals"] is False


def test_bundled_model_loads_and_keeps_its_quality_floor():
    """A regression guard for the shipped model: measured 95% SR on this set when it was bundled."""
    from scrimp_runtime import GridMap, Planner, load_model
    from scrimp_runtime.evaluation import evaluate_cases

    model = load_model(None)
    assert model.info.path.name == "default" and model.info.fov == 3
    assert Planner(GridMap.builtin("empty-10")).model.info.path == model.info.path  # model=None: the bundled one
    case = Case(8, 10, 0.15)
    (row,) = evaluate_cases([(case, case.instances(20, 0))], None, progress=False)
    assert row["SR"] >= 90.0


def test_bundled_model_keeps_its_crowded_floor_under_the_shield():
    """The shield's regression guard where it is most crowded: the first 10 instances of the paper's
    256 / 40x40 / 15% set gave 80% solved with goals held (the default) and 50% with sampled goals."""
    from scrimp_runtime.evaluation import evaluate_cases

    case = Case(256, 40, 0.15)
    (row,) = evaluate_cases([(case, case.instances(10, 0))], None, tie_break="pibt", progress=False)
    assert row["SR"] >= 70.0


def test_help_explains_the_columns(capsys):
    from scrimp_runtime.evaluation import main

    with pytest.raises(SystemExit):
        main(["--help"])
    text = capsys.readouterr().out
    assert "over the solved episodes only" in text and "makespan: the largest of those" in text


def _row(method: str, outcomes: dict) -> dict:
    """A summary row as evaluate_cases gives one, with ``outcomes`` counted for a reference planner."""
    unsolved = [{"index": 0, "seed": 0, "outcome": name, "reason": None} for name, count in outcomes.items() if name != "solved" for _ in range(count)]
    return {"method": method, "case": "hand", "EL": 5.0, "EL_std": 0.0, "MR": 2.0, "MR_std": 0.0, "CO": 0.0, "CO_std": 0.0, "SR": 90.0,
            "ISR": 1.0, "sum_of_costs": 8.0, "makespan": 5.0, "seconds_per_step": 0.001,
            "outcomes": dict.fromkeys(("solved", "timed out", "unsolvable", "gave up"), 0) | outcomes, "unsolved": unsolved}


def test_the_heading_of_the_unsolved_says_only_what_its_lines_count():
    from scrimp_runtime.evaluation import markdown_table

    table = markdown_table([_row("pibt", {"solved": 9, "gave up": 1}), _row("expert", {"solved": 9, "timed out": 1})])
    heading = next(line for line in table.splitlines() if line.startswith("Unsolved"))
    assert "unsolvable" not in heading and "no plan within the step limit exists" not in heading  # neither was proved unsolvable
    assert "gave up: " in heading and "timed out: " in heading and "a plan may exist" in heading
    table = markdown_table([_row("expert", {"solved": 9, "unsolvable": 1})])
    heading = next(line for line in table.splitlines() if line.startswith("Unsolved"))
    assert "proved unsolvable: no plan within the step limit exists" in heading and "gave up" not in heading


def test_a_built_in_map_with_team_sizes_is_evaluated_on_random_starts_and_goals(capsys):
    """``scrimp-eval --map warehouse --agents 16`` (it said "nothing to evaluate"): --episodes instances per team size."""
    from scrimp_runtime import GridMap, random_instance_on

    assert main(["--map", "warehouse", "--agents", "16,8", "--episodes", "2", "--no-baseline", "--json", "--no-progress"]) == 0
    rows = json.loads(capsys.readouterr().out)["cases"]
    assert [(r["case"], r["agents"], r["episodes"]) for r in rows] == [("warehouse / 16 agents", 16, 2), ("warehouse / 8 agents", 8, 2)]
    assert all(r["MR"] > 0 for r in rows)
    grid = GridMap.builtin("warehouse")
    seed = Case(16, max(grid.shape), float(grid.obstacles.mean()), "warehouse / 16 agents").seed(0)
    assert random_instance_on(grid, 16, seed) == random_instance_on(grid, 16, seed)  # (keyed: the set regenerates)
    assert main(["--map", "warehouse", "--episodes", "1"]) == 2
    assert "--map needs --agents" in capsys.readouterr().err
    assert main(["--agents", "16", "--episodes", "1"]) == 2
    assert "--agents needs --map: a built-in map (" in capsys.readouterr().err


def test_a_case_that_cannot_be_read_names_its_wrong_field():
    from scrimp_runtime.errors import ScrimpError

    for text, message in (("32/30/03", "case '32/30/03': the density must be a fraction in [0, 1) (0.3 for 30% obstacles), got '03'"),
                          ("x/30/0.3", "case 'x/30/0.3': the number of agents must be >= 1 (an integer), got 'x'"),
                          ("8/1/0.3", "case '8/1/0.3': the side must be >= 2 (an integer), got '1'")):
        with pytest.raises(ScrimpError) as error:
            parse_case(text)
        assert str(error.value) == message


def test_progress_into_a_log_file_is_one_line_per_finished_case(capsys):
    """stderr not a terminal (a log file; capsys is none): no carriage returns, a line as each case ends."""
    assert main(["--case", "2/5/0.0", "--case", "3/6/0.0", "--episodes", "2", "--no-baseline"]) == 0
    err = capsys.readouterr().err
    assert "\r" not in err
    assert err.splitlines() == ["SCRIMP: 2 agents / 5x5 / 0% done (2/4 episodes)", "SCRIMP: 3 agents / 6x6 / 0% done (4/4 episodes)"]


def test_the_pogema_input_where_pogema_is_not_installed_says_how_to_install_it(tmp_path, capsys):
    import importlib.util

    if importlib.util.find_spec("pogema_toolbox") is not None:
        pytest.skip("POGEMA is installed here: tests/test_pogema_toolbox.py runs the input")
    (tmp_path / "config.yaml").write_text("environment: {on_target: nothing}\n")
    assert main(["--pogema", str(tmp_path / "config.yaml"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "pip install 'scrimp[pogema]'" in err and "scripts/setup_pogema.sh" in err
