"""pogema-toolbox runs the registered algorithm end to end; scrimp-eval --pogema reads the same config's
instances and reports POGEMA's definitions beside ours; the README's and docs' POGEMA blocks run as written.

In .venv-pogema (scripts/setup_pogema.sh; scripts/test.sh runs them there); skipped where the toolbox is
not installed.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pogema")
pytest.importorskip("pogema_toolbox")
import yaml  # noqa: E402
from pogema_toolbox.evaluator import evaluation  # noqa: E402

from scrimp_runtime.evaluation import main as scrimp_eval  # noqa: E402
from scrimp_runtime.integrations.pogema import ScrimpPolicy, global_state_env, register  # noqa: E402
from scrimp_runtime.integrations.pogema.toolbox import algorithm_config  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
MARKDOWN = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]

ENVIRONMENT = {"name": "Environment", "on_target": "nothing", "max_episode_steps": 48, "observation_type": "POMAPF",
               "collision_system": "soft", "size": 10, "density": 0.2, "obs_radius": 3,
               "num_agents": {"grid_search": [4, 8]}, "seed": {"grid_search": [0, 1]}}


def evaluation_config(**algorithm) -> dict:
    return {"environment": dict(ENVIRONMENT), "algorithms": {
        "SCRIMP": {"name": "SCRIMP", "parallel_backend": "sequential"} | algorithm,
        "PIBT": {"name": "SCRIMP", "planner": "pibt", "parallel_backend": "sequential"} | algorithm}}


def _to_stderr(message) -> None:
    sys.__stderr__.write(str(message))


@pytest.fixture(autouse=True)
def toolbox_logger():
    """The toolbox logs through a sink it keeps (and hands to its Dask workers, pickled): not pytest's capture of the test."""
    from pogema_toolbox.registry import ToolboxRegistry

    ToolboxRegistry.setup_logger(level="WARNING", sink=_to_stderr)


def by_case(results: list[dict], algorithm: str) -> dict:
    """The toolbox's results of ``algorithm``, averaged per team size (its tabular view drops the seed)."""
    cases: dict[int, list[dict]] = {}
    for result in results:
        if result["algorithm"] == algorithm:
            cases.setdefault(result["env_grid_search"]["num_agents"], []).append(result["metrics"])
    return {n: {key: float(np.mean([m[key] for m in metrics])) for key in metrics[0]} for n, metrics in sorted(cases.items())}


def test_the_toolbox_runs_the_registered_algorithm_and_scrimp_eval_reads_the_same_instances(tmp_path, capsys):
    register()
    results = evaluation(evaluation_config(), eval_dir=tmp_path / "out")
    assert {r["algorithm"] for r in results} == {"SCRIMP", "PIBT"} and len(results) == 8
    assert json.loads((tmp_path / "out" / "SCRIMP.json").read_text()) == [r for r in results if r["algorithm"] == "SCRIMP"]
    toolbox = {"SCRIMP": by_case(results, "SCRIMP"), "pibt": by_case(results, "PIBT")}
    assert toolbox["SCRIMP"][4]["CSR"] == 1.0 and set(toolbox["SCRIMP"][4]) == {"CSR", "ISR", "SoC", "makespan", "ep_length"}

    path = tmp_path / "config.yaml"
    path.write_text(yaml.safe_dump(evaluation_config()))
    capsys.readouterr()
    assert scrimp_eval(["--pogema", str(path), "--json", "--no-progress"]) == 0
    rows = json.loads(capsys.readouterr().out)["cases"]
    assert [(r["method"], r["case"], r["episodes"]) for r in rows] == [
        ("SCRIMP", "pogema: num_agents=4", 2), ("SCRIMP", "pogema: num_agents=8", 2), ("pibt", "pogema: num_agents=4", 2), ("pibt", "pogema: num_agents=8", 2)]
    for row in rows:  # our World, POGEMA's definitions: the toolbox's numbers; and ours beside them
        assert row["pogema"] == toolbox[row["method"]][row["agents"]]
        assert (row["CSR"], row["ISR"]) == (row["pogema"]["CSR"], row["pogema"]["ISR"])


def test_a_parallel_backend_finds_the_registered_functions_in_its_workers(tmp_path):
    """Dask workers (the toolbox's default backend) get the registry's state pickled: its functions must be importable.
    (The toolbox's process-pool backends cannot pickle its own logger's sink in 0.1.1, whatever the algorithm.)"""
    register()
    sequential = evaluation(evaluation_config())
    parallel = evaluation(evaluation_config(parallel_backend="balanced_dask", num_process=2))
    assert by_case(parallel, "SCRIMP") == by_case(sequential, "SCRIMP") and by_case(parallel, "PIBT") == by_case(sequential, "PIBT")


def test_a_lifelong_toolbox_run_reports_the_throughput_of_the_adapter():
    register()
    environment = ENVIRONMENT | {"on_target": "restart", "num_agents": 6, "seed": 3}
    [result] = evaluation({"environment": environment, "algorithms": {"SCRIMP": {"name": "SCRIMP", "parallel_backend": "sequential"}}})
    from pogema_toolbox.create_env import Environment, create_env_base

    env = global_state_env(create_env_base(Environment(**environment)))
    observations, _ = env.reset(seed=3)
    policy = ScrimpPolicy()
    while True:
        observations, _, terminated, truncated, infos = env.step(policy.act(observations))
        if all(terminated) or all(truncated):
            break
    assert result["metrics"] == infos[0]["metrics"] and result["metrics"]["avg_throughput"] > 0


def test_an_algorithm_config_refuses_keys_it_does_not_know_by_name():
    assert algorithm_config(name="SCRIMP", planner="pibt", seed=4).planner == "pibt"
    with pytest.raises(ValueError, match="tiebreak"):
        algorithm_config(name="SCRIMP", tiebreak="value")
    register()
    with pytest.raises(ValueError, match="planner must be one of"):
        evaluation(evaluation_config(planner="astar"))


def test_scrimp_eval_reads_maps_registered_from_a_file(tmp_path, capsys):
    (tmp_path / "maps.yaml").write_text(yaml.safe_dump({"two-rooms": "....#....\n....#....\n.........\n....#....\n....#...."}))
    config = {"environment": {"name": "Environment", "on_target": "nothing", "max_episode_steps": 40, "observation_type": "MAPF",
                              "collision_system": "soft", "map_name": "two-rooms", "num_agents": 6, "seed": {"grid_search": [0, 1, 2]}}}
    (tmp_path / "config.json").write_text(json.dumps(config))
    capsys.readouterr()
    assert scrimp_eval(["--pogema", str(tmp_path / "config.json"), "--pogema-maps", str(tmp_path / "maps.yaml"), "--json", "--no-progress"]) == 0
    rows = json.loads(capsys.readouterr().out)["cases"]
    assert rows[0]["case"] == "pogema" and rows[0]["episodes"] == 3 and rows[0]["side"] == 9 and rows[0]["pogema"]["CSR"] == 1.0


@pytest.mark.parametrize("environment, message", [
    ({"on_target": "restart"}, "on_target 'restart' \\(lifelong\\): scrimp-eval --pogema plays one-shot"),
    ({"on_target": "finish"}, "on_target='finish'"),
    ({"map_name": "no-such-map"}, "No map matching"),
    ({"density": 2.0}, "POGEMA refuses the environment"),
], ids=["lifelong", "finish", "unknown-map", "bad-field"])
def test_scrimp_eval_refuses_what_it_cannot_play_with_one_line(tmp_path, capsys, environment, message):
    path = tmp_path / "config.yaml"
    path.write_text(yaml.safe_dump({"environment": ENVIRONMENT | {"num_agents": 4, "seed": 0} | environment}))
    try:
        code = scrimp_eval(["--pogema", str(path), "--no-progress"])
    except KeyError as error:  # (the toolbox's own error for a map it does not have)
        assert re.search(message, str(error))
        return
    assert code == 2 and re.search(message, capsys.readouterr().err)


# ------------------------------------------------------------------------------------------ the docs
def _blocks(kind: str):
    """The fenced blocks whose info string is ``kind`` and more (``python pogema``, ``yaml NAME``) of the docs."""
    fence = re.compile(rf"^```{kind} ?(\S*)\n(.*?)^```", re.S | re.M)
    for path in MARKDOWN:
        for match in fence.finditer(path.read_text()):
            yield path, match.group(1), match.group(2)


def test_the_readme_shows_a_pogema_run_a_toolbox_run_and_their_config():
    readme = [(tag, code) for path, tag, code in _blocks("python") if path.name == "README.md" and tag == "pogema"]
    assert any("pogema_v0" in code and "ScrimpPolicy" in code for _, code in readme)
    assert any("evaluation(" in code and "register()" in code for _, code in readme)
    assert any(path.name == "README.md" and name.endswith(".yaml") for path, name, _ in _blocks("yaml"))


def test_the_pogema_blocks_of_the_readme_and_docs_run_as_written(tmp_path):
    """Every ``yaml NAME`` block saved as NAME, then every ``python pogema`` block in a fresh interpreter and every
    ``.venv-pogema/bin/scrimp-eval`` line, from that folder with an empty home, as a user who copies them would."""
    for _, name, code in _blocks("yaml"):
        if name:
            (tmp_path / name).write_text(code)
    env = {**os.environ, "HOME": str(tmp_path), "PYTHONPATH": str(ROOT)}
    ran = 0
    for path, tag, code in _blocks("python"):
        if tag == "pogema":
            done = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=240)
            assert done.returncode == 0, f"{path.name}: the block failed:\n{code}\n--- stderr:\n{done.stderr[-3000:]}"
            ran += 1
    bin_dir = Path(sys.executable).parent
    for path in MARKDOWN:
        for line in path.read_text().splitlines():
            if line.startswith(".venv-pogema/bin/scrimp-eval "):
                words = line.split("#")[0].split()
                done = subprocess.run([str(bin_dir / "scrimp-eval"), *words[1:], "--no-progress"], cwd=tmp_path, env=env,
                                      capture_output=True, text=True, timeout=240)
                assert done.returncode == 0, f"{path.name}: {line}\n--- stderr:\n{done.stderr[-3000:]}"
                assert "POGEMA's definitions" in done.stdout
                ran += 1
    assert ran >= 3
