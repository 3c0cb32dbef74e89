"""Imitation where the policy fails: the store's kinds and mixes, the worst window, relabelling, the campaign."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("torch")

from scrimp_runtime import GridMap  # noqa: E402
from scrimp_runtime.errors import ScrimpError  # noqa: E402
from scrimp_runtime.world.families import TRAINING_SEED_BIT  # noqa: E402
from scrimp_runtime.world.rules import ACTION_DELTAS  # noqa: E402
from scrimp_runtime.world.scenario import Instance, random_instance  # noqa: E402
from training import campaign  # noqa: E402
from training.demonstrations import DemonstrationStore, family_of, parse_mix  # noqa: E402
from training.expert import ExpertConfig, plan  # noqa: E402
from training.relabel import relabel, training_instance, worst_window  # noqa: E402


def demo(seed: int, agents: int = 3) -> tuple[Instance, np.ndarray]:
    instance = random_instance(seed, agents, 8, 0.1)
    result = plan(instance.grid, instance.starts, instance.goals, ExpertConfig(time_limit=2.0))
    return instance, result.actions


def test_the_store_names_kind_and_family_and_reads_old_files(tmp_path):
    store = DemonstrationStore(tmp_path)
    instance, actions = demo(1)
    fresh = store.add(instance, actions, "ecbs", True, family="random")
    relabelled = store.add(instance, actions[1:], "lacam", True, kind="relabelled", family="maze")
    assert fresh.name.startswith("0003-fresh-random-") and relabelled.name.startswith("0003-relabelled-maze-")
    old = tmp_path / "0003-0123456789abcdef01234567.npz"  # the name before kinds and families
    fresh.rename(old)
    loaded = store.load(old)
    assert (loaded.kind, loaded.family, loaded.solver) == ("fresh", "", "ecbs")
    assert store.load(relabelled).kind == "relabelled" and store.load(relabelled).family == "maze"
    with pytest.raises(ScrimpError, match="kind"):
        store.add(instance, actions, "ecbs", True, kind="replayed")


def test_the_mix_draws_the_shares_asked_for(tmp_path):
    store = DemonstrationStore(tmp_path)
    instance, actions = demo(2)
    for k in range(6):  # distinct files: the actions differ by their length
        store.add(instance, actions[: len(actions) - k] if k < len(actions) else actions, "ecbs", False, family="maze")
        store.add(instance, actions[: len(actions) - k] if k < len(actions) else actions, "pibt", False, kind="relabelled", family="random")
    rng = np.random.default_rng(0)
    only_relabelled = store.sample(6, 3, rng, (8, 8), relabelled=1.0)
    assert [d.kind for d in only_relabelled] == ["relabelled"] * 6
    only_maze = store.sample(6, 3, rng, (8, 8), families={"maze": 1.0, "random": 0.0})
    assert {d.family for d in only_maze} == {"maze"}
    everything = store.sample(12, 3, rng, (8, 8), relabelled=1.0)  # a used-up group falls back to the rest
    assert sorted(d.kind for d in everything) == ["fresh"] * 6 + ["relabelled"] * 6
    half = [d.kind for _ in range(40) for d in store.sample(1, 3, rng, (8, 8), relabelled=0.5)]
    assert 10 <= half.count("relabelled") <= 30
    assert store.sample(13, 3, rng, (8, 8)) is None


@pytest.mark.parametrize("bad", ["maze", "maze=-1", "maze=x", "Maze=1", "maze=0", "maze=inf"])
def test_a_bad_mix_is_refused(bad):
    with pytest.raises(ScrimpError, match="mix"):
        parse_mix(bad)
    assert parse_mix("") == {} and parse_mix("maze=2, random=1") == {"maze": 2.0, "random": 1.0}


def test_family_of_and_training_seeds():
    instance = training_instance("maze", 16, 4, 7)
    assert family_of(instance.grid) == "maze" and instance.seed & TRAINING_SEED_BIT
    assert family_of(training_instance("random", 12, 4, 7).grid) == "random"
    assert family_of(GridMap.from_text("..\n..\n")) == ""
    for family, selected in campaign.selection_instances(["maze", "random"], 16, 4, 2):
        assert selected.seed < 2**32 and family_of(selected.grid) == family


def test_the_worst_window_is_where_the_policy_stood_still():
    instance = random_instance(3, 4, 8, 0.0)
    expert = ExpertConfig(time_limit=2.0)
    solution = plan(instance.grid, instance.starts, instance.goals, expert)
    assert solution.solved and solution.makespan >= 2
    waiting = np.repeat(instance.starts[None], 9, axis=0)  # 8 steps of "stay", then the expert's own plan
    paths = np.concatenate([waiting, solution.paths[1:]])
    found, result = worst_window(instance, paths, 4, expert)
    assert (found.step, found.lost) == (0, 4)  # the first window lost all its 4 steps (the second too: the first is kept)
    assert found.expert_makespans[:3] == (solution.makespan,) * 3
    assert result is not None and result.solved
    cells = paths[found.step].copy()
    for actions in result.actions:  # the relabelled plan, replayed from the window's start, reaches the goals
        cells = cells + ACTION_DELTAS[actions]
    assert np.array_equal(cells, instance.goals)
    _, none = worst_window(instance, solution.paths, 4, expert)  # the expert's own episode loses nothing
    assert none is None


def test_relabel_stores_replayable_windows(tmp_path):
    store = DemonstrationStore(tmp_path)
    summary = relabel(None, store, ["maze"], 12, 6, 2, seed=5, window=8, tie_break="pibt", fresh=1.0,
                      expert=ExpertConfig(time_limit=0.5, lacam_time_limit=2.0))
    counts = summary["maze"]
    assert counts["instances"] == 2 and counts["fresh"] == 2
    stored = [store.load(path) for path in store.paths(6)]
    assert sum(d.kind == "relabelled" for d in stored) == counts["relabelled"]
    for d in stored:
        assert d.family == "maze"
        cells = d.instance.starts.copy()
        for actions in d.actions:
            cells = cells + ACTION_DELTAS[actions]
            assert not d.instance.grid.obstacles[cells[:, 0], cells[:, 1]].any()
            assert len({tuple(c) for c in cells}) == len(cells)
        assert np.array_equal(cells, d.instance.goals) == d.solved
    with pytest.raises(ScrimpError, match="families"):
        relabel(None, store, ["moon"], 12, 6, 1, seed=0)
    with pytest.raises(ScrimpError, match="tie_break"):
        relabel(None, store, ["maze"], 12, 6, 1, seed=0, tie_break="fast")


TINY = ["--families", "random", "--side", "10", "--agents", "4", "--relabel-instances", "1", "--selection-instances", "1",
        "--selection-side", "10", "--selection-agents", "4", "--iterations", "1", "--num-worlds", "1", "--expert-time-limit", "0.5"]


def test_a_campaign_interrupted_in_a_phase_goes_on_from_it(tmp_path, monkeypatch, capsys):
    run_dir = tmp_path / "campaign"
    real_select, calls = campaign.select, []

    def select_fails_once(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:  # the baseline's is the first; round 0's the second
            raise KeyboardInterrupt
        return real_select(*args, **kwargs)

    monkeypatch.setattr(campaign, "select", select_fails_once)
    with pytest.raises(KeyboardInterrupt):
        campaign.main(["--run-dir", str(run_dir), *TINY, "--rounds", "1"])
    state = json.loads((run_dir / "campaign.json").read_text())
    assert (state["round"], state["phase"]) == (0, "select") and "baseline" in state
    assert state["rounds"][0]["train"]["iteration"] == 1
    assert campaign.main(["--run-dir", str(run_dir), *TINY, "--rounds", "1", "--side", "12"]) == 0
    out = capsys.readouterr().out
    assert "ignored from the command line: side" in out
    state = json.loads((run_dir / "campaign.json").read_text())
    assert (state["round"], state["phase"]) == (1, "export") and state["settings"]["side"] == 10
    assert "selection" in state["rounds"][0] and len(calls) == 3  # the baseline was not measured again
    assert (run_dir / "best.pt").exists() == ("best" in state)


def test_campaign_refuses_bad_settings(tmp_path, capsys):
    assert campaign.main(["--run-dir", str(tmp_path / "a"), "--families", "moon"]) == 2
    assert campaign.main(["--run-dir", str(tmp_path / "b"), "--agents", "0"]) == 2
    assert campaign.main(["--run-dir", str(tmp_path / "c"), "--init-weights", str(tmp_path / "none.pt")]) == 2
    assert "error" in capsys.readouterr().err


def test_relabel_cli(tmp_path, capsys):
    from training.cli import main

    assert main(["relabel", "--store", str(tmp_path / "s"), "--families", "moon"]) == 2
    assert "families" in capsys.readouterr().err
    assert main(["relabel", "--store", str(tmp_path / "s"), "--families", "random", "--side", "10", "--agents", "4", "--instances", "1",
                 "--tie-break", "pibt", "--json"]) == 0
    counts = json.loads(capsys.readouterr().out)["random"]
    assert counts["instances"] == 1 and len(list((tmp_path / "s").glob("0004-*.npz"))) == counts["relabelled"] + counts["fresh"]
