"""The trainer's settings: ``TrainConfig`` (every key with its help, checked on creation) and
``make_config``, which layers the defaults, a preset's training defaults, a TOML file and ``key=value``
overrides (``scrimp-train --set``)."""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import torch

from scrimp_runtime.env.environment import EnvConfig
from scrimp_runtime.errors import ScrimpError
from scrimp_runtime.planning.planner import SETTLE_MODES

from .demonstrations import parse_mix
from .network import PRESETS, NetworkConfig, network_config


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
    trainable: str = field(default="all", metadata={"help": (
        "all, or value: only the two value heads learn, from PPO's value losses on the rollouts (the policy, the encoder, the "
        "communication and the shared head layer frozen); needs imitation_ratio=0 and dagger_states=0")})
    # imitation
    imitation_ratio: float = field(default=0.1, metadata={"help": "probability that an iteration is behaviour cloning"})
    imitation_coef: float = field(default=1.0, metadata={"help": "weight of the cross-entropy on expert actions"})
    dagger_states: int = field(default=4, metadata={"help": "visited states relabelled by the expert per PPO iteration"})
    demo_store: str = field(default="", metadata={"help": "folder keeping every expert demonstration across iterations and runs ('' = none; outside the repository)"})
    demo_replay: float = field(default=0.0, metadata={"help": "share of imitation iterations that clone stored demonstrations instead of solving new instances"})
    demo_relabelled: float = field(default=-1.0, metadata={"help": (
        "share of replayed demonstrations drawn from relabelled windows (scrimp-train relabel), the rest fresh; < 0 = as stored")})
    demo_families: str = field(default="", metadata={"help": (
        "relative weights of the map families among replayed demonstrations, e.g. maze=2,warehouse=1,random=1 ('' = as stored)")})
    expert_time_limit: float = field(default=2.0, metadata={"help": "seconds per expert plan before its fallback"})
    expert_lacam_time_limit: float = field(default=5.0, metadata={"help": (
        "seconds of LaCAM per expert plan when CBS/ECBS and then PIBT leave the instance unsolved (0 = off)")})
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
        if not self.demo_relabelled <= 1.0:
            raise ScrimpError(f"TrainConfig.demo_relabelled must be <= 1 (< 0: as stored), got {self.demo_relabelled!r}")
        parse_mix(self.demo_families)
        if not 0.0 <= self.expert_lacam_time_limit < math.inf:
            raise ScrimpError(f"TrainConfig.expert_lacam_time_limit must be >= 0 seconds (0 = off), got {self.expert_lacam_time_limit!r}")
        if self.trainable not in ("all", "value"):
            raise ScrimpError(f"TrainConfig.trainable must be all or value, got {self.trainable!r}")
        if self.trainable == "value" and (self.imitation_ratio or self.dagger_states):
            raise ScrimpError("TrainConfig.trainable=value trains the value heads from PPO rollouts only: set imitation_ratio=0 and dagger_states=0")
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


def make_config(preset: str | None = None, toml_path: str | None = None, overrides: list[str] | None = None, resume: bool = False,
                **kwargs) -> TrainConfig:
    """Defaults, then the preset's training defaults, then a TOML file, then ``kwargs`` (the command line's
    ``--run-dir``, ``--seed``), then ``key=value`` overrides.

    ``resume``: a run goes on with the settings it was started with: the run folder's ``config.json``
    (written by every session) takes the place of the defaults and the preset's, and only what is given
    here (``preset``, the TOML file, ``kwargs``, the overrides) changes them."""
    values: dict = {}
    if toml_path:
        try:
            values.update(tomllib.loads(Path(toml_path).read_text()))
        except (OSError, tomllib.TOMLDecodeError) as error:
            raise ScrimpError(f"{toml_path}: cannot read the config: {error}") from error
    values.update(kwargs)
    known = {f.name: f for f in dataclasses.fields(TrainConfig)}
    given = {}
    for item in overrides or []:
        key, sep, raw = item.partition("=")
        if not sep:
            raise ScrimpError(f"override {item!r} must look like key=value")
        if key not in known:
            raise ScrimpError(f"unknown config key {key!r}; known: {', '.join(known)}")
        given[key] = _parse_value(raw, type(getattr(TrainConfig(), key)), key)
    if resume:
        saved = saved_settings(Path(given.get("run_dir", values.get("run_dir", TrainConfig.run_dir))))
        merged = saved | values | ({"preset": preset} if preset else {}) | given
    else:
        chosen = preset or values.get("preset") or TrainConfig.preset
        merged = (COMPACT_DEFAULTS if chosen == "compact" else {}) | values | {"preset": chosen} | given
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


def saved_settings(run_dir: Path) -> dict:
    """The settings a run was started with: its folder's ``config.json`` (``train`` writes it at every session's start)."""
    path = Path(run_dir) / "config.json"
    if not path.is_file():
        raise ScrimpError(f"--resume: no {path}: the settings the run was started with (every session writes them beside checkpoint.pt)")
    try:
        saved = json.loads(path.read_text())
    except (OSError, ValueError) as error:
        raise ScrimpError(f"{path}: cannot read the run's settings: {error}") from None
    if not isinstance(saved, dict):
        raise ScrimpError(f"{path}: the run's settings must be a JSON object of TrainConfig keys")
    return saved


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
