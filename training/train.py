"""scrimp-train: PPO + imitation learning of SCRIMPNet, one readable loop.

    scrimp-train --preset compact --run-dir runs/compact --set total_steps=200000
    scrimp-train --preset compact --run-dir runs/compact --set max_minutes=20    # then the same with --resume
    scrimp-train --config my.toml --resume
    scrimp-train plot runs/compact
    scrimp-train weights runs/compact/checkpoint.pt weights.pt     # weights only, to fine-tune from
    scrimp-train --set init_weights=weights.pt ...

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

Everything the trainer knows about the world comes from ``scrimp_runtime``.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import math
import os
import shlex
import sys
import time
import tomllib
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F

from scrimp_runtime.env.environment import EnvConfig, VectorScrimpEnv
from scrimp_runtime.errors import ScrimpError
from scrimp_runtime.world.keyed_random import keyed_hash, keyed_uniform
from scrimp_runtime.world.rules import NUM_ACTIONS, STAY
from scrimp_runtime.world.scenario import random_instance
from scrimp_runtime.planning.pibt import DEFAULT_SHIELD_PRIORITY, next_counters, next_waits, own_priorities, settle_with_shield
from scrimp_runtime.planning.planner import SETTLE_MODES
from scrimp_runtime.planning.tie_breaking import draw_actions, holds_goals, resolve_conflicts

from .demonstrations import DemonstrationStore
from .expert import ExpertConfig, plan
from .network import PRESETS, NetworkConfig, SCRIMPNet, network_config


# ============================================================================================ config
@dataclass
class TrainConfig:
    # run
    run_dir: str = field(default="runs/scrimp", metadata={"help": "where checkpoints and logs go (outside the repository)"})
    seed: int = field(default=0, metadata={"help": "seed of every draw: instances, actions, minibatches"})
    preset: str = field(default="compact", metadata={"help": f"network preset: {', '.join(PRESETS)}"})
    total_steps: int = field(default=30_000_000, metadata={"help": "world steps to train for (the paper: 3e7)"})
    threads: int = field(default=2, metadata={"help": "torch intra-op threads"})
    device: str = field(default="auto", metadata={"help": (
        "the learner's torch device: auto (cuda when torch sees a GPU, else cpu), cpu, cuda or cuda:N; rollouts, "
        "demonstrations and evaluations always run a CPU copy of the policy")})
    init_weights: str = field(default="", metadata={"help": "start from these weights (scrimp-train weights writes them); ignored on --resume"})
    max_minutes: float = field(default=0.0, metadata={"help": (
        "stop after this much wall time of the session (all of it counts, the first evaluation included) and write a checkpoint to "
        "--resume from; an iteration the limit cuts short is discarded and redone on resume, so the resumed run takes the steps of "
        "an uninterrupted one; 0 = no limit")})
    # environment
    num_worlds: int = field(default=16, metadata={"help": "worlds stepped together"})
    rollout_workers: int = field(default=1, metadata={"help": (
        "shares the PPO rollout's worlds are split into, each collected by its own batched environment (with --ray: one Ray actor "
        "each); num_worlds must be a multiple. The same split gives the same training with and without --ray")})
    num_agents: int = field(default=8, metadata={"help": "agents per world (the paper: 8)"})
    world_size: int = field(default=0, metadata={"help": "world side; 0 = the paper's distribution {10, 25, 40}"})
    density: float = field(default=-1.0, metadata={"help": "obstacle density; < 0 = the paper's triangular distribution"})
    map: str = field(default="", metadata={"help": "a built-in map name or .map path mixed into the world distribution ('' = none)"})
    map_probability: float = field(default=1.0, metadata={"help": "share of episodes on `map` (1 = only that map)"})
    families: str = field(default="", metadata={"help": "generated map families mixed in, comma-separated (maze, rooms, warehouse, city; '' = none)"})
    family_probability: float = field(default=0.0, metadata={"help": "share of the episodes not on `map` that are on a new map of one of `families`"})
    fov: int = field(default=3, metadata={"help": "field of view (odd, >= 3)"})
    max_episode_steps: int = field(default=256, metadata={"help": "episode limit"})
    rollout_steps: int = field(default=128, metadata={"help": "steps per world per PPO iteration"})
    tie_break: str = field(default="value", metadata={"help": (
        "value (the paper's), random or stop (its ablations), or pibt (the collision shield of deployment; agents on their goals "
        "hold them as Planner's hold_goals does, and PPO's ratio is then of the action taken)")})
    comm_radius: float = field(default=0.0, metadata={"help": "local communication radius in cells; 0 = global"})
    # PPO (the authors' coefficients)
    learning_rate: float = field(default=1e-5, metadata={"help": "Adam learning rate (the authors: 1e-5)"})
    lr_warmup: int = field(default=0, metadata={"help": (
        "iterations over which the learning rate grows linearly to learning_rate at the start of a run (0 = none): a fine-tune from "
        "init_weights starts with an empty Adam, whose first steps are about learning_rate per weight whatever the gradient's noise")})
    gamma: float = field(default=0.95, metadata={"help": "discount"})
    gae_lambda: float = field(default=0.95, metadata={"help": "GAE lambda"})
    clip: float = field(default=0.2, metadata={"help": "PPO ratio and value clip"})
    grad_clip: float = field(default=10.0, metadata={"help": "gradient norm clip"})
    epochs: int = field(default=10, metadata={"help": "PPO epochs per iteration"})
    minibatch_size: int = field(default=1024, metadata={"help": "agent-steps per minibatch"})
    sequence_length: int = field(default=8, metadata={"help": "steps per training sequence (BPTT through LSTM and messages)"})
    entropy_coef: float = field(default=0.01, metadata={"help": "entropy bonus"})
    value_coef: float = field(default=0.08, metadata={"help": "each of the two value losses"})
    valid_coef: float = field(default=0.5, metadata={"help": "valid-action BCE"})
    blocking_coef: float = field(default=0.5, metadata={"help": "blocking BCE"})
    intrinsic_start: int = field(default=1_000_000, metadata={"help": "world steps before intrinsic rewards start"})
    intrinsic_weight: float = field(default=0.2, metadata={"help": "weight of the intrinsic value and advantage"})
    # imitation
    imitation_ratio: float = field(default=0.1, metadata={"help": "probability that an iteration is behaviour cloning"})
    imitation_coef: float = field(default=1.0, metadata={"help": "weight of the cross-entropy on expert actions"})
    dagger_states: int = field(default=4, metadata={"help": "visited states relabelled by the expert per PPO iteration"})
    demo_store: str = field(default="", metadata={"help": "folder keeping every expert demonstration across iterations and runs ('' = none; outside the repository)"})
    demo_replay: float = field(default=0.0, metadata={"help": "share of imitation iterations that clone stored demonstrations instead of solving new instances"})
    expert_time_limit: float = field(default=2.0, metadata={"help": "seconds per expert plan before its fallback"})
    expert_suboptimality: float = field(default=1.5, metadata={"help": "ECBS bound w of the expert (1 = optimal CBS; the paper: ODrM* with inflation 2)"})
    # evaluation, logging, checkpoints
    eval_every: int = field(default=10, metadata={"help": "iterations between evaluations (0 = never)"})
    eval_episodes: int = field(default=10, metadata={"help": "instances per evaluation case (8 agents / 10x10 at 0, 15, 30%)"})
    checkpoint_every: int = field(default=5, metadata={"help": "iterations between checkpoints"})

    def __post_init__(self) -> None:
        positive = ("total_steps", "threads", "num_worlds", "rollout_workers", "num_agents", "rollout_steps", "epochs", "minibatch_size", "sequence_length")
        for name in positive:
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ScrimpError(f"TrainConfig.{name} must be a positive integer, got {getattr(self, name)!r}")
        if self.preset not in PRESETS:
            raise ScrimpError(f"TrainConfig.preset must be one of {', '.join(PRESETS)}, got {self.preset!r}")
        if self.tie_break not in SETTLE_MODES:
            raise ScrimpError(f"TrainConfig.tie_break must be one of {', '.join(SETTLE_MODES)}, got {self.tie_break!r}")
        if self.tie_break == "lacam":
            raise ScrimpError("TrainConfig.tie_break 'lacam' (the lookahead) is a deployment mode: the rollouts settle with the shield "
                              "('pibt'), by value, 'random' or 'stop'")
        if self.demo_replay and not self.demo_store:
            raise ScrimpError("TrainConfig.demo_replay needs demo_store (the folder to replay from)")
        for name in ("imitation_ratio", "demo_replay"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ScrimpError(f"TrainConfig.{name} must be in [0, 1], got {getattr(self, name)!r}")
        for name in ("gamma", "gae_lambda"):
            if not 0.0 < getattr(self, name) <= 1.0:
                raise ScrimpError(f"TrainConfig.{name} must be in (0, 1], got {getattr(self, name)!r}")
        for name in ("learning_rate", "clip", "grad_clip", "expert_time_limit"):
            if not getattr(self, name) > 0:
                raise ScrimpError(f"TrainConfig.{name} must be > 0, got {getattr(self, name)!r}")
        if not isinstance(self.lr_warmup, int) or isinstance(self.lr_warmup, bool) or self.lr_warmup < 0:
            raise ScrimpError(f"TrainConfig.lr_warmup must be a non-negative integer (iterations), got {self.lr_warmup!r}")
        if not 0 <= self.max_minutes < math.inf:
            raise ScrimpError(f"TrainConfig.max_minutes must be >= 0 (0 = no limit), got {self.max_minutes!r}")
        if self.device != "auto":
            try:
                torch.device(self.device)
            except RuntimeError as error:
                raise ScrimpError(f"TrainConfig.device must be auto, cpu, cuda or cuda:N, got {self.device!r} ({error})") from None
        if self.num_worlds % self.rollout_workers:
            raise ScrimpError(f"TrainConfig.num_worlds ({self.num_worlds}) must be a multiple of rollout_workers ({self.rollout_workers})")
        if self.rollout_steps % self.sequence_length:
            raise ScrimpError("TrainConfig.rollout_steps must be a multiple of sequence_length")
        self.env_config(intrinsic=False).tile_shape()  # validates the environment's keys and loads the map

    def env_config(self, intrinsic: bool) -> EnvConfig:
        return EnvConfig(
            num_agents=self.num_agents,
            size=self.world_size or None,
            density=None if self.density < 0 else self.density,
            map=self.map or None,
            map_probability=self.map_probability,
            families=tuple(f for f in self.families.split(",") if f),
            family_probability=self.family_probability,
            fov=self.fov,
            max_steps=self.max_episode_steps,
            intrinsic_rewards=intrinsic,
        )

    def network(self) -> NetworkConfig:
        return network_config(self.preset, fov=self.fov)


# Training settings of the compact preset: the network is small, so it can take a larger step size and
# more imitation than the authors' GPU run (measured on this 2-core machine; see the model card).
COMPACT_DEFAULTS = {"learning_rate": 3e-4, "epochs": 4, "imitation_ratio": 0.5, "num_worlds": 16, "rollout_steps": 64}


def make_config(preset: str | None = None, toml_path: str | None = None, overrides: list[str] | None = None, **kwargs) -> TrainConfig:
    """Defaults, then the preset's training defaults, then a TOML file, then ``key=value`` overrides."""
    values: dict = {}
    if toml_path:
        try:
            values.update(tomllib.loads(Path(toml_path).read_text()))
        except (OSError, tomllib.TOMLDecodeError) as error:
            raise ScrimpError(f"{toml_path}: cannot read the config: {error}") from error
    values.update(kwargs)
    chosen = preset or values.get("preset") or TrainConfig.preset
    merged = (COMPACT_DEFAULTS if chosen == "compact" else {}) | values | {"preset": chosen}
    known = {f.name: f for f in dataclasses.fields(TrainConfig)}
    for item in overrides or []:
        key, sep, raw = item.partition("=")
        if not sep:
            raise ScrimpError(f"override {item!r} must look like key=value")
        if key not in known:
            raise ScrimpError(f"unknown config key {key!r}; known: {', '.join(known)}")
        merged[key] = _parse_value(raw, type(getattr(TrainConfig(), key)), key)
    unknown = set(merged) - set(known)
    if unknown:
        raise ScrimpError(f"unknown config keys {sorted(unknown)}; known: {', '.join(known)}")
    for key, value in merged.items():
        expected = type(getattr(TrainConfig(), key))
        if expected is float and isinstance(value, int) and not isinstance(value, bool):
            merged[key] = float(value)
        elif not isinstance(merged[key], expected):
            raise ScrimpError(f"config key {key!r} must be {expected.__name__}, got {value!r}")
    return TrainConfig(**merged)


def _parse_value(raw: str, kind: type, key: str = "value"):
    try:
        if kind is bool:
            if raw.lower() not in ("1", "true", "yes", "0", "false", "no"):
                raise ValueError(raw)
            return raw.lower() in ("1", "true", "yes")
        if kind is int:
            number = float(raw) if "e" in raw.lower() else int(raw)
            if number != int(number):
                raise ValueError(raw)
            return int(number)
        return kind(raw)
    except (ValueError, OverflowError):
        raise ScrimpError(f"{key}: cannot read {raw!r} as {kind.__name__}") from None


# ============================================================================================ the session clock
class TimeLimitReached(Exception):
    """The session's ``max_minutes`` are spent (raised at a safe point; ``train`` catches it)."""


class SessionClock:
    """The wall clock of one training session and its ``max_minutes`` limit.

    ``check()`` is called at the safe points of the work (every rollout and evaluation step, every
    expert plan, every minibatch) and raises ``TimeLimitReached`` once the limit is spent, so the
    session overshoots its limit by at most one such unit (the longest: an expert plan, up to
    ``expert_time_limit`` plus its fallback). ``tick(elapsed)``, when set, is told the time at every
    check (the progress bar in minutes)."""

    def __init__(self, max_minutes: float = 0.0) -> None:
        self.start = time.perf_counter()
        self.limit = 60.0 * max_minutes if max_minutes else math.inf
        self.tick = None

    @property
    def limited(self) -> bool:
        return self.limit < math.inf

    def elapsed(self) -> float:
        return time.perf_counter() - self.start

    def check(self) -> None:
        elapsed = self.elapsed()
        if self.tick is not None:
            self.tick(elapsed)
        if elapsed >= self.limit:
            raise TimeLimitReached(f"max_minutes={self.limit / 60:g} reached")


NO_LIMIT = SessionClock()


# ============================================================================================ the policy
class Agents:
    """The network plus the recurrent state (LSTM ``h, c`` and last messages) of every agent in the batch."""

    def __init__(self, net: SCRIMPNet, config: TrainConfig, num_worlds: int) -> None:
        self.net, self.config, self.num_worlds = net, config, num_worlds
        total = num_worlds * config.num_agents
        self.h, self.c, self.messages = net.initial_state(total)
        self.agent_index = torch.arange(config.num_agents).repeat(num_worlds)
        self.counters, self.waits = np.zeros(total), np.zeros(total)  # the shield's priority state (tie_break "pibt")

    def reset(self, agents: np.ndarray) -> None:
        """Zero the recurrent state of agents whose episode starts anew."""
        if len(agents):
            index = torch.as_tensor(agents)
            self.h[index] = 0
            self.c[index] = 0
            self.messages[index] = 0
            self.counters[agents] = 0.0
            self.waits[agents] = 0.0

    def comm_mask(self, positions: np.ndarray) -> torch.Tensor | None:
        radius = self.config.comm_radius
        if radius <= 0:
            return None
        n = self.config.num_agents
        cells = torch.as_tensor(positions, dtype=torch.float32).reshape(-1, n, 2)
        return (torch.cdist(cells, cells) <= radius).reshape(-1, n)

    @torch.no_grad()
    def act(self, env: VectorScrimpEnv, observation: dict, seed: int, step: int, intrinsic: bool, tie_break: bool = True):
        """One decision step of every world: draw, tie-break, and advance the recurrent state."""
        cfg = self.config
        obs = torch.as_tensor(observation["obs"])
        vec = torch.as_tensor(observation["vec"])
        inputs = (self.h, self.c, self.messages)
        mask = self.comm_mask(env.positions)
        logits, value_ex, value_in, _, message, h_next, c_next, _, fused = self.net.step(
            obs, vec, *inputs, self.agent_index, cfg.num_agents, mask
        )
        weight = cfg.intrinsic_weight if intrinsic else 0.0
        policies = torch.softmax(logits, dim=-1).numpy().astype(np.float64)
        values = (value_ex + weight * value_in).numpy().astype(np.float64)
        ids = np.arange(len(policies))
        hold = np.all(env.positions == env.goals, axis=1) if holds_goals(cfg.tie_break) else None  # as Planner proposes
        proposed = draw_actions(policies, seed, ids, step, hold=hold)
        if cfg.tie_break == "stop" or not tie_break:
            actions = proposed  # the environment's stop rule applies (and its collision reward)
        elif cfg.tie_break == "pibt":  # the collision shield, as Planner settles in deployment
            self.counters = next_counters(self.counters, np.all(env.positions == env.goals, axis=1))
            own = own_priorities(DEFAULT_SHIELD_PRIORITY, env.distances, env.positions, env.goals, values, self.counters, self.waits)
            actions, outcome = settle_with_shield(env.distances, env.positions, env.goals, policies, proposed, own, seed=seed, step=step, agent_ids=ids)
            self.waits = next_waits(self.waits, outcome)
        else:

            def value_fn(agents: np.ndarray, hyp_obs: np.ndarray, hyp_vec: np.ndarray) -> np.ndarray:
                index = torch.as_tensor(agents)
                feat, h2, _ = self.net.encoder(torch.as_tensor(hyp_obs), torch.as_tensor(hyp_vec), h_next[index], c_next[index])
                _, v_ex, v_in, _, _ = self.net.heads(feat, h2, fused[index])
                return (v_ex + weight * v_in).numpy()

            result = resolve_conflicts(
                env.decision_state(), proposed, policies, values, value_fn, seed=seed, step=step, agent_ids=ids, mode=cfg.tie_break
            )
            actions = result.actions
        log_prob = np.log(np.maximum(policies[ids, actions], 1e-12))
        self.h, self.c, self.messages = h_next, c_next, message
        return actions, log_prob, value_ex.numpy(), value_in.numpy(), inputs


# ============================================================================================ returns
def gae(rewards: np.ndarray, values: np.ndarray, dones: np.ndarray, last_values: np.ndarray, gamma: float, lam: float):
    """Generalised advantage estimation over ``(T, A)`` arrays; ``dones[t]`` ends the episode after step t.

    Returns ``(advantages, returns)``. An episode that ended (solved or cut at the step limit) is not
    bootstrapped; the rollout's last step is, with ``last_values``.
    """
    steps = len(rewards)
    advantages = np.zeros_like(rewards, dtype=np.float64)
    running = np.zeros(rewards.shape[1], dtype=np.float64)
    for t in reversed(range(steps)):
        next_values = last_values if t == steps - 1 else values[t + 1]
        alive = 1.0 - dones[t]
        delta = rewards[t] + gamma * next_values * alive - values[t]
        running = delta + gamma * lam * alive * running
        advantages[t] = running
    return advantages, advantages + values


# ============================================================================================ rollouts
@dataclass
class Rollout:
    obs: np.ndarray  # (T, A, 8, F, F)
    vec: np.ndarray  # (T, A, 7)
    h: np.ndarray  # (T, A, H) recurrent inputs at each step
    c: np.ndarray
    messages: np.ndarray  # (T, A, M)
    starts: np.ndarray  # (T, A) the step begins an episode (recurrent state and messages zero)
    actions: np.ndarray  # (T, A)
    log_prob: np.ndarray
    value_ex: np.ndarray
    value_in: np.ndarray
    reward_ex: np.ndarray
    reward_in: np.ndarray
    dones: np.ndarray
    valid: np.ndarray  # (T, A, 5)
    blocking: np.ndarray  # (T, A)
    positions: np.ndarray  # (T, A, 2) world-local cells, for DAgger
    goals: np.ndarray
    instances: list  # [T][E] the instance each world was in at step t
    episodes: list


def collect(env: VectorScrimpEnv, agents: Agents, config: TrainConfig, seed: int, intrinsic: bool, steps: int, actions_fn=None,
            instances=None, clock: SessionClock = NO_LIMIT) -> Rollout:
    """Run ``steps`` steps of every world (from ``instances`` when given, else drawn from ``seed``).
    ``actions_fn(t)`` replaces the policy's actions (imitation); ``clock`` is checked before each step."""
    observation, info = env.reset(seed=seed, instances=instances)
    agents.reset(np.arange(env.num_agents))
    total = env.num_agents
    buffers: dict[str, list] = {key: [] for key in Rollout.__dataclass_fields__ if key not in ("instances", "episodes")}
    instances, episodes = [], []
    starts = np.ones(total, dtype=bool)
    for t in range(steps):
        clock.check()
        actions, log_prob, value_ex, value_in, (h, c, messages) = agents.act(env, observation, seed, t, intrinsic, actions_fn is None)
        if actions_fn is not None:
            actions = actions_fn(t, info)
        instances.append(list(env.instances))
        buffers["positions"].append(info["positions"])
        buffers["goals"].append(info["goals"])
        buffers["valid"].append(info["valid_actions"])
        for key, value in (("obs", observation["obs"]), ("vec", observation["vec"]), ("h", h.numpy()), ("c", c.numpy())):
            buffers[key].append(value)
        buffers["messages"].append(messages.numpy())
        buffers["starts"].append(starts.copy())
        observation, reward, terminated, truncated, info = env.step(actions)
        done = terminated | truncated
        episodes.extend(m for _, m in info["episodes"])
        for key, value in (
            ("actions", actions),
            ("log_prob", log_prob),
            ("value_ex", value_ex),
            ("value_in", value_in),
            ("reward_ex", reward),
            ("reward_in", info["reward_in"]),
            ("dones", done.astype(np.float64)),
            ("blocking", info["blocking"].astype(np.float32)),
        ):
            buffers[key].append(value)
        agents.reset(np.flatnonzero(done))
        starts = done
    arrays = {key: np.stack(value) for key, value in buffers.items()}
    return Rollout(**arrays, instances=instances, episodes=episodes)


# ============================================================================================ workers
def share_seed(seed: int, share: int, shares: int) -> int:
    """The seed of one share of an iteration's rollout (the iteration's own seed when there is one share)."""
    return seed if shares == 1 else int(keyed_hash(seed, 0x5A4E, share)[0] >> np.uint64(2))


def merge_rollouts(parts: list[Rollout]) -> Rollout:
    """The shares' rollouts as one, share after share along the agent axis (worlds keep their order)."""
    if len(parts) == 1:
        return parts[0]
    arrays = {key: np.concatenate([getattr(p, key) for p in parts], axis=1) for key in Rollout.__dataclass_fields__ if key not in ("instances", "episodes")}
    instances = [[i for p in parts for i in p.instances[t]] for t in range(len(parts[0].instances))]
    return Rollout(**arrays, instances=instances, episodes=[m for p in parts for m in p.episodes])


class RolloutWorker:
    """Collects shares of the PPO rollout with its own batched environment, and plans for the expert.

    In the trainer's process it shares the learner's network; as a Ray actor (``--ray``) it holds a CPU
    copy that each ``rollout`` call loads the iteration's weights into. A share is a pure function of
    the weights and ``(seed, share)``, so any worker, local or remote, collects the same share alike.
    """

    def __init__(self, config: TrainConfig, net: SCRIMPNet | None = None) -> None:
        torch.set_num_threads(config.threads)
        self.config = config
        self.net = net if net is not None else SCRIMPNet(config.network())
        self.env = VectorScrimpEnv(config.num_worlds // config.rollout_workers, config.env_config(intrinsic=False))
        self.agents = Agents(self.net, config, self.env.num_worlds)

    def rollout(self, share: int, seed: int, intrinsic: bool, weights: dict | None = None, clock: SessionClock = NO_LIMIT):
        """``(rollout, last value_ex, last value_in)`` of one share: the bootstrap values of its last step come along."""
        if weights is not None:
            self.net.load_state_dict(weights)
        config, env, agents = self.config, self.env, self.agents
        env.config = config.env_config(intrinsic)
        rollout = collect(env, agents, config, share_seed(seed, share, config.rollout_workers), intrinsic, config.rollout_steps, clock=clock)
        with torch.no_grad():
            observation = env._observe(np.arange(env.num_agents))
            outputs = self.net.step(
                torch.as_tensor(observation["obs"]), torch.as_tensor(observation["vec"]), agents.h, agents.c, agents.messages,
                agents.agent_index, config.num_agents, agents.comm_mask(env.positions),
            )
        return rollout, outputs[1].numpy(), outputs[2].numpy()

    def plan(self, job: tuple):
        """The expert's plan for ``job = (instance, starts, goals, seed)`` (an item of ``RayWorkers.plans``)."""
        return plan_here(self.config, [job])[0]


class LocalWorkers:
    """The rollout's shares one after the other in this process, with the learner's network."""

    replaced = 0  # actors replaced (never, here)

    def __init__(self, config: TrainConfig, net: SCRIMPNet) -> None:
        self.config, self.worker = config, RolloutWorker(config, net)

    def rollouts(self, seed: int, intrinsic: bool, clock: SessionClock = NO_LIMIT) -> list:
        return [self.worker.rollout(share, seed, intrinsic, clock=clock) for share in range(self.config.rollout_workers)]

    def plans(self, jobs: list[tuple], clock: SessionClock = NO_LIMIT) -> list:
        return plan_here(self.config, jobs, clock)

    def close(self) -> None:
        pass


def plan_here(config: TrainConfig, jobs: list[tuple], clock: SessionClock = NO_LIMIT) -> list:
    """The expert's plans for ``jobs`` (``(instance, starts, goals, seed)`` each), one after another in this process."""
    results = []
    for instance, starts, goals, seed in jobs:
        clock.check()
        results.append(expert_plan(instance, starts, goals, config, seed))
    return results


def _count_solvers(solvers: Counter, result) -> None:
    solvers[result.solver] += 1
    solvers["unsolved"] += int(not result.solved)


# ============================================================================================ learning
def replay(net: SCRIMPNet, rollout: Rollout, config: TrainConfig, t0: np.ndarray, worlds: np.ndarray):
    """Re-run the network over ``sequence_length`` steps from ``t0[b]`` in world ``worlds[b]``, messages in-graph.

    Yields, for each step ``l`` of the sequences, ``(times, rows, outputs...)``: the rollout time and
    agent row of each output row. The recurrent state and the messages of the first step come from the
    rollout; after that they are the network's own, so the loss at t+1 reaches the message of t.
    """
    n, length = config.num_agents, config.sequence_length
    device = next(net.parameters()).device  # the learner's (the rollout's arrays are on the CPU)

    def tensor(array, dtype=None):
        return torch.as_tensor(array, dtype=dtype, device=device)

    rows = (worlds[:, None] * n + np.arange(n)).ravel()  # (B*N,)
    base = np.repeat(t0, n)  # (B*N,)
    h = tensor(rollout.h[base, rows])
    c = tensor(rollout.c[base, rows])
    messages = tensor(rollout.messages[base, rows])  # from the rollout: no gradient into t0 - 1
    index = torch.arange(n, device=device).repeat(len(worlds))
    for step in range(length):
        times = base + step
        if step:
            fresh = tensor(rollout.starts[times, rows])[:, None]
            h, c, messages = h.masked_fill(fresh, 0.0), c.masked_fill(fresh, 0.0), messages.masked_fill(fresh, 0.0)
        mask = None
        if config.comm_radius > 0:
            cells = tensor(rollout.positions[times, rows], torch.float32).reshape(-1, n, 2)
            mask = (torch.cdist(cells, cells) <= config.comm_radius).reshape(-1, n)
        logits, value_ex, value_in, blocking, messages, h, c, _, _ = net.step(
            tensor(rollout.obs[times, rows]), tensor(rollout.vec[times, rows]), h, c, messages, index, n, mask
        )
        yield times, rows, logits, value_ex, value_in, blocking


def ppo_losses(config: TrainConfig, outputs, rollout: Rollout, adv, ret_ex, ret_in):
    t, rows, logits, value_ex, value_in, blocking = outputs

    def tensor(array, dtype=torch.float32):  # on the learner's device
        return torch.as_tensor(array, dtype=dtype, device=logits.device)

    actions = tensor(rollout.actions[t, rows], torch.int64)
    log_probs = torch.log_softmax(logits, dim=-1)
    new_log_prob = log_probs.gather(1, actions[:, None]).squeeze(1)
    ratio = torch.exp(new_log_prob - tensor(rollout.log_prob[t, rows]))
    advantage = tensor(adv[t, rows])
    policy = -torch.min(ratio * advantage, torch.clamp(ratio, 1 - config.clip, 1 + config.clip) * advantage).mean()

    def clipped_value_loss(value, old, target):
        old = tensor(old)
        target = tensor(target)
        clipped = old + torch.clamp(value - old, -config.clip, config.clip)
        return torch.max((value - target) ** 2, (clipped - target) ** 2).mean()

    value_ex_loss = clipped_value_loss(value_ex, rollout.value_ex[t, rows], ret_ex[t, rows])
    value_in_loss = clipped_value_loss(value_in, rollout.value_in[t, rows], ret_in[t, rows])
    entropy = -(log_probs.exp() * log_probs).sum(dim=1).mean()
    valid = F.binary_cross_entropy_with_logits(logits, tensor(rollout.valid[t, rows]))
    blocking_loss = F.binary_cross_entropy(blocking.clamp(1e-6, 1 - 1e-6), tensor(rollout.blocking[t, rows]))
    total = (
        policy
        + config.value_coef * (value_ex_loss + value_in_loss)
        - config.entropy_coef * entropy
        + config.valid_coef * valid
        + config.blocking_coef * blocking_loss
    )
    return total, {"policy": policy, "value_ex": value_ex_loss, "value_in": value_in_loss, "entropy": entropy, "valid": valid, "blocking": blocking_loss}


def sequence_batches(config: TrainConfig, num_worlds: int, steps: int, rng: np.random.Generator):
    """Minibatches of (chunk start, worlds) covering every chunk of every world once, shuffled."""
    starts = np.arange(0, steps, config.sequence_length)
    pairs = np.array([(t0, e) for t0 in starts for e in range(num_worlds)])
    rng.shuffle(pairs)
    per_batch = max(1, config.minibatch_size // (config.num_agents * config.sequence_length))
    for first in range(0, len(pairs), per_batch):
        batch = pairs[first : first + per_batch]
        yield batch[:, 0], batch[:, 1]


def optimize(net, optimizer, config, loss) -> float:
    optimizer.zero_grad()
    loss.backward()
    norm = torch.nn.utils.clip_grad_norm_(net.parameters(), config.grad_clip)
    optimizer.step()
    return float(norm)


def ppo_update(net, optimizer, config: TrainConfig, rollout: Rollout, last_ex, last_in, intrinsic: bool, rng, clock: SessionClock = NO_LIMIT) -> dict:
    adv_ex, ret_ex = gae(rollout.reward_ex, rollout.value_ex, rollout.dones, last_ex, config.gamma, config.gae_lambda)
    adv_in, ret_in = gae(rollout.reward_in, rollout.value_in, rollout.dones, last_in, config.gamma, config.gae_lambda)
    adv = adv_ex + (config.intrinsic_weight * adv_in if intrinsic else 0.0)
    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    steps, total = rollout.actions.shape
    num_worlds = total // config.num_agents
    sums: dict[str, float] = {}
    count = 0
    for _ in range(config.epochs):
        for t0, worlds in sequence_batches(config, num_worlds, steps, rng):
            clock.check()
            losses = []
            for outputs in replay(net, rollout, config, t0, worlds):
                loss, parts = ppo_losses(config, outputs, rollout, adv, ret_ex, ret_in)
                losses.append(loss)
                for key, value in parts.items():
                    sums[key] = sums.get(key, 0.0) + float(value.detach())
                count += 1
            sums["grad_norm"] = sums.get("grad_norm", 0.0) + optimize(net, optimizer, config, torch.stack(losses).mean()) * len(losses)
    return {key: value / max(1, count) for key, value in sums.items()}


def imitation_loss(net, config: TrainConfig, rollout: Rollout, labels: np.ndarray, t0: int, worlds: np.ndarray):
    """Cross-entropy of the network's policy on expert ``labels (T, A)`` (-1 = no label) over one chunk."""
    losses = []
    for t, rows, logits, *_ in replay(net, rollout, config, t0, worlds):
        target = torch.as_tensor(labels[t, rows], device=logits.device)
        keep = target >= 0
        if keep.any():
            losses.append(F.cross_entropy(logits[keep], target[keep], reduction="sum") / max(1, int(keep.sum())))
    return torch.stack(losses).mean() if losses else None


def expert_plan(instance, starts, goals, config: TrainConfig, seed: int, solvers: Counter | None = None):
    """The expert's plan from a state; ``solvers`` counts what produced each plan ("ecbs", "cbs",
    "lacam", "pibt") and how many plans ended unsolved ("unsolved")."""
    expert = ExpertConfig(time_limit=config.expert_time_limit, max_steps=config.max_episode_steps, seed=seed, suboptimality=config.expert_suboptimality)
    result = plan(instance.grid, starts, goals, expert)
    if solvers is not None:
        _count_solvers(solvers, result)
    return result


def expert_actions_for(instance, starts, goals, config: TrainConfig, seed: int, solvers: Counter | None = None) -> np.ndarray:
    """The expert's joint actions from a state, ``(T, N)`` (see ``expert_plan``)."""
    return expert_plan(instance, starts, goals, config, seed, solvers).actions


def imitation_iteration(env, agents, net, optimizer, config: TrainConfig, seed: int, intrinsic: bool, rng, clock: SessionClock = NO_LIMIT,
                        workers=None) -> dict:
    """Behaviour cloning on expert demonstrations of fresh instances (the states the expert visits);
    ``workers`` (``LocalWorkers`` or, with ``--ray``, Ray actors; this process when None) make the expert's plans."""
    num_worlds, n = env.num_worlds, config.num_agents
    solvers: Counter = Counter()
    store = DemonstrationStore(config.demo_store) if config.demo_store else None
    replayed = None
    if store is not None and float(rng.random()) < config.demo_replay:
        replayed = store.sample(num_worlds, n, rng, env.config.tile_shape())
    if replayed is not None:  # clone stored demonstrations: no expert call
        instances, plans = [d.instance for d in replayed], [d.actions for d in replayed]
    else:
        env.reset(seed=seed)  # draws the fresh instances (collect starts them again from the same seed)
        instances = list(env.instances)
        jobs = [(i, i.starts, i.goals, seed) for i in instances]
        plans = []
        for instance, result in zip(instances, workers.plans(jobs, clock) if workers else plan_here(config, jobs, clock)):
            _count_solvers(solvers, result)
            plans.append(result.actions)
            if store is not None:
                store.add(instance, result.actions, result.solver, result.solved)
    length = max(1, max(len(p) for p in plans))
    steps = int(math.ceil(length / config.sequence_length) * config.sequence_length)
    demo = np.full((steps, num_worlds * n), -1, dtype=np.int64)
    for e, actions in enumerate(plans):
        demo[: len(actions), e * n : (e + 1) * n] = actions

    def actions_fn(t: int, info) -> np.ndarray:
        return np.where(demo[t] >= 0, demo[t], STAY)

    rollout = collect(env, agents, config, seed, intrinsic, steps, actions_fn, instances=instances, clock=clock)
    # a world's demonstration ends where its plan ends (later steps belong to an autoreset episode)
    labels = demo.copy()
    total, count = 0.0, 0
    for _ in range(config.epochs):
        for t0, worlds in sequence_batches(config, num_worlds, steps, rng):
            clock.check()
            loss = imitation_loss(net, config, rollout, labels, t0, worlds)
            if loss is None:
                continue
            optimize(net, optimizer, config, config.imitation_coef * loss)
            total += float(loss.detach())
            count += 1
    record = {"imitation": total / max(1, count), "demonstration_steps": int((labels >= 0).sum() // n),
              "expert_solvers": dict(sorted(solvers.items())), "replayed": 0 if replayed is None else len(replayed)}
    if store is not None:
        record["demo_store_skipped"] = store.skipped
    return record


def dagger_update(net, optimizer, config: TrainConfig, rollout: Rollout, seed: int, rng, clock: SessionClock = NO_LIMIT, workers=None) -> dict:
    """Relabel a few visited states with the expert planning from them (by ``workers``), and clone those labels."""
    steps, total = rollout.actions.shape
    n = config.num_agents
    num_worlds = total // n
    labels = np.full((steps, total), -1, dtype=np.int64)
    chunks = np.arange(0, steps, config.sequence_length)
    picked = []
    solvers: Counter = Counter()
    states = []  # (t, world) of each relabelled state
    for _ in range(config.dagger_states):
        t = int(rng.integers(0, steps))
        states.append((t, int(rng.integers(0, num_worlds))))
    jobs = [(rollout.instances[t][e], rollout.positions[t, e * n : (e + 1) * n], rollout.goals[t, e * n : (e + 1) * n], seed + k)
            for k, (t, e) in enumerate(states)]
    for (t, e), result in zip(states, workers.plans(jobs, clock) if workers else plan_here(config, jobs, clock)):
        _count_solvers(solvers, result)
        if len(result.actions):
            labels[t, e * n : (e + 1) * n] = result.actions[0]
            picked.append((int(chunks[chunks <= t].max()), e))
    if not picked:
        return {}
    starts, worlds = np.array(picked).T
    loss = imitation_loss(net, config, rollout, labels, starts, worlds)
    if loss is None:
        return {}
    optimize(net, optimizer, config, config.imitation_coef * loss)
    return {"dagger": float(loss.detach()), "dagger_solvers": dict(sorted(solvers.items()))}


# ============================================================================================ evaluation
EVAL_DENSITIES = (0.0, 0.15, 0.3)


@torch.no_grad()
def evaluate(net: SCRIMPNet, config: TrainConfig, episodes: int, seed: int = 12345, clock: SessionClock = NO_LIMIT) -> dict:
    """Success rate and episode length on 8 agents / 10x10 at 0, 15, 30% (fixed seeded instances)."""
    instances = [random_instance(seed + 1000 * k + i, 8, 10, density) for k, density in enumerate(EVAL_DENSITIES) for i in range(episodes)]
    eval_config = dataclasses.replace(config, num_agents=8, tie_break="value" if config.tie_break == "stop" else config.tie_break)
    env = VectorScrimpEnv(len(instances), eval_config.env_config(intrinsic=False))
    agents = Agents(net, eval_config, len(instances))
    observation, _ = env.reset(seed=seed, instances=instances)
    first: dict[int, object] = {}
    for t in range(config.max_episode_steps):
        clock.check()
        actions, *_ = agents.act(env, observation, seed, t, False)
        observation, _, terminated, truncated, info = env.step(actions)
        for world, metrics in info["episodes"]:
            first.setdefault(world, metrics)
        agents.reset(np.flatnonzero(terminated | truncated))
        if len(first) == len(instances):
            break
    result = {}
    for k, density in enumerate(EVAL_DENSITIES):
        case = [first[w] for w in range(k * episodes, (k + 1) * episodes) if w in first]
        solved = [m for m in case if m.solved]
        result[f"eval_sr_{int(density * 100)}"] = 100.0 * len(solved) / episodes
        result[f"eval_el_{int(density * 100)}"] = float(np.mean([m.episode_length for m in solved])) if solved else None
        result[f"eval_isr_{int(density * 100)}"] = float(np.mean([m.individual_success_rate for m in case])) if case else None
    result["eval_sr"] = float(np.mean([result[f"eval_sr_{int(d * 100)}"] for d in EVAL_DENSITIES]))
    result["eval_isr"] = float(np.mean([m.individual_success_rate for m in first.values()])) if first else None
    return result


# ============================================================================================ checkpoints
def save_checkpoint(path: Path, net, optimizer, config: TrainConfig, state: dict) -> None:
    """Weights, optimizer, configs and counters, written atomically."""
    payload = {
        "format": 1,
        "train_config": dataclasses.asdict(config),
        "network_config": net.config.as_dict(),
        "model": net.state_dict(),
        "optimizer": optimizer.state_dict(),
        "state": state,
    }
    _save_atomically(payload, path)


def _save_atomically(payload: dict, path: Path) -> None:
    """torch.save to a temporary file in the same folder, then an atomic rename: never a half file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        torch.save(payload, tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def save_weights(checkpoint: str | Path, out: str | Path) -> Path:
    """A small file to fine-tune from: the weights, configs and counters of a checkpoint, no optimizer."""
    payload = torch.load(Path(checkpoint), map_location="cpu", weights_only=False)
    if not isinstance(payload, dict) or payload.get("format") != 1:
        raise ScrimpError(f"{checkpoint}: not a SCRIMP training checkpoint")
    light = {key: payload[key] for key in ("format", "train_config", "network_config", "model", "state")}
    light["optimizer"] = None
    out = Path(out)
    _save_atomically(light, out)
    return out


def load_checkpoint(path: Path, net, optimizer) -> dict:
    try:
        payload = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as error:  # torch raises many kinds on a damaged file
        raise ScrimpError(f"{path}: not a readable checkpoint ({type(error).__name__}: {error})") from None
    if not isinstance(payload, dict) or payload.get("format") != 1:
        raise ScrimpError(f"{path}: not a SCRIMP training checkpoint (format {payload.get('format') if isinstance(payload, dict) else None})")
    if payload["network_config"] != net.config.as_dict():
        raise ScrimpError(f"{path}: checkpoint of another network config {payload['network_config']} (this run: {net.config.as_dict()})")
    net.load_state_dict(payload["model"])
    if optimizer is not None:
        if payload.get("optimizer") is None:
            raise ScrimpError(f"{path}: a weights file without optimizer state cannot be resumed; use init_weights")
        optimizer.load_state_dict(payload["optimizer"])
    return payload["state"]


def set_learning_rate(optimizer, learning_rate: float) -> None:
    """The configured step size, also on a resumed run (the optimizer's saved state carries the old one)."""
    for group in optimizer.param_groups:
        group["lr"] = learning_rate


def learning_rate_at(config: TrainConfig, iteration: int) -> float:
    """The step size of ``iteration``: ``learning_rate``, ramped up linearly over the first ``lr_warmup`` iterations."""
    if config.lr_warmup and iteration < config.lr_warmup:
        return config.learning_rate * (iteration + 1) / config.lr_warmup
    return config.learning_rate


# ============================================================================================ the loop
def learner_device(name: str) -> torch.device:
    """The learner's device for ``TrainConfig.device`` ("auto": the GPU when torch sees one)."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(name)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ScrimpError(f"TrainConfig.device {name!r}: torch sees no CUDA GPU (device=auto picks the CPU then)")
    return device


def needs_policy_copy(device: torch.device) -> bool:
    """Whether the rollouts need a CPU copy of the learner's network (they do when it lives elsewhere)."""
    return device.type != "cpu"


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

    Returns ``state`` (the counters saved), ``last`` (the last iteration's record), ``net``,
    ``stopped`` ("total_steps", "iterations" or "max_minutes"), ``cut`` (where the time limit fell:
    "iteration N", "the first evaluation", "between iterations"; None otherwise), ``iterations_done`` (this session),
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
    optimizer = torch.optim.Adam(net.parameters(), lr=config.learning_rate)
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
    writer = _tensorboard(run_dir)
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
    bar = _progress(config, state["world_steps"], max_iterations, progress)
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
            if clock.limited:  # what a cut-short iteration goes back to
                start_of_iteration = copy.deepcopy((net.state_dict(), optimizer.state_dict()))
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
            start_of_iteration = None  # the iteration is complete: nothing below is undone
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
    except TimeLimitReached:
        stopped = "max_minutes"
        if start_of_iteration is not None:
            net.load_state_dict(start_of_iteration[0])
            optimizer.load_state_dict(start_of_iteration[1])
    finally:
        workers.close()
    save_checkpoint(checkpoint, net, optimizer, config, state)
    bar.close()
    return {"state": state, "last": last, "net": net, "stopped": stopped, "cut": phase if stopped == "max_minutes" else None,
            "iterations_done": iterations_done, "session_seconds": clock.elapsed(), "checkpoint": checkpoint, "last_eval": _last_evaluation(log_path)}


def _last_evaluation(log_path: Path) -> dict | None:
    if not log_path.exists():
        return None
    records = [json.loads(line) for line in log_path.read_text().splitlines() if line.strip()]
    return next((r for r in reversed(records) if r.get("eval_sr") is not None), None)


def _tensorboard(run_dir: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except Exception:  # tensorboard is optional
        return None
    return SummaryWriter(str(run_dir / "tensorboard"))


class Progress:
    """The progress bar, counted in ``unit`` ("s" of the session, "iteration" or "step") up to ``total``."""

    def __init__(self, unit: str, total: int, done: int, enabled: bool) -> None:
        self.unit, self.total = unit, total
        self.bar = None
        try:
            from tqdm import tqdm
        except ImportError:  # pragma: no cover
            return
        if enabled:
            bar_format = None
            if unit == "s":  # the time of the session, not a rate: "0:31 of 2:00, 1:29 left"
                bar_format = f"max_minutes={total / 60:g}: " + "{percentage:3.0f}%|{bar}| {desc}{postfix}"
            self.bar = tqdm(total=total, initial=done, unit=unit, bar_format=bar_format, desc=self._time_left(0), dynamic_ncols=True)

    def _time_left(self, seconds: int) -> str | None:
        if self.unit != "s":
            return None
        return f"{_minutes(seconds)} of {_minutes(self.total)}, {_minutes(self.total - seconds)} left"

    def tick(self, elapsed: float) -> None:
        """The session's time, at every clock check: moves a bar in seconds."""
        if self.bar is not None and self.unit == "s" and int(elapsed) > self.bar.n:
            seconds = min(int(elapsed), self.total)
            self.bar.set_description_str(self._time_left(seconds), refresh=False)
            self.bar.update(seconds - self.bar.n)

    def advance(self, world_steps: int, elapsed: float) -> None:
        """An iteration is done."""
        if self.bar is not None and self.unit != "s":
            self.bar.update(world_steps if self.unit == "step" else 1)
        self.tick(elapsed)

    def set_postfix(self, values: dict) -> None:
        if self.bar is not None:
            self.bar.set_postfix(values)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _minutes(seconds: int) -> str:
    return f"{seconds // 60}:{seconds % 60:02d}"


def _progress(config: TrainConfig, world_steps: int, max_iterations: int | None, enabled: bool) -> Progress:
    """A bar sized to the limit in force: the session's seconds when ``max_minutes`` is set, else
    ``max_iterations`` when given, else the world steps to ``total_steps``. (A run may still end
    sooner on another limit; the final summary says which ended it.)"""
    if config.max_minutes:
        return Progress("s", max(1, round(60 * config.max_minutes)), 0, enabled)
    if max_iterations is not None:
        return Progress("iteration", max_iterations, 0, enabled)
    return Progress("step", config.total_steps, world_steps, enabled)


# ============================================================================================ plot
def plot(run_dir: str | Path, out: str | Path | None = None) -> Path:
    """Draw the training curves of a run (losses, success, speed) to a PNG; returns its path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run_dir = Path(run_dir)
    log = run_dir / "log.jsonl"
    if not log.exists():
        raise ScrimpError(f"{run_dir}: no log.jsonl (is it a scrimp-train run folder?)")
    records = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
    panels = [
        ("imitation loss (behaviour cloning)", ["imitation", "dagger"]),
        ("PPO losses", ["policy", "value_ex", "valid", "blocking"]),
        ("evaluation success, 8 agents / 10x10 (%)", ["eval_sr_0", "eval_sr_15", "eval_sr_30"]),
        ("evaluation: fraction of agents on goal at the end", ["eval_isr_0", "eval_isr_15", "eval_isr_30"]),
        ("rollout: mean extrinsic reward and policy entropy", ["reward_ex", "entropy"]),
        ("rollout: episodes solved per PPO iteration", ["episodes_solved"]),
        ("speed (world steps / s)", ["world_steps_per_second"]),
    ]
    figure, axes = plt.subplots(len(panels), 1, figsize=(9, 3 * len(panels)), sharex=True)
    for axis, (title, keys) in zip(axes, panels):
        for key in keys:
            points = [(r["world_steps"], r[key]) for r in records if r.get(key) is not None]
            if points:
                xs, ys = zip(*points)
                axis.plot(xs, ys, marker="." if len(points) < 50 else None, label=key)
        axis.set_title(title)
        axis.grid(alpha=0.3)
        if not axis.lines:
            axis.text(0.5, 0.5, "not logged in this run", ha="center", va="center", transform=axis.transAxes, color="gray")
        if axis.get_legend_handles_labels()[0]:
            axis.legend(loc="best", fontsize=8)
    axes[-1].set_xlabel("world steps")
    figure.tight_layout()
    out = Path(out) if out else run_dir / "curves.png"
    figure.savefig(out, dpi=110)
    plt.close(figure)
    return out


# ============================================================================================ CLI
def summary(result: dict, config: TrainConfig, resume_command: str) -> str:
    """What a finished session did, why it stopped, where its files are and how to go on."""
    state, evaluation = result["state"], result["last_eval"]
    if result["stopped"] == "max_minutes":
        redo = "nothing to redo" if result["cut"] == "between iterations" else "redone on resume"
        reason = f"max_minutes={config.max_minutes:g} reached ({result['cut']}; {redo})"
    elif result["stopped"] == "iterations":
        reason = f"--iterations {result['iterations_done']} done"
    else:
        reason = f"total_steps={config.total_steps:,} reached"
    if evaluation is None:
        evaluated = "none yet" if config.eval_every else "none (eval_every=0)"
    else:
        when = "the untrained network" if evaluation["iteration"] < 0 else f"after iteration {evaluation['iteration']}, {evaluation['world_steps']:,} world steps"
        cases = "/".join(f"{evaluation[f'eval_sr_{int(100 * d)}']:.0f}" for d in EVAL_DENSITIES)
        densities = "/".join(f"{int(100 * d)}" for d in EVAL_DENSITIES)
        on_goal = "" if evaluation.get("eval_isr") is None else f", agents on goal {evaluation['eval_isr']:.2f}"
        evaluated = f"success {evaluation['eval_sr']:.1f}% ({cases}% at {densities}% obstacles){on_goal}; {when}"
    run_dir, checkpoint = Path(config.run_dir), result["checkpoint"]
    go_on = resume_command if result["stopped"] != "total_steps" else f"{resume_command} --set total_steps=N (N > {state['world_steps']:,})"
    return "\n".join([
        f"scrimp-train stopped: {reason}",
        f"  world steps      {state['world_steps']:,}",
        f"  iterations       {state['iteration']} ({result['iterations_done']} this session)",
        f"  wall time        {result['session_seconds']:.1f} s this session (the run's iterations so far: {state['wall_seconds']:.1f} s)",
        f"  last evaluation  {evaluated}",
        f"  checkpoint       {checkpoint} (weights only: scrimp-train weights {checkpoint} OUT.pt)",
        f"  run folder       {run_dir} (log.jsonl, config.json; curves: scrimp-train plot {run_dir})",
        f"  resume           {go_on}",
    ])


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="scrimp-train", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", help="TOML file with TrainConfig keys")
    parser.add_argument("--preset", choices=sorted(PRESETS), help="network preset (default compact)")
    parser.add_argument("--run-dir", help="run folder (checkpoints, log.jsonl, curves.png)")
    parser.add_argument("--seed", type=int, help="seed of the whole run")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key (repeatable)")
    parser.add_argument("--resume", action="store_true", help="continue from RUN_DIR/checkpoint.pt")
    parser.add_argument("--iterations", type=int, help="stop after this many iterations (total_steps still bounds)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--json", action="store_true", help="print the final state as JSON")
    parser.add_argument("--list-keys", action="store_true", help="print every config key with its default and help")
    parser.add_argument("--ray", nargs="?", const="local", metavar="ADDRESS", help=(
        "collect the rollout's rollout_workers shares (and the expert's plans) on Ray actors, one per share, of `threads` CPUs "
        "each; the learner stays in this process. Without ADDRESS a local Ray instance; else auto, HOST:PORT or ray://HOST:PORT "
        "(every node needs the project installed: scripts/setup.sh all,ray). Same result as without --ray for the same split"))
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["weights"]:
        weights_parser = argparse.ArgumentParser(prog="scrimp-train weights", description="write a checkpoint's weights (no optimizer) to a small file")
        weights_parser.add_argument("checkpoint")
        weights_parser.add_argument("out")
        args = weights_parser.parse_args(argv[1:])
        try:
            print(save_weights(args.checkpoint, args.out))
        except (ScrimpError, OSError) as error:
            print(f"scrimp-train: error: {error}", file=sys.stderr)
            return 2
        return 0
    if argv[:1] == ["plot"]:
        plot_parser = argparse.ArgumentParser(prog="scrimp-train plot", description="draw a run's training curves to RUN_DIR/curves.png")
        plot_parser.add_argument("run_dir")
        plot_parser.add_argument("--out", help="PNG path (default RUN_DIR/curves.png)")
        args = plot_parser.parse_args(argv[1:])
        try:
            print(plot(args.run_dir, args.out))
        except ScrimpError as error:
            print(f"scrimp-train: error: {error}", file=sys.stderr)
            return 2
        return 0
    args = build_parser().parse_args(argv)
    if args.list_keys:
        for item in dataclasses.fields(TrainConfig):
            print(f"{item.name} = {item.default!r}  # {item.metadata.get('help', '')}")
        return 0
    try:
        extra = {k: v for k, v in (("run_dir", args.run_dir), ("seed", args.seed)) if v is not None}
        config = make_config(args.preset, args.config, args.set, **extra)
        result = train(config, resume=args.resume, progress=not args.no_progress, max_iterations=args.iterations, ray_address=args.ray)
    except ScrimpError as error:
        print(f"scrimp-train: error: {error}", file=sys.stderr)
        return 2
    resume_command = shlex.join(["scrimp-train", *(a for a in argv if a != "--resume"), "--resume"])
    print(summary(result, config, resume_command), file=sys.stderr if args.json else sys.stdout)  # stdout stays one JSON document
    if args.json:
        print(json.dumps({"state": result["state"], "last": result["last"], "stopped": result["stopped"]}, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
