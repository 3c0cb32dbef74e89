"""The documentation runs as written: README and docs/ Python blocks, module docstring examples, the
API reference, and no pointer to files the repository does not have."""

from __future__ import annotations

import doctest
import importlib
import importlib.util
import inspect
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MARKDOWN = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
FENCE = re.compile(r"^```python\n(.*?)^```", re.S | re.M)


def _api_docs():
    spec = importlib.util.spec_from_file_location("api_docs", ROOT / "scripts" / "api_docs.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _python_blocks():
    for path in MARKDOWN:
        for k, match in enumerate(FENCE.finditer(path.read_text())):
            line = path.read_text()[: match.start()].count("\n") + 1
            yield pytest.param(match.group(1), id=f"{path.name}:{line}")


def test_the_readme_has_python_examples_to_run():
    assert len(list(_python_blocks())) >= 2


@pytest.mark.parametrize("code", list(_python_blocks()))
def test_every_python_block_of_the_readme_and_docs_runs_as_written(code, tmp_path):
    """Each block on its own, in a fresh interpreter, from an empty folder with an empty home."""
    env = {**os.environ, "HOME": str(tmp_path), "PYTHONPATH": str(ROOT)}
    done = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=240)
    assert done.returncode == 0, f"the block failed:\n{code}\n--- stderr:\n{done.stderr[-3000:]}"


def _modules_with_examples():
    names = []
    for name in _api_docs().public_modules():
        module = importlib.import_module(name)
        own = [obj for _, obj in inspect.getmembers(module) if getattr(obj, "__module__", None) == name]
        if any(">>>" in (getattr(obj, "__doc__", None) or "") for obj in [module, *own]):
            names.append(name)
    return names


def test_the_main_modules_docstrings_have_examples():
    names = _modules_with_examples()
    assert {"scrimp_runtime.planning.planner", "fleet_sim"} <= set(names)


@pytest.mark.parametrize("name", _modules_with_examples())
def test_the_examples_of_the_module_docstrings_run_as_written(name):
    result = doctest.testmod(importlib.import_module(name), optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    assert result.attempted > 0 and result.failed == 0


def test_the_api_reference_builds_without_warnings_and_documents_every_public_module(tmp_path):
    api_docs = _api_docs()
    documented, problems = api_docs.build(tmp_path)
    assert problems == []
    expected = api_docs.public_modules()
    assert set(expected) <= set(documented)
    for name in expected:
        assert (tmp_path / (name.replace(".", "/") + ".html")).is_file(), name
    planner_page = (tmp_path / "scrimp_runtime" / "planning" / "planner.html").read_text()
    assert "for a whole team in one process" in planner_page  # the class docstring of Planner


def test_the_api_reference_script_fails_with_the_warnings_listed(tmp_path, monkeypatch, capsys):
    api_docs = _api_docs()
    monkeypatch.setattr(api_docs, "build", lambda out: (["scrimp_runtime"], ["UserWarning: Couldn't import x"]))
    assert api_docs.main(["--out", str(tmp_path)]) == 1
    assert "Couldn't import x" in capsys.readouterr().err


def test_every_public_name_of_the_runtime_has_its_own_docstring():
    import scrimp_runtime

    missing = []
    for name in scrimp_runtime.__all__:
        obj = getattr(scrimp_runtime, name)
        if inspect.isclass(obj):
            doc = obj.__dict__.get("__doc__") or ""
            if not doc or doc.startswith(obj.__name__ + "("):  # the dataclass's generated signature
                missing.append(name)
        elif inspect.isfunction(obj) and not obj.__doc__:
            missing.append(name)
    assert missing == []


def test_every_relative_link_of_the_docs_exists():
    link = re.compile(r"\]\(([^)#:]+)(#[^)]*)?\)")
    missing = []
    for path in MARKDOWN:
        for target, _ in link.findall(path.read_text()):
            if not (path.parent / target).exists():
                missing.append(f"{path.name}: {target}")
    assert missing == []


def test_the_performance_tables_are_those_of_the_committed_runs():
    """docs/performance.md quotes docs/evaluation/bench-planner-*.json: a rerun must update both."""
    import json

    text = (ROOT / "docs" / "performance.md").read_text()
    runs = {}
    for kind in ("policy", "guided", "bundled"):
        cases = json.loads((ROOT / "docs" / "evaluation" / f"bench-planner-{kind}.json").read_text())["cases"]
        runs[kind] = {(c["model"], c["agents"], c["threads"]): c for c in cases}
    for n, world in ((16, "16 / 20x20"), (64, "64 / 40x40"), (128, "128 / 40x40")):
        p, g, b = runs["policy"][("paper", n, 1)], runs["guided"][("paper", n, 1)], runs["bundled"][("default", n, 1)]
        row = (f"| {world} | {p['forward_ms']:.1f} | {p['median_ms']:.1f} | {p['shield_median_ms']:.1f} | {g['median_ms']:.1f} | "
               f"{g['shield_median_ms']:.1f} | {b['forward_ms']:.2f} | {b['median_ms']:.2f} | {b['shield_median_ms']:.2f} |")
        assert row in text, row
        c = runs["guided"][("compact", n, 1)]
        row = (f"| {n} | {g['agents_in_conflicts_per_step']:.1f} | {g['step_vs_forward']:.2f}x | {g['shield_vs_forward']:.2f}x | "
               f"{c['step_vs_forward']:.2f}x | {c['shield_vs_forward']:.2f}x |")
        assert row in text, row
        two = [runs[k][(m, n, 2)] for k, m in (("policy", "paper"), ("guided", "paper"), ("bundled", "default"))]
        row = f"| {n} | " + " | ".join(f"{r['speedup_vs_1_thread']:.2f}x | {r['shield_speedup_vs_1_thread']:.2f}x" for r in two) + " |"
        assert row in text, row


def _eval_lines():
    for path in MARKDOWN:
        for number, line in enumerate(path.read_text().splitlines(), start=1):
            if line.startswith(".venv/bin/scrimp-eval "):
                yield pytest.param(line, id=f"{path.name}:{number}")


@pytest.mark.parametrize("line", list(_eval_lines()))
def test_every_scrimp_eval_command_of_the_docs_parses(line):
    """The README's scrimp-eval lines name options that exist, with values they accept (running them takes minutes)."""
    import shlex

    from scrimp_runtime.evaluation import build_parser

    words = shlex.split(line.split("#")[0])[1:]
    words = [w.replace("~/models/compact", str(ROOT / "scrimp_runtime" / "models" / "default")) for w in words]
    build_parser().parse_args(words)  # exits (SystemExit) on an unknown option or a refused value


def _train_subcommand_lines():
    for path in MARKDOWN:
        for number, line in enumerate(path.read_text().splitlines(), start=1):
            if line.startswith((".venv/bin/scrimp-train relabel ", ".venv/bin/scrimp-train campaign ")):
                yield pytest.param(line, id=f"{path.name}:{number}")


@pytest.mark.parametrize("line", list(_train_subcommand_lines()))
def test_every_scrimp_train_relabel_and_campaign_command_of_the_docs_parses(line):
    """The docs' relabel and campaign lines name options that exist (running them takes minutes to hours)."""
    import shlex

    pytest.importorskip("torch")
    from training import campaign, relabel

    words = shlex.split(line.split("#")[0])[1:]
    parser = {"relabel": relabel.build_parser, "campaign": campaign.build_parser}[words[0]]()
    parser.parse_args(words[1:])


def _shell_lines():
    fence = re.compile(r"^```(?:bash|sh|shell)\n(.*?)^```", re.S | re.M)
    for path in MARKDOWN:
        text = path.read_text()
        for match in fence.finditer(text):
            first = text[: match.start()].count("\n") + 2
            for k, line in enumerate(match.group(1).splitlines()):
                if line.strip() and not line.startswith((" ", "#")):
                    yield pytest.param(line, id=f"{path.name}:{first + k}")


@pytest.mark.parametrize("line", list(_shell_lines()))
def test_every_shell_command_of_the_docs_runs_the_checkouts_environment(line):
    """As the README: the project's commands and Python from .venv/bin (a bare python is another one unless the venv is
    active, and lacks the project)."""
    import shlex

    command = shlex.split(line.split("  #")[0].split(" # ")[0].rstrip(" \\"))[0]
    entry_points = ("scrimp-world", "scrimp-train", "scrimp-export", "scrimp-eval", "fleet-sim", "scrimp-agent", "scrimp-router", "scrimp-fleet",
                    "python", "python3", "pip", "pytest", "ray")
    assert command not in entry_points, f"{line}: run it as .venv/bin/{command}"


def test_the_pogema_figures_are_those_of_the_committed_run():
    """docs/pogema.md and the README quote docs/evaluation/pogema-adapter.json (benchmarks/pogema_adapter.py): a rerun must update them."""
    import json

    run = json.loads((ROOT / "docs" / "evaluation" / "pogema-adapter.json").read_text())
    guide, readme = (ROOT / "docs" / "pogema.md").read_text(), (ROOT / "README.md").read_text()
    for name, label in (("random", "random 32x32"), ("maze", "maze 33x33")):
        ours, pibt = run["generators"][name]["scrimp"], run["generators"][name]["pibt"]
        row = (f"| {label} | {ours['CSR']:.2f} | {pibt['CSR']:.2f} | {ours['ISR']:.3f} | {pibt['ISR']:.3f} | {ours['makespan']:.1f} |"
               f" {pibt['makespan']:.1f} |")
        assert row in guide, row
    overhead = run["overhead"]
    assert f"{100 * overhead['adapter_overhead_vs_planner_step']:.1f}% ({overhead['act_ms_per_step']:.2f} against" in guide
    assert f"adapter adds {100 * overhead['adapter_overhead_vs_planner_step']:.1f}% to" in readme
    assert f"{overhead['steps']:,} steps" in guide and f"took {overhead['env_step_vs_planner_step']:.2f} of" in guide
