"""scrimp-train --ray: rollout shares on Ray actors give the in-process trainer's weights, on a local
instance and on a two-node cluster, also when an actor dies mid-iteration."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import pytest

ray = pytest.importorskip("ray")
torch = pytest.importorskip("torch")

from training import ray_workers  # noqa: E402
from training.cli import main  # noqa: E402
from training.config import make_config  # noqa: E402
from training.train import train  # noqa: E402
from training.workers import RolloutWorker  # noqa: E402

# seed 6: iteration 0 is imitation (the expert's plans on the actors), 1 and 2 are PPO with DAgger
SETTINGS = ["num_worlds=4", "rollout_workers=2", "rollout_steps=16", "epochs=1", "threads=1", "eval_every=0", "imitation_ratio=0.5",
            "dagger_states=2", "world_size=10", "density=0.2", "minibatch_size=256", "checkpoint_every=1"]


def run(tmp: Path, name: str, ray_address=None, iterations: int = 3) -> tuple[dict, list[dict]]:
    config = make_config("compact", None, SETTINGS, run_dir=str(tmp / name), seed=6)
    result = train(config, progress=False, max_iterations=iterations, ray_address=ray_address)
    log = [json.loads(line) for line in (tmp / name / "log.jsonl").read_text().splitlines()]
    return result["net"].state_dict(), log


def same_weights(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.fixture(scope="module")
def in_process(tmp_path_factory):
    weights, log = run(tmp_path_factory.mktemp("inprocess"), "run")
    assert [r["kind"] for r in log] == ["imitation", "ppo", "ppo"]
    return weights


def test_a_local_ray_instance_trains_the_weights_the_in_process_trainer_does(tmp_path, in_process):
    weights, log = run(tmp_path, "ray", ray_address="local")
    assert same_weights(weights, in_process)
    assert "replaced_actors" not in log[1] and not ray.is_initialized()  # nobody died; Ray was shut down after


def test_a_different_split_trains_differently(tmp_path, in_process):
    """The split is part of the experiment (the shares' seeds), so the equality above is not vacuous."""
    config = make_config("compact", None, SETTINGS + ["rollout_workers=1"], run_dir=str(tmp_path / "one"), seed=6)
    assert not same_weights(train(config, progress=False, max_iterations=3)["net"].state_dict(), in_process)


class DiesOnce(RolloutWorker):
    """A rollout actor whose first rollout, of all actors together, kills its process (the marker file says who went first)."""

    def rollout(self, *args, **kwargs):
        marker = Path(os.environ["SCRIMP_TEST_DIE_ONCE"])
        try:  # created atomically: of two actors that start their rollouts together, only one dies
            fd = os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            return super().rollout(*args, **kwargs)
        os.write(fd, str(os.getpid()).encode())
        os.close(fd)
        os._exit(1)


def test_an_actor_that_dies_mid_iteration_is_replaced_its_share_redone_and_training_goes_on(tmp_path, in_process, monkeypatch, capfd):
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])  # the actors get the class itself, not this module's name
    marker = tmp_path / "died"
    monkeypatch.setenv("SCRIMP_TEST_DIE_ONCE", str(marker))  # the local instance's workers inherit the environment
    monkeypatch.setattr(ray_workers, "RolloutWorker", DiesOnce)
    weights, log = run(tmp_path, "dies", ray_address="local")
    assert marker.exists()  # an actor did die, in the first PPO iteration's rollout
    assert log[1]["replaced_actors"] == 1 and "replaced_actors" not in log[2]
    assert "a Ray actor died working on item" in capfd.readouterr().err
    assert same_weights(weights, in_process)  # its share was collected again, alike


def test_a_two_node_cluster_trains_the_same_weights(tmp_path, in_process):
    from ray.cluster_utils import Cluster

    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
    try:
        cluster.add_node(num_cpus=1)
        cluster.wait_for_nodes()
        weights, _ = run(tmp_path, "cluster", ray_address=cluster.address)
    finally:
        cluster.shutdown()
    assert same_weights(weights, in_process)


def test_the_command_line_refuses_a_cluster_that_is_not_there_and_a_split_that_does_not_fit(tmp_path, capsys):
    base = ["--run-dir", str(tmp_path / "cli"), "--no-progress", "--iterations", "1"] + [a for s in SETTINGS for a in ("--set", s)]
    assert main(base + ["--ray", "127.0.0.1:1"]) == 2
    assert "no Ray cluster answers at '127.0.0.1:1'" in capsys.readouterr().err
    assert main(base + ["--set", "num_worlds=5"]) == 2
    assert "num_worlds (5) must be a multiple of rollout_workers (2)" in capsys.readouterr().err
