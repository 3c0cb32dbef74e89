"""The command line, the benchmark's output contract, and the package boundaries."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from scrimp_runtime import GridMap, load_instance
from scrimp_runtime.cli import main, render

ROOT = Path(__file__).resolve().parents[1]


def test_runtime_never_imports_torch():
    code = "import sys, scrimp_runtime, scrimp_runtime.cli, scrimp_runtime.env.environment; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    assert out.stdout.strip() == "False"


def test_top_level_packages_import():
    for name in ("scrimp_runtime", "exporter", "fleet_sim", "training"):
        module = __import__(name)
        assert module.__doc__


def test_builtin_maps_ship_as_package_data():
    import importlib.resources as resources

    names = sorted(p.name for p in resources.files("scrimp_runtime").joinpath("maps").iterdir())
    assert "warehouse.map" in names


def test_demo_json_reports_the_episode(capsys):
    assert main(["demo", "--agents", "6", "--seed", "3", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    metrics = result["metrics"]
    assert result["agents"] == 6 and result["map"] == "21x42"
    assert metrics["num_agents"] == 6
    assert 0 < metrics["max_reached"] <= 6
    assert metrics["episode_length"] == result["steps"] if metrics["solved"] else result["steps"] == 256
    assert metrics["makespan"] <= result["steps"]


def test_demo_human_output_shows_start_and_end(capsys):
    assert main(["demo", "--agents", "3", "--seed", "1", "--map", "empty-10"]) == 0
    out = capsys.readouterr().out
    assert "start:" in out and "EL " in out and "SR " in out
    assert out.count("\n") > 20  # two 10-row pictures


def test_instance_command_writes_loadable_files(tmp_path, capsys):
    prefix = tmp_path / "case"
    assert main(["instance", "--seed", "4", "--agents", "5", "--size", "12", "--density", "0.2", "--out", str(prefix), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    instance = load_instance(info["scen"], 5)
    assert instance.num_agents == 5 and instance.grid.shape == (12, 12)


def test_bad_input_exits_2_with_message(capsys):
    assert main(["demo", "--map", "no-such-map"]) == 2
    assert "unknown built-in map 'no-such-map'" in capsys.readouterr().err
    assert main(["demo", "--map", "empty-10", "--agents", "101"]) == 2
    assert "cannot place 101 agents" in capsys.readouterr().err


def test_help_is_there():
    with pytest.raises(SystemExit) as exit_info:
        main(["--help"])
    assert exit_info.value.code == 0


def test_render_marks_agents_goals_and_obstacles():
    grid = GridMap.from_text("..@\n...")
    picture = render(grid, np.array([[0, 0], [1, 2]]), np.array([[0, 0], [1, 0]]))
    assert picture == "A.@\n+.b"


def test_bench_world_prints_its_json_contract():
    command = [sys.executable, str(ROOT / "benchmarks" / "bench_world.py"), "--json", "--seconds", "0.2", "--repeats", "1", "--skip-large"]
    out = subprocess.run(command, capture_output=True, text=True, check=True, cwd=ROOT, timeout=120)
    result = json.loads(out.stdout)
    small, medium = result["cases"]
    assert small["agents"] == 16 and medium["agents"] == 128
    assert small["env_world_steps_per_second_1_world"] > 0
    assert small["env_world_steps_per_second_16_worlds"] > small["env_world_steps_per_second_1_world"]
    assert medium["execution_steps_per_second"] > 0


def test_bench_training_reports_rates_and_shares():
    pytest.importorskip("torch")
    command = [sys.executable, str(ROOT / "benchmarks" / "bench_training.py"), "--json", "--presets", "compact", "--worlds", "2", "--steps", "8"]
    out = subprocess.run(command, capture_output=True, text=True, check=True, cwd=ROOT, timeout=300)
    (case,) = json.loads(out.stdout)["cases"]
    assert case["preset"] == "compact" and case["rollout_agent_steps_per_second"] > 0 and case["learner_samples_per_second"] > 0
    assert set(case["rollout_share"]) == {"world", "observations", "blocking", "tie_breaking", "forward"}
    assert all(0 <= share <= 1 for share in case["rollout_share"].values())
    assert case["dominant_rollout_part"] in case["rollout_share"]


def test_bench_planner_reports_guided_traffic_the_forward_pass_and_both_thread_counts():
    command = [sys.executable, str(ROOT / "benchmarks" / "bench_planner.py"), "--json", "--model", "scrimp_runtime/models/default", "--guided",
               "--threads", "1,2", "--cases", "8/10/0.3", "--steps", "2", "--naive-max", "0"]
    out = subprocess.run(command, capture_output=True, text=True, check=True, cwd=ROOT, timeout=300)
    result = json.loads(out.stdout)
    assert result["guided"] is True and [c["threads"] for c in result["cases"]] == [1, 2]
    one, two = result["cases"]
    assert one["world"] == "10x10/30%" and one["forward_ms"] > 0 and one["step_vs_forward"] > 0
    assert two["speedup_vs_1_thread"] > 0 and "speedup_vs_1_thread" not in one
    assert one["agents_in_conflicts_per_step"] == two["agents_in_conflicts_per_step"]  # the same decisions on either thread count


def test_bench_lifelong_scale_runs_at_a_small_size_and_says_where_the_time_goes():
    command = [sys.executable, str(ROOT / "benchmarks" / "bench_lifelong_scale.py"), "--json", "--agents", "40", "--side", "20", "--steps", "6",
               "--comm-radius", "5"]
    result = json.loads(subprocess.run(command, capture_output=True, text=True, check=True, cwd=ROOT, timeout=300).stdout)
    assert result["agents"] == 40 and result["map"].startswith("warehouse 20x20") and result["comm_radius"] == 5.0
    for row in (result["planner"], result["pibt"]):
        assert row["median_ms"] > 0 and row["p99_ms"] >= row["median_ms"] and 0 <= row["free_flow_share"] <= 1
    assert 0 < result["planner"]["forward_share"] < 1 and 0 <= result["planner"]["settle_share"] < 1
    assert result["planner_vs_pibt"] > 0
    one_shot, p99 = result["planner"]["one_shot_steps"], result["planner"]["p99_lifelong_ms"]
    assert 0 <= one_shot <= 5 and (p99 is None) == (one_shot == 5)  # the steps before the first arrival settle one-shot


def test_the_guided_rule_moves_closer_nine_times_in_ten():
    import importlib.util

    import numpy as np

    from scrimp_runtime import GridMap, Planner

    spec = importlib.util.spec_from_file_location("bench_planner", ROOT / "benchmarks" / "bench_planner.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    planner = Planner(GridMap.builtin("empty-20"), seed=3)
    cells = np.array([[r, c] for r in range(0, 20, 2) for c in range(0, 20, 2)], dtype=np.int64)  # 100 agents
    goals = cells[::-1].copy()
    closer = 0
    for step in range(10):
        actions = module.guided_actions(planner, np.arange(100), cells, goals, step)
        after = cells + module.ACTION_DELTAS[actions]
        closer += int((np.abs(after - goals).sum(1) < np.abs(cells - goals).sum(1)).sum())
    assert 0.85 <= closer / 1000 <= 0.95  # 90% a closer move, and a uniform action is closer now and then too


def test_quality_families_sets_hold_the_families_they_name():
    import importlib.util

    spec = importlib.util.spec_from_file_location("quality_families", ROOT / "benchmarks" / "quality_families.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    tasks = module.families(2, 0)
    names = [name for name, _ in tasks]
    assert len(tasks) == 2 * 9 and names.count("held-out rooms 32x32 / 64 agents") == 2 and names.count("held-out maze 32x32 / 32 agents") == 2
    for name, instance in tasks:
        if name.startswith("held-out"):
            agents = int(name.split("/ ")[1].split()[0])
            assert instance.grid.shape == (32, 32) and instance.num_agents == agents and instance.grid.name.split("-")[0] in name
        if name.startswith("maze"):
            assert instance.grid.shape == (19, 19)
    assert [name for name, _ in module.families(1, 0, ("heldout",))] == [
        f"held-out {f} 32x32 / {n} agents" for f in module.FAMILIES for n in ((32, 64) if f == "maze" else (64,))]
    module._init(None)  # every model row runs (the bundled model) with the settling it names
    small = tasks[0][1]
    for method in module.SCRIMP_METHODS:
        family, name, solved, steps, soc = module._run(("maze", method, small))
        assert name == method and isinstance(solved, bool) and 0 < steps <= module.MAX_STEPS and steps <= soc <= steps * small.num_agents
    assert module.SCRIMP_METHODS["SCRIMP pibt sampled"] == ("pibt", False, None)
    assert module.SCRIMP_METHODS["SCRIMP pibt closer"] == ("pibt", None, "closer")
    for reference in ("pibt", "pibt-guided", "expert"):  # the expert answers with its outcome too (it once broke --expert)
        assert module._run(("maze", reference, small))[:2] == ("maze", reference)
    # the sum of costs against the expert's: over the instances both solve only (solved, steps, sum of costs)
    runs, expert = [(True, 10, 30), (False, 256, 999), (True, 12, 40)], [(True, 9, 20), (True, 9, 25), (False, 256, 50)]
    assert module.soc_against(runs, expert) == 1.5
    assert module.soc_against(runs[1:], expert[1:]) is None


def test_the_repository_explains_itself():
    """No file points readers to notes outside the repository; the docs it points to exist."""
    outside = ("PAPER" + ".md", "DESIGN" + ".md", "../" + "shared/", "scrimp-paper" + ".tex")
    files = [p for p in ROOT.rglob("*") if p.suffix in (".py", ".md", ".toml", ".sh") and ".venv" not in p.parts and p.is_file()]
    for path in files:
        text = path.read_text(errors="replace")
        assert not any(name in text for name in outside), path
    for page in ("docs/architecture.md", "docs/method.md", "docs/protocol.md"):
        assert (ROOT / page).is_file()


def test_the_compiled_parts_are_built_where_a_compiler_is():
    """The install builds every extension ``setup.py`` lists when a C compiler is there; they are
    optional, so a failed build would otherwise pass unnoticed (large maps would fall back to numpy's
    whole fields, every step's keyed draws to numpy's chain, its observations to numpy's channels, the
    shield to Python's PIBT, the joint-move check to numpy's, the guide searches to Python's Dijkstra)."""
    import importlib
    import re
    import shutil

    if shutil.which("cc") is None and shutil.which("gcc") is None:
        pytest.skip("no C compiler on this machine: the numpy forms are in use")
    names = re.findall(r'Extension\("([\w.]+)"', (ROOT / "setup.py").read_text())
    assert len(names) == 8, names
    for name in names:
        try:
            importlib.import_module(name)
        except ImportError:
            pytest.fail(f"the C extension {name} was not built: reinstall (pip install -e .) and read its build log")


def test_the_demo_help_says_it_runs_scrimp(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    text = capsys.readouterr().out
    assert "demo" in text and "with SCRIMP" in text and "greedy reference policy and print" not in text


def _cli_helps():
    """``(command, main, argv)`` of every command line of the project and each of its subcommands."""
    from fleet_sim.cli import main as fleet_sim
    from scrimp_runtime.evaluation import main as scrimp_eval
    from scrimp_runtime.fleet.cli import agent_main, fleet_main, router_main

    yield from [("scrimp-world", main, []), ("scrimp-world demo", main, ["demo"]), ("scrimp-world instance", main, ["instance"]),
                ("scrimp-world map", main, ["map"]), ("scrimp-eval", scrimp_eval, []), ("fleet-sim", fleet_sim, []),
                ("fleet-sim run", fleet_sim, ["run"]), ("scrimp-agent", agent_main, []), ("scrimp-router", router_main, []),
                ("scrimp-fleet", fleet_main, [])]
    yield from [(f"scrimp-fleet {sub}", fleet_main, [sub]) for sub in ("launch", "credentials", "manage", "judge")]
    try:
        import torch  # noqa: F401
    except ImportError:
        return
    from exporter.export import main as scrimp_export
    from training.cli import main as scrimp_train
    from training.expert.report import main as expert_report

    yield from [("scrimp-train", scrimp_train, []), ("scrimp-export", scrimp_export, []), ("expert report", expert_report, [])]
    yield from [(f"scrimp-train {sub}", scrimp_train, [sub]) for sub in ("plot", "weights", "relabel", "campaign")]


def _help_of(entry, capsys) -> str:
    _, command, argv = entry
    with pytest.raises(SystemExit) as exit_info:
        command([*argv, "--help"])
    assert exit_info.value.code == 0
    return capsys.readouterr().out


@pytest.mark.parametrize("entry", list(_cli_helps()), ids=lambda entry: entry[0])
def test_every_help_is_plain_text(entry, capsys):
    """The descriptions come from reST docstrings: no ``double backticks`` in what a person reads."""
    text = _help_of(entry, capsys)
    assert "usage:" in text and "``" not in text


def test_the_help_strips_markup_in_one_place():
    from scrimp_runtime.console import ArgumentParser, plain_text

    assert plain_text("``--out DIR`` writes ``results.json``") == "--out DIR writes results.json"
    parser = ArgumentParser(prog="tool", description="see ``a``")
    parser.add_subparsers().add_parser("sub", description="and ``b``").add_argument("--x", help="``c``")
    assert "``" not in parser.format_help() and type(parser._subparsers._group_actions[0].choices["sub"]) is ArgumentParser


@pytest.mark.parametrize("entry", [e for e in _cli_helps() if e[0] in ("scrimp-world", "scrimp-eval", "fleet-sim", "scrimp-train")],
                         ids=lambda entry: entry[0])
def test_the_help_examples_name_only_files_there_are(entry, capsys):
    """Every .map or .scen an example of a --help names is in the repository or written by an example above it
    (``scrimp-world instance --out PREFIX``), and the examples of the runtime's tools parse."""
    import re
    import shlex

    from fleet_sim.cli import build_parser as fleet_sim_parser
    from scrimp_runtime.cli import build_parser as world_parser
    from scrimp_runtime.evaluation import build_parser as eval_parser

    parsers = {"scrimp-world": world_parser, "scrimp-eval": eval_parser, "fleet-sim": fleet_sim_parser}
    written, examples = set(), 0
    for line in _help_of(entry, capsys).splitlines():
        if not line.startswith("    ") or line.split()[0] not in (*parsers, "scrimp-train"):
            continue
        words = shlex.split(re.sub(r"\[[^]]*\]", "", line.split("#")[0]))  # ([optional] words left out)
        examples += 1
        for word in words:
            if word.endswith((".map", ".scen")):
                assert word in written or (ROOT / word).is_file(), f"{line.strip()}: no file {word}"
        if words[0] in parsers:
            parsers[words[0]]().parse_args(words[1:])
        if words[:2] == ["scrimp-world", "instance"]:
            prefix = words[words.index("--out") + 1]
            written |= {f"{prefix}.map", f"{prefix}.scen"}
    assert examples >= 3


def test_value_ceiling_oracles_value_each_hypothesis_by_distance_and_run_every_method():
    """benchmarks/value_ceiling.py: its oracles value a hypothesis by the affected agents' BFS distances after
    the joint move (a move toward the goal above staying, the discounted form too), and a run has every row."""
    import importlib.util

    import numpy as np

    from scrimp_runtime import GridMap
    from scrimp_runtime.world.distance import DistanceCache
    from scrimp_runtime.world.hypothesis import DecisionState
    from scrimp_runtime.world.rules import RIGHT, STAY

    spec = importlib.util.spec_from_file_location("value_ceiling", ROOT / "benchmarks" / "value_ceiling.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    grid = GridMap(np.zeros((4, 4), dtype=bool))
    state = DecisionState(grid, DistanceCache(grid), np.array([[0, 0], [3, 3]]), np.array([[0, 3], [3, 0]]))
    joints = np.array([[RIGHT, STAY], [STAY, STAY]])
    for name, transform in module.ORACLES.items():
        (values,), calls, used = module.oracle(transform)(state, [(joints, np.array([0, 1]))], None, False, 2, {})
        assert values.shape == (2, 2) and values[0, 0] > values[1, 0] and values[0, 1] == values[1, 1], name
    assert module.ORACLES["oracle, distance"](np.array([2.0]))[0] == -2.0
    assert module.discounted(0.99)(np.array([1.0]))[0] == -0.3  # one step from the goal: one move reward
    doubled = module.scaled_heads(lambda *args: ([np.array([[1.0, -2.0]])], 1, 2), 2.0)
    (values,), calls, used = doubled(state, [], None, False, 2, {})
    assert values.tolist() == [[2.0, -4.0]] and (calls, used) == (1, 2)
    result = module.run(1, None, case_texts=("8/10/0.3",))
    assert list(result["methods"]) == ["random", "value", "oracle, discounted", "oracle, distance"]
    swept = module.run(2, None, case_texts=("8/10/0.3",), discounts=(0.95, 0.99), head_scales=(3.0,), planner_seeds=(0, 1))
    assert list(swept["methods"]) == ["random", "value", "value x 3", "oracle, discounted", "oracle, discounted 0.99", "oracle, distance"]
    for row in swept["methods"].values():  # a row is the mean of its planner seeds' runs
        assert len(row["sums"]) == 2 and row["sum"] == sum(row["sums"]) / 2 and row["sum"] == sum(row["SR"].values())
    assert result["methods"]["random"]["vs_random"] == 0.0
    assert all(0.0 <= row["sum"] <= 100.0 for row in result["methods"].values())


def test_value_ceiling_refuses_bad_discounts_and_scales(capsys):
    """benchmarks/value_ceiling.py: a discount outside (0, 1), a factor not above zero or a word is a usage error."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("value_ceiling", ROOT / "benchmarks" / "value_ceiling.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    for argv, message in ((["--discounts", "1.5"], "(0, 1)"), (["--discounts", "nan"], "finite"), (["--head-scales", "0"], "> 0"),
                          (["--head-scales", "two"], "comma-separated numbers"), (["--discounts", ","], "(0, 1)"),
                          (["--planner-seeds", "1.5"], "integers"), (["--planner-seeds", "-1"], "integers")):
        with pytest.raises(SystemExit) as exited:
            module.main(argv)
        assert exited.value.code == 2 and message in capsys.readouterr().err, argv
