"""scrimp-eval: seeded instance sets, the table, the command line (a random model; quality is issue 5's)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from scrimp_runtime.evaluation import Case, main, paper_cases, parse_case
from scrimp_runtime.scenario import load_instance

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
    assert [r["method"] for r in rows] == ["SCRIMP", "SCRIMP", "expert", "expert"]
    assert all(r["episodes"] == 2 for r in rows)
    assert rows[2]["SR"] == 100.0 and rows[2]["CO"] == 0.0  # the expert solves these small instances
    assert "| SCRIMP | 4 agents / 8x8 / 0% |" in (out / "results.md").read_text()
    written = sorted(p.name for p in (tmp_path / "sets").iterdir())
    assert len(written) == 8  # 2 cases x 2 episodes x (.map + .scen)
    again = Case(4, 8, 0.0).instances(2, 0)[0]
    assert load_instance(tmp_path / "sets" / written[1], 4) == again  # the first .scen of the first case


def test_cli_errors(capsys):
    assert main(["--episodes", "1"]) == 2
    assert "nothing to evaluate" in capsys.readouterr().err
    assert main(["--scen", "x.scen"]) == 2
    assert "--scen needs --map" in capsys.readouterr().err
