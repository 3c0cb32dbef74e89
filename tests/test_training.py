"""The trainer: GAE, configuration, checkpoints, resume, imitation learning, curves."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from scrimp_runtime.errors import ScrimpError
from training.network import SCRIMPNet
from training.agents import Agents
from training.checkpoints import load_checkpoint, save_checkpoint
from training.cli import main, summary
from training.config import make_config
from training.imitation import expert_actions_for, imitation_loss
from training.plots import plot
from training.ppo import gae
from training.progress import progress_bar
from training.replay import optimize, sequence_batches
from training.rollouts import collect
from training.train import train
from scrimp_runtime.env.environment import VectorScrimpEnv
from scrimp_runtime.world.rules import STAY

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent  # the environment's scripts: .venv/bin when run as the README says

TINY = [
    "num_worlds=2",
    "num_agents=3",
    "world_size=7",
    "density=0.1",
    "rollout_steps=8",
    "sequence_length=4",
    "epochs=1",
    "minibatch_size=24",
    "eval_every=0",
    "checkpoint_every=1",
    "threads=1",
]


def tiny(tmp_path, *extra, **kwargs):
    return make_config("compact", None, TINY + list(extra), run_dir=str(tmp_path / "run"), **kwargs)


def test_gae_against_a_hand_computed_case():
    gamma, lam = 0.9, 0.8
    rewards = np.array([[1.0], [0.0], [2.0]])
    values = np.array([[0.5], [1.0], [0.2]])
    dones = np.array([[0.0], [1.0], [0.0]])
    last = np.array([3.0])
    adv, ret = gae(rewards, values, dones, last, gamma, lam)
    # step 2: delta = 2 + 0.9*3 - 0.2 = 4.5 (bootstrapped: the rollout ends, the episode does not)
    # step 1: the episode ends after it: delta = 0 - 1 = -1, no look-ahead
    # step 0: delta = 1 + 0.9*1.0 - 0.5 = 1.4; A = 1.4 + 0.9*0.8*(-1) = 0.68
    np.testing.assert_allclose(adv[:, 0], [0.68, -1.0, 4.5])
    np.testing.assert_allclose(ret, adv + values)


def test_config_layers_and_validation(tmp_path):
    config = make_config("compact", None, ["learning_rate=0.001", "total_steps=1e5"])
    assert config.learning_rate == 0.001 and config.total_steps == 100_000
    assert make_config("paper").learning_rate == 1e-5  # the authors' default
    toml = tmp_path / "c.toml"
    toml.write_text('num_worlds = 3\nseed = 9\n')
    assert make_config(None, str(toml)).num_worlds == 3
    with pytest.raises(ScrimpError, match="unknown config key 'learning_rat'"):
        make_config("compact", None, ["learning_rat=1"])
    with pytest.raises(ScrimpError, match="gamma"):
        make_config("compact", None, ["gamma=1.5"])
    with pytest.raises(ScrimpError, match="num_worlds"):
        make_config("compact", None, ["num_worlds=0"])
    with pytest.raises(ScrimpError, match="must be int"):
        make_config(None, None, [], num_worlds="two")
    toml.write_text("bogus = 1\n")
    with pytest.raises(ScrimpError, match="unknown config keys"):
        make_config(None, str(toml))
    with pytest.raises(ScrimpError, match="multiple of sequence_length"):
        make_config("compact", None, ["rollout_steps=10", "sequence_length=4"])


def test_cli_reports_bad_config_with_exit_2(capsys, tmp_path):
    assert main(["--run-dir", str(tmp_path), "--set", "nope=1"]) == 2
    assert "unknown config key 'nope'" in capsys.readouterr().err
    assert main(["plot", str(tmp_path / "missing")]) == 2


def test_sequences_cover_every_chunk_once():
    config = make_config("compact", None, ["num_agents=2", "rollout_steps=16", "sequence_length=4", "minibatch_size=16"])
    batches = list(sequence_batches(config, 3, 16, np.random.default_rng(0)))
    pairs = sorted((int(t), int(w)) for starts, worlds in batches for t, w in zip(starts, worlds))
    assert pairs == sorted((t, w) for t in (0, 4, 8, 12) for w in range(3))
    assert all(len(starts) == 2 for starts, _ in batches)  # 16 agent-steps / (2 agents x 4 steps)


def test_checkpoint_round_trip_and_refusals(tmp_path):
    config = tiny(tmp_path)
    net = SCRIMPNet(config.network())
    optimizer = torch.optim.Adam(net.parameters())
    path = tmp_path / "ck.pt"
    save_checkpoint(path, net, optimizer, config, {"iteration": 3})
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no temporary left
    other = SCRIMPNet(config.network())
    assert load_checkpoint(path, other, None) == {"iteration": 3}
    for a, b in zip(net.parameters(), other.parameters()):
        assert torch.equal(a, b)
    paper = SCRIMPNet(make_config("paper").network())
    with pytest.raises(ScrimpError, match="another network config"):
        load_checkpoint(path, paper, None)
    broken = tmp_path / "broken.pt"
    broken.write_bytes(path.read_bytes()[:100])
    with pytest.raises(ScrimpError, match="not a readable checkpoint"):
        load_checkpoint(broken, other, None)


def test_resume_takes_the_same_next_step(tmp_path):
    base = ["imitation_ratio=0", "dagger_states=0"]
    uninterrupted = tiny(tmp_path / "a", *base)
    full = train(uninterrupted, progress=False, max_iterations=3)["net"]
    interrupted = tiny(tmp_path / "b", *base)
    train(interrupted, progress=False, max_iterations=2)
    resumed = train(interrupted, resume=True, progress=False, max_iterations=1)
    assert resumed["state"]["iteration"] == 3
    for a, b in zip(full.parameters(), resumed["net"].parameters()):
        assert torch.equal(a, b)
    log = [json.loads(line) for line in (tmp_path / "b" / "run" / "log.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in log] == [0, 1, 2]


def test_resume_without_checkpoint_is_refused(tmp_path):
    with pytest.raises(ScrimpError, match="no checkpoint"):
        train(tiny(tmp_path), resume=True, progress=False, max_iterations=1)


def test_imitation_lowers_the_loss_on_a_fixed_batch(tmp_path):
    torch.manual_seed(0)
    config = tiny(tmp_path, "num_agents=4", "rollout_steps=16")
    net = SCRIMPNet(config.network())
    env = VectorScrimpEnv(config.num_worlds, config.env_config(intrinsic=False))
    env.reset(seed=1)
    plans = [expert_actions_for(instance, instance.starts, instance.goals, config, 0) for instance in env.instances]
    steps = 16
    labels = np.full((steps, env.num_agents), -1)
    for e, actions in enumerate(plans):
        labels[: min(steps, len(actions)), e * 4 : (e + 1) * 4] = actions[:steps]
    rollout = collect(env, Agents(net, config, config.num_worlds), config, 1, False, steps, lambda t, info: np.where(labels[t] >= 0, labels[t], STAY))
    starts, worlds = np.array([0, 4, 8, 12] * 2), np.repeat([0, 1], 4)
    optimizer = torch.optim.Adam(net.parameters(), lr=3e-3)
    with torch.no_grad():
        before = float(imitation_loss(net, config, rollout, labels, starts, worlds))
    for _ in range(30):
        optimize(net, optimizer, config, imitation_loss(net, config, rollout, labels, starts, worlds))
    with torch.no_grad():
        after = float(imitation_loss(net, config, rollout, labels, starts, worlds))
    assert after < 0.5 * before


def test_a_short_run_logs_and_plots(tmp_path):
    config = tiny(tmp_path, "imitation_ratio=0.5", "dagger_states=1", "expert_time_limit=0.5", "eval_every=2", "eval_episodes=1")
    result = train(config, progress=False, max_iterations=2)
    run_dir = tmp_path / "run"
    records = [json.loads(line) for line in (run_dir / "log.jsonl").read_text().splitlines()]
    assert records[0]["kind"] == "eval" and "eval_sr_30" in records[0]
    assert [r["kind"] for r in records[1:]] and all(r["kind"] in ("ppo", "imitation") for r in records[1:])
    assert "eval_sr" in records[-1]
    assert result["state"]["world_steps"] > 0 and (run_dir / "checkpoint.pt").exists()
    png = plot(run_dir)
    assert png.exists() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_weights_file_to_fine_tune_from(tmp_path):
    config = tiny(tmp_path, "imitation_ratio=0", "dagger_states=0")
    trained = train(config, progress=False, max_iterations=1)["net"]
    weights = tmp_path / "w.pt"
    assert main(["weights", str(tmp_path / "run" / "checkpoint.pt"), str(weights)]) == 0
    assert weights.stat().st_size < (tmp_path / "run" / "checkpoint.pt").stat().st_size
    fresh = SCRIMPNet(config.network())
    load_checkpoint(weights, fresh, None)
    for a, b in zip(trained.parameters(), fresh.parameters()):
        assert torch.equal(a, b)
    with pytest.raises(ScrimpError, match="cannot be resumed"):
        load_checkpoint(weights, fresh, torch.optim.Adam(fresh.parameters()))
    tuned = tiny(tmp_path / "tuned", "imitation_ratio=0", "dagger_states=0", f"init_weights={weights}")
    result = train(tuned, progress=False, max_iterations=1)
    assert result["state"]["iteration"] == 1


def test_rollouts_can_run_with_the_collision_shield(tmp_path):
    """tie_break=pibt: the deployment's shield settles every rollout step (no conflict, no obstacle bump)."""
    from scrimp_runtime.world.rules import check_joint_move, rotation_cycles

    config = tiny(tmp_path, "tie_break=pibt", "num_agents=6", "density=0.3")
    net = SCRIMPNet(config.network())
    env = VectorScrimpEnv(config.num_worlds, config.env_config(intrinsic=False))
    agents = Agents(net, config, config.num_worlds)
    observation, info = env.reset(seed=3)
    for t in range(12):
        actions, *_ = agents.act(env, observation, 3, t, False)
        report = check_joint_move(env.grid, env.positions, actions)
        assert report.conflict_free and not report.hit_obstacle.any()
        assert not rotation_cycles(env.grid, env.positions, actions).any()
        observation, reward, terminated, truncated, info = env.step(actions)
        agents.reset(np.flatnonzero(terminated | truncated))
    result = train(tiny(tmp_path / "run2", "tie_break=pibt", "imitation_ratio=0", "dagger_states=0"), progress=False, max_iterations=1)
    assert result["state"]["world_steps"] > 0
    with pytest.raises(ScrimpError, match="tie_break must be one of pibt, value, random, stop"):
        tiny(tmp_path, "tie_break=shield")


def test_the_log_says_which_expert_solved_each_demonstration(tmp_path):
    config = tiny(tmp_path, "imitation_ratio=1", "expert_time_limit=0.5", "families=maze,city", "family_probability=1")
    train(config, progress=False, max_iterations=1)
    record = json.loads((tmp_path / "run" / "log.jsonl").read_text().splitlines()[-1])
    solvers = record["expert_solvers"]
    planned = sum(v for k, v in solvers.items() if k != "unsolved")
    assert record["kind"] == "imitation" and planned == 2  # one plan per world
    assert set(solvers) <= {"cbs", "ecbs", "lacam", "pibt", "unsolved"} and 0 <= solvers.get("unsolved", 0) <= planned
    ppo = tiny(tmp_path / "ppo", "imitation_ratio=0", "dagger_states=2", "expert_time_limit=0.5")
    train(ppo, progress=False, max_iterations=1)
    record = json.loads((tmp_path / "ppo" / "run" / "log.jsonl").read_text().splitlines()[-1])
    assert sum(v for k, v in record["dagger_solvers"].items() if k != "unsolved") == 2


def test_expert_demonstrations_are_stored_and_replayed_across_runs(tmp_path):
    from training.demonstrations import DemonstrationStore

    store = tmp_path / "demos"
    first = tiny(tmp_path / "a", "imitation_ratio=1", "expert_time_limit=0.5", f"demo_store={store}")
    train(first, progress=False, max_iterations=2)
    saved = DemonstrationStore(store).paths(3)
    assert len(saved) == 4  # 2 iterations x 2 worlds, each plan kept
    demo = DemonstrationStore(store).load(saved[0])
    assert demo.actions.shape[1] == 3 and demo.solver in ("cbs", "ecbs", "lacam", "pibt")
    (store / "0003-broken.npz").write_bytes(b"not a demonstration")
    second = tiny(tmp_path / "b", "imitation_ratio=1", "expert_time_limit=0.5", f"demo_store={store}", "demo_replay=1", "seed=9")
    train(second, progress=False, max_iterations=1)
    record = json.loads((tmp_path / "b" / "run" / "log.jsonl").read_text().splitlines()[-1])
    assert record["replayed"] == 2 and record["expert_solvers"] == {}  # cloned from the store, no expert call
    assert record["demonstration_steps"] > 0
    assert len(DemonstrationStore(store).paths(3)) == 5  # nothing new written; the broken file is still there, skipped
    with pytest.raises(ScrimpError, match="demo_replay needs demo_store"):
        tiny(tmp_path / "c", "demo_replay=0.5")


def test_a_resumed_run_takes_the_learning_rate_it_is_given(tmp_path):
    train(tiny(tmp_path, "imitation_ratio=0", "dagger_states=0", "learning_rate=0.001"), progress=False, max_iterations=1)
    resumed = train(tiny(tmp_path, "imitation_ratio=0", "dagger_states=0", "learning_rate=0.0002"), resume=True, progress=False, max_iterations=1)
    saved = torch.load(tmp_path / "run" / "checkpoint.pt", map_location="cpu", weights_only=False)
    assert resumed["state"]["iteration"] == 2
    assert all(group["lr"] == 0.0002 for group in saved["optimizer"]["param_groups"])


def test_lr_warmup_ramps_the_step_size_and_resumes_on_the_ramp(tmp_path):
    """``lr_warmup=4``: iterations 0..3 step with 1/4..4/4 of the learning rate, then the full one; the
    checkpoint of a run stopped on the ramp holds the ramp's rate, and the resumed run goes on along it."""
    from training.train import learning_rate_at

    config = tiny(tmp_path, "learning_rate=0.001", "lr_warmup=4")
    assert [learning_rate_at(config, i) for i in range(6)] == pytest.approx([0.00025, 0.0005, 0.00075, 0.001, 0.001, 0.001])
    assert learning_rate_at(tiny(tmp_path, "learning_rate=0.001"), 0) == 0.001  # no warm-up by default
    base = ["imitation_ratio=0", "dagger_states=0", "learning_rate=0.001", "lr_warmup=4"]
    train(tiny(tmp_path, *base), progress=False, max_iterations=1)
    saved = torch.load(tmp_path / "run" / "checkpoint.pt", map_location="cpu", weights_only=False)
    assert all(group["lr"] == pytest.approx(0.00025) for group in saved["optimizer"]["param_groups"])
    train(tiny(tmp_path, *base), resume=True, progress=False, max_iterations=1)
    saved = torch.load(tmp_path / "run" / "checkpoint.pt", map_location="cpu", weights_only=False)
    assert all(group["lr"] == pytest.approx(0.0005) for group in saved["optimizer"]["param_groups"])
    for bad in ("lr_warmup=-1", "lr_warmup=2.5"):
        with pytest.raises(ScrimpError, match="lr_warmup"):
            tiny(tmp_path, bad)


def stop_in_iteration_two(monkeypatch, stop: BaseException):
    """PPO's optimizer raises ``stop`` in its 5th minibatch (2 an iteration: iteration 2's first); returns
    ``training.ppo`` and its real ``optimize``, to put back."""
    import training.ppo as ppo

    real_optimize, calls = ppo.optimize, []

    def optimize_then_stop(*args):
        calls.append(real_optimize(*args))
        if len(calls) == 5:
            raise stop
        return calls[-1]

    monkeypatch.setattr(ppo, "optimize", optimize_then_stop)
    return ppo, real_optimize


def test_a_time_limit_inside_an_iteration_is_discarded_and_redone_on_resume(tmp_path, monkeypatch):
    """The limit falls in the PPO epochs of iteration 2: the checkpoint is of the state after iteration 1,
    and the resumed run takes exactly the step of the uninterrupted one."""
    from training.clock import TimeLimitReached

    base = ["imitation_ratio=0", "dagger_states=0"]
    full = train(tiny(tmp_path / "a", *base), progress=False, max_iterations=3)["net"]
    ppo, real_optimize = stop_in_iteration_two(monkeypatch, TimeLimitReached("max_minutes reached"))
    limited = tiny(tmp_path / "b", *base, "max_minutes=60")
    cut = train(limited, progress=False, max_iterations=3)
    assert (cut["stopped"], cut["cut"], cut["state"]["iteration"], cut["iterations_done"]) == ("max_minutes", "iteration 2", 2, 2)
    monkeypatch.setattr(ppo, "optimize", real_optimize)
    resumed = train(limited, resume=True, progress=False, max_iterations=1)
    assert resumed["state"]["iteration"] == 3
    for a, b in zip(full.parameters(), resumed["net"].parameters()):
        assert torch.equal(a, b)
    log = [json.loads(line) for line in (tmp_path / "b" / "run" / "log.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in log] == [0, 1, 2]  # the cut iteration was not logged


def test_a_tiny_time_limit_stops_inside_a_long_iteration_and_leaves_a_checkpoint(tmp_path, capsys):
    import time

    run_dir = tmp_path / "run"
    args = ["--preset", "compact", "--run-dir", str(run_dir), "--no-progress"]
    for item in TINY + ["imitation_ratio=0", "dagger_states=0", "max_minutes=0.05"]:
        args += ["--set", item]
    started = time.perf_counter()
    assert main(args + ["--set", "epochs=100000"]) == 0  # one iteration would take hours: the limit (3 s) falls inside it
    seconds = time.perf_counter() - started
    assert 3.0 <= seconds < 3.0 + 2.0  # the overshoot is one minibatch and the checkpoint, not the iteration
    out = capsys.readouterr().out
    assert "scrimp-train stopped: max_minutes=0.05 reached (iteration 0; redone on resume)" in out
    assert "  world steps      0\n" in out and "  iterations       0 (0 this session)" in out
    assert f"  checkpoint       {run_dir / 'checkpoint.pt'}" in out
    assert "last evaluation  none (eval_every=0)" in out
    resume = out.split("  resume           ")[1].strip()
    assert resume.startswith("scrimp-train --preset compact") and resume.endswith("--set epochs=100000 --resume")
    assert not (run_dir / "log.jsonl").exists()  # nothing of the cut iteration is logged
    assert load_checkpoint(run_dir / "checkpoint.pt", SCRIMPNet(tiny(tmp_path).network()), None)["iteration"] == 0
    # --resume continues from it (with fewer epochs, to finish here)
    assert main(args + ["--set", "epochs=1", "--set", "max_minutes=0", "--resume", "--iterations", "1"]) == 0
    out = capsys.readouterr().out
    assert "scrimp-train stopped: --iterations 1 done" in out and "  iterations       1 (1 this session)" in out
    assert "  world steps      16\n" in out  # 8 steps x 2 worlds


def test_the_first_evaluation_counts_against_the_time_limit(tmp_path, capsys):
    config = tiny(tmp_path, "imitation_ratio=0", "dagger_states=0", "eval_every=1", "eval_episodes=1", "max_minutes=0.001")
    result = train(config, progress=False)  # 0.06 s: less than the untrained network's first evaluation
    assert (result["stopped"], result["cut"], result["state"]["iteration"]) == ("max_minutes", "the first evaluation", 0)
    assert result["session_seconds"] < 0.06 + 2.0
    assert not (tmp_path / "run" / "log.jsonl").exists() and (tmp_path / "run" / "checkpoint.pt").exists()
    resumed = train(tiny(tmp_path, "imitation_ratio=0", "dagger_states=0", "eval_every=1", "eval_episodes=1"), resume=True, progress=False, max_iterations=1)
    assert resumed["stopped"] == "iterations"
    log = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in log] == [-1, 0]  # the cut evaluation was redone first
    assert resumed["last_eval"]["iteration"] == 0 and "eval_sr" in resumed["last_eval"]
    text = summary(resumed, config, "scrimp-train --resume")
    assert "last evaluation  success " in text and "after iteration 0, 16 world steps" in text
    with pytest.raises(ScrimpError, match="max_minutes must be >= 0"):
        tiny(tmp_path, "max_minutes=-1")


def test_the_progress_bar_follows_the_limit_in_force(tmp_path, capsys):
    timed = progress_bar(tiny(tmp_path, "max_minutes=2"), 0, 5, True)
    assert (timed.unit, timed.total) == ("s", 120)  # minutes set: a bar in time, whatever else is set
    timed.tick(30.4)
    timed.advance(16, 31.0)
    timed.close()
    shown = capsys.readouterr().err
    assert "max_minutes=2:" in shown and "0:31 of 2:00, 1:29 left" in shown and "26%" in shown
    assert "30,000,000" not in shown and "30000000" not in shown
    iterations = progress_bar(tiny(tmp_path), 0, 5, False)
    assert (iterations.unit, iterations.total) == ("iteration", 5)
    steps = progress_bar(tiny(tmp_path, "total_steps=1000"), 200, None, False)
    assert (steps.unit, steps.total) == ("step", 1000)
    result = train(tiny(tmp_path, "imitation_ratio=0", "dagger_states=0", "max_minutes=2"), progress=True, max_iterations=1)
    assert result["stopped"] == "iterations"
    assert "0:00 of 2:00, 2:00 left" in capsys.readouterr().err  # the run drew its bar in time


def test_a_learner_on_another_device_trains_alike_through_its_cpu_copy_of_the_policy(tmp_path, monkeypatch):
    """On a GPU the rollouts act with a CPU copy of the learner's network, synced every iteration and
    before every evaluation; forced here on the CPU, that copy must train exactly as the shared network."""
    from training import train as train_module

    settings = ["num_worlds=2", "rollout_steps=16", "epochs=1", "threads=1", "eval_every=2", "eval_episodes=1", "imitation_ratio=0.5",
                "dagger_states=1", "world_size=10", "density=0.2", "minibatch_size=256"]

    def run(name):
        config = make_config("compact", None, settings, run_dir=str(tmp_path / name), seed=6)
        result = train(config, progress=False, max_iterations=3)
        return result["net"].state_dict(), (tmp_path / name / "log.jsonl").read_text()

    shared, shared_log = run("shared")
    monkeypatch.setattr(train_module, "needs_policy_copy", lambda device: True)
    copied, copied_log = run("copied")
    assert all(torch.equal(shared[k], copied[k]) for k in shared)
    strip = lambda log: [{k: v for k, v in json.loads(line).items() if "second" not in k} for line in log.splitlines()]  # noqa: E731
    assert strip(shared_log) == strip(copied_log)  # the evaluations too


def test_a_device_torch_cannot_use_is_refused(tmp_path):
    with pytest.raises(ScrimpError, match="TrainConfig.device must be"):
        make_config("compact", None, ["device=tpu9"], run_dir=str(tmp_path))
    if not torch.cuda.is_available():
        config = make_config("compact", None, ["device=cuda"], run_dir=str(tmp_path))
        with pytest.raises(ScrimpError, match="torch sees no CUDA GPU"):
            train(config, progress=False, max_iterations=1)


def test_a_value_only_run_changes_the_value_heads_alone(tmp_path):
    base = ["imitation_ratio=0", "dagger_states=0", "tie_break=pibt", "learning_rate=0.01"]
    torch.manual_seed(0)
    start = SCRIMPNet(tiny(tmp_path, *base).network())
    save_checkpoint(tmp_path / "start.pt", start, torch.optim.Adam(start.parameters()), tiny(tmp_path, *base), {})
    config = tiny(tmp_path, *base, "trainable=value", f"init_weights={tmp_path / 'start.pt'}")
    after = train(config, progress=False, max_iterations=2)["net"].state_dict()
    value_keys = {"heads.value_ex.weight", "heads.value_ex.bias", "heads.value_in.weight", "heads.value_in.bias"}
    changed = {key for key, value in start.state_dict().items() if not torch.equal(value, after[key])}
    assert changed and changed <= value_keys and "heads.value_ex.weight" in changed
    with pytest.raises(ScrimpError, match="imitation_ratio=0"):
        tiny(tmp_path, "trainable=value", "imitation_ratio=0.5")
    with pytest.raises(ScrimpError, match="trainable"):
        tiny(tmp_path, "trainable=heads")
    with pytest.raises(ScrimpError, match="other parameters"):  # resuming it as a full run: Adam holds the value heads' state only
        train(tiny(tmp_path, *base), resume=True, progress=False, max_iterations=1)


def _sets(settings: list[str]) -> list[str]:
    return [word for item in settings for word in ("--set", item)]


def test_the_readme_resume_line_keeps_the_settings_the_run_was_started_with(tmp_path, capsys):
    """The README's resume line, run as written (HOME a fresh folder), after a session with a time limit: it
    goes on with the run's own settings, so it stops by the same limit, and config.json keeps it (it used to
    train toward 3e7 steps with the defaults, config.json rewritten with max_minutes 0)."""
    lines = [line.split("#")[0].strip() for line in (ROOT / "README.md").read_text().splitlines()]
    (resume_line,) = [line for line in lines if line.startswith(".venv/bin/scrimp-train ") and line.endswith(" --resume")]
    run_dir = tmp_path / "runs" / "compact"  # ~/runs/compact
    first = _sets(TINY + ["imitation_ratio=0", "dagger_states=0", "epochs=100000", "max_minutes=0.05"])  # iterations of hours: cut at 3 s
    assert main(["--preset", "compact", "--run-dir", str(run_dir), "--no-progress", *first]) == 0
    assert "scrimp-train stopped: max_minutes=0.05 reached (iteration 0; redone on resume)" in capsys.readouterr().out
    started_with = json.loads((run_dir / "config.json").read_text())
    command = resume_line.replace(".venv/bin/", f"{BIN}/", 1)
    began = time.perf_counter()
    done = subprocess.run(["bash", "-c", command], cwd=ROOT, env={**os.environ, "HOME": str(tmp_path)}, capture_output=True, text=True,
                          timeout=150)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "scrimp-train stopped: max_minutes=0.05 reached (iteration 0; redone on resume)" in done.stdout
    assert time.perf_counter() - began < 150
    assert json.loads((run_dir / "config.json").read_text()) == started_with  # max_minutes 0.05, the tiny worlds, 100000 epochs


def test_settings_given_with_resume_win_over_the_saved_ones(tmp_path):
    from training.config import make_config

    train(tiny(tmp_path, "imitation_ratio=0", "dagger_states=0", "max_minutes=30"), progress=False, max_iterations=1)
    run_dir = str(tmp_path / "run")
    resumed = make_config(None, None, ["epochs=2"], resume=True, run_dir=run_dir)
    assert (resumed.max_minutes, resumed.num_worlds, resumed.epochs, resumed.learning_rate) == (30.0, 2, 2, 3e-4)
    assert make_config("compact", None, [], resume=True, run_dir=run_dir).epochs == 1  # the preset's defaults do not come back
    with pytest.raises(ScrimpError, match="--resume: no .*nothing/config.json: the settings the run was started with"):
        make_config(None, None, [], resume=True, run_dir=str(tmp_path / "nothing"))


def test_ctrl_c_inside_an_iteration_stops_like_the_time_limit(tmp_path, monkeypatch, capsys):
    """Ctrl-C in the PPO epochs of iteration 2: exit 130, the summary with the checkpoint and the resume line,
    the checkpoint of the state after iteration 1, and the resumed run takes the step of an uninterrupted one."""
    base = ["imitation_ratio=0", "dagger_states=0"]
    full = train(tiny(tmp_path / "a", *base), progress=False, max_iterations=3)["net"]
    ppo, real_optimize = stop_in_iteration_two(monkeypatch, KeyboardInterrupt())
    run_dir = tmp_path / "b" / "run"
    args = ["--preset", "compact", "--run-dir", str(run_dir), "--no-progress", *_sets(TINY + base)]
    try:
        code = main(args + ["--iterations", "3"])
    except KeyboardInterrupt:  # (pytest would take it for the user's and stop the whole run)
        pytest.fail("Ctrl-C escaped scrimp-train as a KeyboardInterrupt")
    assert code == 130
    out = capsys.readouterr().out
    assert "scrimp-train stopped: interrupted (Ctrl-C; iteration 2; redone on resume)" in out
    assert f"  checkpoint       {run_dir / 'checkpoint.pt'}" in out and "  iterations       2 (2 this session)" in out
    assert out.split("  resume           ")[1].strip().endswith("--set checkpoint_every=1 --set threads=1 --set imitation_ratio=0"
                                                                 " --set dagger_states=0 --iterations 3 --resume")
    monkeypatch.setattr(ppo, "optimize", real_optimize)
    assert main(["--run-dir", str(run_dir), "--no-progress", "--resume", "--iterations", "1"]) == 0
    net = SCRIMPNet(tiny(tmp_path).network())
    assert load_checkpoint(run_dir / "checkpoint.pt", net, None)["iteration"] == 3
    for a, b in zip(full.parameters(), net.parameters()):
        assert torch.equal(a, b)
    log = [json.loads(line) for line in (run_dir / "log.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in log] == [0, 1, 2]  # the interrupted iteration was not logged, then done once


def test_ctrl_c_prints_where_the_checkpoint_is_and_no_traceback(tmp_path):
    """A real SIGINT into a long iteration of a real scrimp-train process (it printed a KeyboardInterrupt
    traceback from inside torch)."""
    run_dir = tmp_path / "run"
    command = [str(BIN / "scrimp-train"), "--preset", "compact", "--run-dir", str(run_dir), "--no-progress",
               *_sets(TINY + ["imitation_ratio=0", "dagger_states=0", "epochs=100000"])]
    # (a shell's background job starts with SIGINT ignored, and Python leaves it so: the child gets the default back)
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.monotonic() + 120
        while not (run_dir / "config.json").exists() and time.monotonic() < deadline and process.poll() is None:
            time.sleep(0.1)
        time.sleep(3.0)  # into iteration 0's epochs
        process.send_signal(signal.SIGINT)
        out, err = process.communicate(timeout=120)
    finally:
        process.kill()
    assert process.returncode == 130, err[-2000:]
    assert "Traceback" not in err and "KeyboardInterrupt" not in err
    assert "scrimp-train stopped: interrupted (Ctrl-C; iteration 0; redone on resume)" in out
    assert f"  checkpoint       {run_dir / 'checkpoint.pt'}" in out and "  resume           scrimp-train --preset compact" in out
    assert load_checkpoint(run_dir / "checkpoint.pt", SCRIMPNet(tiny(tmp_path).network()), None)["iteration"] == 0


def test_equal_evaluation_curves_stay_visible_one_over_the_other():
    """In curves.png the evaluation at 0% and at 15% obstacles are often both 100%: each curve of a panel has its
    own line style and marker, the one drawn first the widest, so the one under the other shows (it was hidden)."""
    import matplotlib.pyplot as plt

    from training.plots import curves_figure

    records = [{"iteration": i, "world_steps": 16 * i, "eval_sr_0": 100.0, "eval_sr_15": 100.0, "eval_sr_30": 50.0 + i} for i in range(80)]
    figure = curves_figure(records)
    try:
        panel = next(axis for axis in figure.axes if axis.get_title().startswith("evaluation success"))
        lines = panel.get_lines()
        assert [line.get_label() for line in lines] == ["eval_sr_0", "eval_sr_15", "eval_sr_30"]
        assert len({(line.get_linestyle(), line.get_marker()) for line in lines}) == 3
        assert all(line.get_marker() not in (None, "None", "") for line in lines)  # markers on long curves too (80 points)
        first, over = lines[0], lines[1]  # equal: the first stays visible round the second
        assert first.get_linewidth() > over.get_linewidth() and first.get_markersize() > over.get_markersize()
    finally:
        plt.close(figure)


def test_the_rollout_shield_keeps_guide_costs_by_agent_as_the_planner_does(tmp_path):
    """The shield's guided order in the rollouts: one guide per agent of the canvas, forgotten when the agent's
    episode starts anew (as a Planner after ``reset()``), and all started afresh on a new canvas graph."""
    config = tiny(tmp_path, "tie_break=pibt", "num_agents=4", "density=0.3")
    net = SCRIMPNet(config.network())
    env = VectorScrimpEnv(config.num_worlds, config.env_config(intrinsic=False))
    agents = Agents(net, config, config.num_worlds)
    observation, _ = env.reset(seed=3)
    agents.act(env, observation, 3, 0, False)
    first, n = agents.guidance, config.num_agents
    assert first is not None and len(first) == env.num_agents
    agents.reset(np.arange(n))  # world 0 starts anew
    assert len(first) == env.num_agents - n
    before = env.distances.graph
    observation, _ = env.reset(seed=4)  # other maps: a new canvas graph
    assert env.distances.graph is not before
    agents.act(env, observation, 4, 0, False)
    assert agents.guidance is not first and len(agents.guidance) == env.num_agents
