"""scrimp-eval --ray and scrimp_runtime.distributed: the same rows as one process, dead actors replaced, clear errors.

One local Ray instance (2 CPUs) serves the module; the two-node test starts its own cluster beside it.
The episodes use the bundled model, so the actors import neither torch nor the trainer.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from scrimp_runtime import ScrimpError, evaluation
from scrimp_runtime.distributed import ActorPool, actor_count, cluster_cpus, connect, ordered_map, remote_class
from scrimp_runtime.evaluation import Case, evaluate_cases, main

CASES = [(Case(4, 8, 0.15), Case(4, 8, 0.15).instances(3, 2)), (Case(3, 6, 0.0), Case(3, 6, 0.0).instances(2, 5))]
TIMINGS = ("seconds_per_step",)
SCRIMP_EVAL = str(Path(sys.executable).parent / "scrimp-eval")


def without_timings(rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in row.items() if k not in TIMINGS} for row in rows]


@pytest.fixture(scope="module")
def ray_local():
    pytest.importorskip("ray")
    with connect("local", num_cpus=2) as ray:
        this = sys.modules[__name__]
        ray.cloudpickle.register_pickle_by_value(this)  # the test actors travel whole: no import of tests/ in the workers
        yield ray
        ray.cloudpickle.unregister_pickle_by_value(this)


@pytest.fixture(scope="module")
def one_process():
    return without_timings(evaluate_cases(CASES, None, references=("pibt",), progress=False))


class DieOnce:
    """A test runner: the planner's, except that the first process to get the episode of ``seed`` dies on it."""

    def __init__(self, marker: Path, seed: int) -> None:
        self.marker, self.seed = marker, seed

    def __call__(self, instance):
        if instance.seed == self.seed:
            try:
                self.marker.open("x").close()  # exactly one process creates the marker
            except FileExistsError:
                pass
            else:
                os._exit(1)
        return evaluation._run_planner(instance)  # (the actor's module: the planner's own runner)


class Echo:
    """A test actor: ``work(item, offset)`` is ``item + offset``; item 13 kills the process the first time (per marker)."""

    def __init__(self, marker: str | None = None, fail: bool = False) -> None:
        if fail:
            raise ScrimpError("this actor refuses to start")
        self.marker = marker

    def work(self, item: int, offset: int = 0) -> int:
        if item == 13 and self.marker is not None:
            try:
                open(self.marker, "x").close()
            except FileExistsError:
                pass
            else:
                os._exit(1)
        if item < 0:
            raise ScrimpError(f"item {item} is negative")
        return item + offset

    def die(self, item: int) -> None:
        os._exit(1)


def test_ray_rows_equal_one_process(ray_local, one_process):
    assert cluster_cpus() == 2
    rows = evaluate_cases(CASES, None, references=("pibt",), progress=False, ray_address="local")
    assert [r["method"] for r in rows] == ["SCRIMP", "SCRIMP", "pibt", "pibt"]
    assert without_timings(rows) == one_process
    assert ray_local.is_initialized()  # the module's instance: used, left running


def test_a_dead_actor_is_replaced_and_its_episode_redone(ray_local, one_process, tmp_path, monkeypatch, capsys):
    doomed = CASES[0][1][1]  # the second episode of the first case
    monkeypatch.setattr(evaluation, "_run_planner", DieOnce(tmp_path / "died", doomed.seed))
    rows = evaluate_cases(CASES, None, references=("pibt",), progress=False, ray_address="local")
    assert (tmp_path / "died").exists()
    assert without_timings(rows) == one_process
    err = capsys.readouterr().err
    assert "scrimp-eval: running on Ray: 2 actor(s) on 1 node(s)" in err
    assert err.count("a Ray actor died") == 1
    assert "a Ray actor died (ActorDiedError) on episode 2 of 5; replaced it and running that episode again" in err


def test_the_actor_pool_keeps_order_replaces_and_reports(ray_local, tmp_path):
    Echo_ = remote_class(Echo)
    replaced = []
    items = [5, 13, 2, 8, 1]
    results = list(ordered_map(lambda: Echo_.remote(str(tmp_path / "died")), "work", items, 2, 100,
                               on_replace=lambda index, error: replaced.append((index, type(error).__name__))))
    assert results == [105, 113, 102, 108, 101]
    assert replaced == [(1, "ActorDiedError")]
    with ActorPool(lambda: Echo_.remote(), 2) as pool:  # kept across maps
        assert list(pool.map("work", [3, 4, 5])) == [3, 4, 5]
        assert list(pool.map("work", [6], 1)) == [7]
        with pytest.raises(ScrimpError, match="item -1 is negative"):  # the method's own error, not Ray's wrapper
            list(pool.map("work", [1, -1]))
        died = "item 0: its actor died 3 times, the last time: The actor is dead because its worker process has died$"
        with pytest.raises(ScrimpError, match=died):
            list(pool.map("die", [0]))
    with pytest.raises(ScrimpError, match="a Ray actor could not start: .*this actor refuses to start"):
        list(ordered_map(lambda: Echo_.remote(fail=True), "work", [1], 1))
    assert list(ordered_map(lambda: Echo_.remote(), "work", [], 2)) == []


def test_actor_counts(ray_local):
    assert actor_count(None) == 2 and actor_count(1) == 1 and actor_count(None, num_cpus=0.5) == 4
    for requested in (0, 3):
        with pytest.raises(ScrimpError, match=f"{requested} actors of 1 CPUs each: the Ray cluster holds 1 to 2"):
            actor_count(requested)
    with pytest.raises(ScrimpError, match="holds 1 to 2"):
        evaluate_cases(CASES, None, workers=3, progress=False, ray_address="local")


def test_the_cli_on_a_two_node_cluster_equals_one_process(tmp_path, capsys):
    cluster_utils = pytest.importorskip("ray.cluster_utils")
    cluster = cluster_utils.Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False},
                                    enable_token_auth=False)
    try:
        cluster.add_node(num_cpus=1)
        cluster.wait_for_nodes()
        args = ["--case", "4/8/0.15", "--case", "3/6/0.0", "--episodes", "3", "--seed", "4", "--json", "--no-progress"]
        ran = subprocess.run([SCRIMP_EVAL, "--ray", cluster.address, *args], capture_output=True, text=True, timeout=240)
    finally:
        cluster.shutdown()
    assert ran.returncode == 0, ran.stderr
    assert "scrimp-eval: running on Ray: 2 actor(s) on 2 node(s)" in ran.stderr
    assert main(args) == 0
    here = json.loads(capsys.readouterr().out)
    there = json.loads(ran.stdout)
    assert [r["method"] for r in there["cases"]] == ["SCRIMP", "SCRIMP", "pibt", "pibt"]
    assert without_timings(there.pop("cases")) == without_timings(here.pop("cases")) and there == here


@pytest.mark.parametrize(
    "address, message",
    [
        ("nowhere", "a Ray address is local, auto, HOST:PORT or ray://HOST:PORT; got 'nowhere'"),
        ("127.0.0.1:x", "a Ray address is local, auto"),
        ("127.0.0.1:1", "no Ray cluster answers at '127.0.0.1:1'"),
        ("ray://127.0.0.1:1", "no Ray cluster answers at 'ray://127.0.0.1:1'"),
    ],
)
def test_a_bad_address_is_a_clear_error(address, message, capsys):
    pytest.importorskip("ray")
    with pytest.raises(ScrimpError, match=message):
        with connect(address):
            pass
    assert main(["--ray", address, "--case", "4/8/0.0", "--episodes", "1", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("scrimp-eval: error: ") and message in err and "Traceback" not in err


def test_a_cluster_that_ray_cannot_join_is_a_clear_error(monkeypatch, capsys):
    ray = pytest.importorskip("ray")

    def refuse(**options):
        raise ConnectionError("Could not find any running Ray instance.")

    monkeypatch.setattr(ray, "is_initialized", lambda: False)  # (whether or not the module's instance runs)
    monkeypatch.setattr(ray, "init", refuse)
    assert main(["--ray", "auto", "--case", "4/8/0.0", "--episodes", "1", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "scrimp-eval: error: cannot connect to Ray at 'auto': Could not find any running Ray instance." in err


def test_without_ray_the_error_says_how_to_install_it(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray now raises ImportError
    with pytest.raises(ScrimpError, match=r"Ray is not installed: pip install 'scrimp\[ray\]' \(or scripts/setup.sh ...,ray\)"):
        with connect():
            pass
    assert main(["--ray", "--case", "4/8/0.0", "--episodes", "1", "--no-progress"]) == 2
    assert "Ray is not installed: pip install 'scrimp[ray]'" in capsys.readouterr().err
    assert main(["--case", "4/8/0.0", "--episodes", "1", "--no-baseline", "--no-progress"]) == 0  # without --ray, no Ray needed
