"""The training loop of SCRIMPNet: PPO + imitation learning, one function to read top to bottom (``train``).

Each iteration starts every world afresh from a seed keyed by ``(seed, iteration)``, so an iteration
is a pure function of the weights, the optimizer state and the iteration number: a run resumed from a
checkpoint takes exactly the step the uninterrupted run would have taken. ``max_minutes`` counts the
whole session; when it runs out inside an iteration, that iteration is discarded (the checkpoint is of
the state before it) and the resumed run redoes it. An iteration is either

- a PPO iteration: ``rollout_steps`` steps of ``num_worlds`` worlds, actions drawn from the policy and
  made conflict-free by value-based tie-breaking (``scrimp_runtime.planning.tie_breaking``; or the
  collision shield of deployment with ``tie_break = "pibt"``), GAE on the
  extrinsic and intrinsic streams, then ``epochs`` passes of clipped PPO over sequences of
  ``sequence_length`` steps (the message emitted at t reaches the loss at t+1 through the comm block),
  plus DAgger: a few visited states relabelled by the centralized expert planning from them; or
- an imitation iteration (probability ``imitation_ratio``): the expert solves fresh instances and the
  network is trained by behaviour cloning on the states of those demonstrations.

Everything the trainer knows about the world comes from ``scrimp_runtime``. The parts the loop calls,
each in a file named for what it does: ``config`` (the settings), ``clock`` (the session's time limit),
``agents`` (the acting policy), ``rollouts`` (collecting worlds' steps), ``workers`` (who collects them:
here, or ``ray_workers`` on Ray), ``replay`` (sequences, minibatches, the optimizer step), ``ppo``,
``imitation`` (the expert's demonstrations and DAgger), ``evaluation``, ``checkpoints``, ``device``,
``progress`` and ``plots``; ``cli`` is ``scrimp-train``.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import torch

from scrimp_runtime.env.environment import VectorScrimpEnv
from scrimp_runtime.errors import ScrimpError
from scrimp_runtime.world.keyed_random import keyed_hash, keyed_uniform

from .agents import Agents
from .checkpoints import load_checkpoint, save_checkpoint
from .clock import SessionClock, TimeLimitReached, interrupts_deferred
from .config import TrainConfig
from .device import learner_device, needs_policy_copy
from .evaluation import evaluate
from .imitation import dagger_update, imitation_iteration
from .network import SCRIMPNet
from .ppo import ppo_update
from .progress import progress_bar, tensorboard_writer
from .rollouts import merge_rollouts
from .workers import LocalWorkers


def set_learning_rate(optimizer, learning_rate: float) -> None:
    """The configured step size, also on a resumed run (the optimizer's saved state carries the old one)."""
    for group in optimizer.param_groups:
        group["lr"] = learning_rate


def learning_rate_at(config: TrainConfig, iteration: int) -> float:
    """The step size of ``iteration``: ``learning_rate``, ramped up linearly over the first ``lr_warmup`` iterations."""
    if config.lr_warmup and iteration < config.lr_warmup:
        return config.learning_rate * (iteration + 1) / config.lr_warmup
    return config.learning_rate


def iteration_seed(seed: int, iteration: int) -> int:
    return int(keyed_hash(seed, 0x7A1, iteration)[0] >> np.uint64(2))


def train(config: TrainConfig, resume: bool = False, progress: bool = True, max_iterations: int | None = None, ray_address: str | None = None) -> dict:
    """Train until ``total_steps``, ``max_iterations`` (this session's) or ``max_minutes``, whichever comes first.

    ``max_minutes`` bounds the whole session, from this call on (the first evaluation included). The
    clock is checked at safe points inside an iteration (see ``SessionClock``); when it is spent, the
    unfinished iteration (its evaluation included) is discarded: the weights and the optimizer go back
    to where it started, nothing of it is logged, and the checkpoint is written of that last complete
    state. A resumed run redoes the iteration from its key ``(seed, iteration)``, so it takes exactly
    the steps of an uninterrupted run. A first evaluation cut short is redone on resume likewise.
    Ctrl-C (``KeyboardInterrupt``) stops the session the same way, wherever it falls.

    Returns ``state`` (the counters saved), ``last`` (the last iteration's record), ``net``,
    ``stopped`` ("total_steps", "iterations", "max_minutes" or "interrupted"), ``cut`` (where the time limit
    or the interruption fell: "iteration N", "the first evaluation", "between iterations"; None otherwise), ``iterations_done`` (this session),
    ``session_seconds``, ``checkpoint`` and ``last_eval`` (the last evaluation record in the log, or None).

    ``ray_address`` (``--ray``; "local" for a local instance, else a cluster's address) collects the
    rollout's ``rollout_workers`` shares on Ray actors and makes the expert's plans there; the learner
    stays in this process. The result is the same as without Ray for the same ``rollout_workers``.
    """
    clock = SessionClock(config.max_minutes)
    torch.set_num_threads(config.threads)
    torch.manual_seed(config.seed)
    run_dir = Path(config.run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    device = learner_device(config.device)
    net = SCRIMPNet(config.network()).to(device)  # the learner
    learned = net.value_parameters() if config.trainable == "value" else net.parameters()  # (a value-only run: the policy frozen)
    optimizer = torch.optim.Adam(learned, lr=config.learning_rate)
    policy = SCRIMPNet(config.network()) if needs_policy_copy(device) else net  # what acts: always on the CPU
    checkpoint = run_dir / "checkpoint.pt"
    state = {"iteration": 0, "world_steps": 0, "wall_seconds": 0.0}
    if resume and checkpoint.exists():
        state = load_checkpoint(checkpoint, net, optimizer)  # each iteration sets its own step size (learning_rate_at)
    elif resume:
        raise ScrimpError(f"--resume: no checkpoint at {checkpoint}")
    elif config.init_weights:
        load_checkpoint(Path(config.init_weights), net, None)
    (run_dir / "config.json").write_text(json.dumps(dataclasses.asdict(config), indent=2))
    log_path = run_dir / "log.jsonl"
    writer = tensorboard_writer(run_dir)
    env = VectorScrimpEnv(config.num_worlds, config.env_config(intrinsic=False))  # imitation's demonstrations
    agents = Agents(policy, config, config.num_worlds)

    def sync_policy() -> None:
        if policy is not net:
            policy.load_state_dict(net.state_dict())

    if ray_address is None:
        workers = LocalWorkers(config, policy)
    else:
        from .ray_workers import RayWorkers  # Ray only when asked for

        workers = RayWorkers(config, net, ray_address)
    bar = progress_bar(config, state["world_steps"], max_iterations, progress)
    clock.tick = bar.tick
    last = {}
    iterations_done = 0
    stopped = phase = start_of_iteration = None
    try:
        if config.eval_every and state["iteration"] == 0 and not log_path.exists():
            phase = "the first evaluation"
            sync_policy()
            baseline = evaluate(policy, config, config.eval_episodes, clock=clock)  # the untrained network, the baseline of every curve
            with log_path.open("a") as log:
                log.write(json.dumps({"iteration": -1, "kind": "eval", "world_steps": 0} | baseline) + "\n")
        while True:
            if state["world_steps"] >= config.total_steps:
                stopped = "total_steps"
                break
            if max_iterations is not None and iterations_done >= max_iterations:
                stopped = "iterations"
                break
            phase = "between iterations"
            clock.check()
            started = time.perf_counter()
            replaced_before = workers.replaced
            iteration = state["iteration"]
            phase = f"iteration {iteration}"
            start_of_iteration = copy.deepcopy((net.state_dict(), optimizer.state_dict()))  # what a cut-short iteration goes back to
            sync_policy()
            set_learning_rate(optimizer, learning_rate_at(config, iteration))
            seed = iteration_seed(config.seed, iteration)
            rng = np.random.default_rng(seed)
            intrinsic = state["world_steps"] >= config.intrinsic_start
            env.config = config.env_config(intrinsic)
            record = {"iteration": iteration}
            if float(keyed_uniform(config.seed, 0xB0C, iteration)[0]) < config.imitation_ratio:
                record["kind"] = "imitation"
                record |= imitation_iteration(env, agents, net, optimizer, config, seed, intrinsic, rng, clock, workers)
                world_steps = record["demonstration_steps"]
            else:
                record["kind"] = "ppo"
                parts = workers.rollouts(seed, intrinsic, clock)
                clock.check()
                rollout = merge_rollouts([part[0] for part in parts])
                last_ex, last_in = (np.concatenate([part[k] for part in parts]) for k in (1, 2))
                record |= ppo_update(net, optimizer, config, rollout, last_ex, last_in, intrinsic, rng, clock)
                if config.dagger_states:
                    record |= dagger_update(net, optimizer, config, rollout, seed, rng, clock, workers)
                finished = rollout.episodes
                # a rollout is shorter than the episode limit, so only solved episodes end inside it
                record["episodes_solved"] = sum(m.solved for m in finished)
                record["reward_ex"] = float(rollout.reward_ex.mean())
                world_steps = config.rollout_steps * config.num_worlds
            seconds = time.perf_counter() - started
            if workers.replaced > replaced_before:
                record["replaced_actors"] = workers.replaced - replaced_before  # died and redone this iteration
            if config.eval_every and (iteration + 1) % config.eval_every == 0:
                sync_policy()
                record |= evaluate(policy, config, config.eval_episodes, clock=clock)
            with interrupts_deferred():  # the iteration is complete: it is booked whole, and nothing of it is undone
                start_of_iteration = None
                state["iteration"] = iteration + 1
                state["world_steps"] += world_steps
                state["wall_seconds"] += seconds
                record |= {"world_steps": state["world_steps"], "seconds": seconds, "world_steps_per_second": world_steps / seconds, "wall_seconds": state["wall_seconds"]}
                with log_path.open("a") as log:
                    log.write(json.dumps(record) + "\n")
                if writer is not None:
                    for key, value in record.items():
                        if isinstance(value, (int, float)) and not isinstance(value, bool):
                            writer.add_scalar(key, value, state["world_steps"])
                if config.checkpoint_every and state["iteration"] % config.checkpoint_every == 0:
                    save_checkpoint(checkpoint, net, optimizer, config, state)
                bar.advance(world_steps, clock.elapsed())
                bar.set_postfix({k: (round(v, 3) if isinstance(v, float) else v) for k, v in record.items() if k in ("kind", "imitation", "policy", "eval_sr", "episodes_solved")})
                last = record
                iterations_done += 1
                phase = "between iterations"
    except (TimeLimitReached, KeyboardInterrupt) as stop:  # (Ctrl-C: wherever it falls, as the time limit at a safe point)
        stopped = "max_minutes" if isinstance(stop, TimeLimitReached) else "interrupted"
        if start_of_iteration is not None:
            net.load_state_dict(start_of_iteration[0])
            optimizer.load_state_dict(start_of_iteration[1])
    finally:
        workers.close()
    save_checkpoint(checkpoint, net, optimizer, config, state)
    bar.close()
    return {"state": state, "last": last, "net": net, "stopped": stopped, "cut": phase if stopped in ("max_minutes", "interrupted") else None,
            "iterations_done": iterations_done, "session_seconds": clock.elapsed(), "checkpoint": checkpoint, "last_eval": _last_evaluation(log_path)}


def _last_evaluation(log_path: Path) -> dict | None:
    if not log_path.exists():
        return None
    records = [json.loads(line) for line in log_path.read_text().splitlines() if line.strip()]
    return next((r for r in reversed(records) if r.get("eval_sr") is not None), None)
