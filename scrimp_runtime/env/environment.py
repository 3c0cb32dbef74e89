"""The training environment: Gymnasium/PettingZoo-style, every agent of every world in one batch.

``ScrimpEnv.reset(seed=...) -> (observation, info)`` and ``step(actions) -> (observation, rewards,
terminations, truncations, infos)``, where ``observation = {"obs": (N, 8, F, F), "vec": (N, 7)}`` and
the rest are ``(N,)`` arrays: PettingZoo's parallel API with the agents as the leading axis.

``VectorScrimpEnv`` steps ``E`` worlds of ``N`` agents together and resets each one as soon as its
episode ends. It lays the worlds out as tiles of one large map (the *canvas*), separated by walls at
least as thick as the view reaches, so that one call of each rule (observations, joint moves, rewards,
the episodic buffer) serves all worlds at once: no agent can see, reach or block across a wall, and
outside-the-map reads as obstacle exactly as it does at a tile's edge. ``ScrimpEnv`` is the one-world
case, whose canvas is the instance's map itself.

Joint moves with conflicts are made conflict-free by the "stop" rule (conflicting agents stay and get
the collision reward); a trainer that resolves conflicts itself (value-based tie-breaking) hands in
conflict-free actions and the rule never fires.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..world.distance import DistanceCache
from ..world.episodic_buffer import EpisodicBuffer, EpisodicBufferConfig
from ..world.families import FAMILIES, TRAINING_SEED_BIT, family_map
from ..errors import ScrimpError
from ..world.grid import GridMap, load_map
from ..world.keyed_random import Stream, keyed_hash, keyed_uniform, keyed_uniforms
from ..world.metrics import EpisodeMetrics, EpisodeRecorder
from ..world.observation import build_observations, validate_fov
from ..world.rewards import RewardConfig, blocking_counts, extrinsic_rewards
from ..world.rules import resolve_by_stopping, valid_action_mask, validate_actions
from ..world.hypothesis import DecisionState
from ..world.scenario import PAPER_NUM_AGENTS, PAPER_WORLD_SIDES, Instance, random_instance, random_instance_on


@dataclass(frozen=True)
class EnvConfig:
    """The world distribution and the per-step computations of the training environment.

    ``size`` and ``density`` left at ``None`` draw them per episode from the paper's distribution;
    ``map`` (a built-in name or a ``.map`` path) fixes the map and draws only starts and goals. With
    ``map_probability < 1`` an episode is on ``map`` with that probability and on a random world
    (``size``, ``density``) otherwise: a deployment map mixed into the paper's distribution.
    ``families`` (names of ``world.families.FAMILIES``) mixes generated maps in: an episode not on
    ``map`` is, with ``family_probability``, on a new map of one of them (side drawn from
    ``family_sides``), generated from a seed with ``TRAINING_SEED_BIT`` set, so never one of an
    evaluation set.
    """

    num_agents: int = PAPER_NUM_AGENTS
    size: int | None = None
    density: float | None = None
    map: str | None = None
    map_probability: float = 1.0
    families: tuple[str, ...] = ()
    family_probability: float = 0.0
    family_sides: tuple[int, int] = (24, 32)
    fov: int = 3
    max_steps: int = 256
    intrinsic_rewards: bool = True  # the episodic buffer's bonus enters the observation and infos
    blocking: bool = True  # compute the blocking term (A*) of the reward and its labels
    rewards: RewardConfig = field(default_factory=RewardConfig)
    buffer: EpisodicBufferConfig = field(default_factory=EpisodicBufferConfig)

    def __post_init__(self) -> None:
        validate_fov(self.fov)
        if not isinstance(self.num_agents, int) or self.num_agents < 1:
            raise ScrimpError(f"EnvConfig.num_agents must be an integer >= 1, got {self.num_agents!r}")
        if not isinstance(self.max_steps, int) or self.max_steps < 1:
            raise ScrimpError(f"EnvConfig.max_steps must be an integer >= 1, got {self.max_steps!r}")
        if self.size is not None and (not isinstance(self.size, int) or self.size < 2):
            raise ScrimpError(f"EnvConfig.size must be None or an integer >= 2, got {self.size!r}")
        if self.density is not None and not 0.0 <= self.density < 1.0:
            raise ScrimpError(f"EnvConfig.density must be None or in [0, 1), got {self.density!r}")
        if not 0.0 <= self.map_probability <= 1.0:
            raise ScrimpError(f"EnvConfig.map_probability must be in [0, 1], got {self.map_probability!r}")
        if self.map_probability < 1.0 and self.map is None:
            raise ScrimpError("EnvConfig.map_probability < 1 mixes a map into the random worlds: set map")
        unknown = [f for f in self.families if f not in FAMILIES]
        if unknown or not isinstance(self.families, tuple):
            raise ScrimpError(f"EnvConfig.families must be a tuple of {', '.join(FAMILIES)}, got {self.families!r}")
        if not 0.0 <= self.family_probability <= 1.0 or (self.family_probability > 0 and not self.families):
            raise ScrimpError(f"EnvConfig.family_probability must be in [0, 1] and needs families, got {self.family_probability!r}")
        low, high = self.family_sides
        if not 9 <= low <= high:
            raise ScrimpError(f"EnvConfig.family_sides must be (low, high) with 9 <= low <= high, got {self.family_sides!r}")
        if self.map is not None and self.map_probability == 1.0 and (self.size is not None or self.density is not None):
            raise ScrimpError("EnvConfig.map fixes the map: leave size and density at None")

    def tile_shape(self) -> tuple[int, int]:
        """The largest map this configuration can draw."""
        side = self.size if self.size is not None else max(PAPER_WORLD_SIDES)
        if self.family_probability > 0:
            side = max(side, self.family_sides[1])
        if self.map is None:
            return (side, side)
        height, width = load_map(self.map).shape
        if self.map_probability == 1.0:
            return (height, width)
        return (max(height, side), max(width, side))

    def draw_instance(self, seed: int) -> Instance:
        if self.map is not None and (self.map_probability == 1.0 or float(keyed_uniform(seed, 0x3A9)[0]) < self.map_probability):
            return random_instance_on(load_map(self.map), self.num_agents, seed)
        if self.family_probability > 0:
            u = keyed_uniforms(3, seed, 0xFA3)[0]
            if u[0] < self.family_probability:
                name = self.families[min(int(u[1] * len(self.families)), len(self.families) - 1)]
                low, high = self.family_sides
                side = low + min(int(u[2] * (high - low + 1)), high - low)
                grid = family_map(name, side, TRAINING_SEED_BIT | (int(seed) & (TRAINING_SEED_BIT - 1)))
                return random_instance_on(grid, self.num_agents, seed)
        return random_instance(seed, self.num_agents, self.size, self.density)


def next_seed(seed: int) -> int:
    """The seed of the episode after the one drawn from ``seed`` (keyed, non-negative 63-bit)."""
    return int(keyed_hash(seed, 0x5EED)[0] >> np.uint64(1))


class VectorScrimpEnv:
    """``num_worlds`` SCRIMP worlds stepped as one batch (see the module docstring).

    World ``e`` owns agents ``[e * N, (e + 1) * N)`` of every array. When a world's episode ends,
    ``step`` reports its metrics in ``infos["episodes"]`` as ``(world, EpisodeMetrics)``, its final
    observation in ``infos["final_observation"]`` (for bootstrapping truncated returns) and returns
    the first observation of its next episode in place (``autoreset=True``, the default).
    """

    def __init__(self, num_worlds: int, config: EnvConfig | None = None, autoreset: bool = True) -> None:
        if not isinstance(num_worlds, int) or num_worlds < 1:
            raise ScrimpError(f"num_worlds must be an integer >= 1, got {num_worlds!r}")
        self.config = config or EnvConfig()
        self.num_worlds = num_worlds
        self.autoreset = autoreset
        self.tile = self.config.tile_shape()
        self.grid: GridMap | None = None
        self.instances: list[Instance | None] = [None] * num_worlds

    # ------------------------------------------------------------------ layout of the canvas
    @property
    def num_agents(self) -> int:
        return self.config.num_agents * self.num_worlds

    def _layout(self, tile: tuple[int, int]) -> None:
        """Place the tiles on a fresh, all-obstacle canvas (one world: the canvas is the tile)."""
        self.tile = tile
        wall = self.config.fov // 2 + 1  # the observation reads up to radius + 1 cells around an agent
        columns = math.ceil(math.sqrt(self.num_worlds))
        rows = math.ceil(self.num_worlds / columns)
        e = np.arange(self.num_worlds)
        self.origins = np.stack([(e // columns) * (tile[0] + wall), (e % columns) * (tile[1] + wall)], axis=1)
        shape = (rows * tile[0] + (rows - 1) * wall, columns * tile[1] + (columns - 1) * wall)
        self.canvas = np.ones(shape, dtype=bool)
        self.grid = None
        self.distances: DistanceCache | None = None
        n, total = self.config.num_agents, self.num_agents
        self.world_of = np.repeat(e, n)
        self.local_id = np.tile(np.arange(n), self.num_worlds)
        self.positions = np.zeros((total, 2), dtype=np.int64)
        self.goals = np.zeros((total, 2), dtype=np.int64)
        self.time = np.zeros(self.num_worlds, dtype=np.int64)
        self.episode_seed = np.zeros(self.num_worlds, dtype=np.int64)
        self.ended = np.zeros(self.num_worlds, dtype=bool)
        self.buffer = EpisodicBuffer(total, self.config.buffer)
        self.recorder = EpisodeRecorder(np.zeros((self.num_worlds, n), dtype=bool))
        self.reward_ex = np.zeros(total, dtype=np.float32)
        self.reward_in = np.zeros(total, dtype=np.float32)
        self.buffer_distance = np.zeros(total, dtype=np.float32)
        self.last_actions = np.zeros(total, dtype=np.int64)

    def _install(self, worlds: list[int], instances: list[Instance], seeds: list[int]) -> np.ndarray:
        """Put new instances into ``worlds``; returns the indices of those worlds' agents."""
        n = self.config.num_agents
        changed = np.zeros(self.canvas.shape, dtype=bool)
        for e, instance in zip(worlds, instances):
            if instance.num_agents != n:
                raise ScrimpError(f"world {e}: instance has {instance.num_agents} agents, the environment {n}")
            height, width = instance.grid.shape
            if height > self.tile[0] or width > self.tile[1]:
                raise ScrimpError(f"world {e}: a {height}x{width} map does not fit the {self.tile[0]}x{self.tile[1]} tiles")
            r0, c0 = self.origins[e]
            tile = np.ones(self.tile, dtype=bool)
            tile[:height, :width] = instance.grid.obstacles
            region = (slice(r0, r0 + self.tile[0]), slice(c0, c0 + self.tile[1]))
            if not np.array_equal(self.canvas[region], tile):  # the same map again keeps its fields
                self.canvas[region] = tile
                changed[region] = True
            agents = slice(e * n, (e + 1) * n)
            self.positions[agents] = instance.starts + self.origins[e]
            self.goals[agents] = instance.goals + self.origins[e]
            self.instances[e] = instance
        if self.grid is None or changed.any():
            self.grid = GridMap(self.canvas, name=f"canvas-{self.num_worlds}x{self.tile[0]}x{self.tile[1]}")
        if self.distances is None:
            self.distances = DistanceCache(self.grid, padding=self.config.fov // 2 + 1)
        elif changed.any():
            self.distances.rebase(self.grid, changed)
        worlds_array = np.asarray(worlds, dtype=np.int64)
        agents = (worlds_array[:, None] * n + np.arange(n)).ravel()
        self.time[worlds_array] = 0
        self.episode_seed[worlds_array] = seeds
        self.ended[worlds_array] = False
        self.buffer.reset(self.positions[agents], agents)
        for history in (self.reward_ex, self.reward_in, self.buffer_distance, self.last_actions):
            history[agents] = 0
        on_goal = np.all(self.positions[agents] == self.goals[agents], axis=1).reshape(len(worlds), n)
        self.recorder.restart(worlds_array, on_goal)
        return agents

    # ------------------------------------------------------------------ episode control
    def reset(self, seed: int = 0, instances: list[Instance] | None = None) -> tuple[dict[str, np.ndarray], dict]:
        """Start new episodes in every world: drawn from ``seed``, or the given ``instances``."""
        if instances is not None:
            if len(instances) != self.num_worlds:
                raise ScrimpError(f"reset needs {self.num_worlds} instances, got {len(instances)}")
            for e, instance in enumerate(instances):
                if not isinstance(instance, Instance):
                    raise ScrimpError(f"instances[{e}] must be an Instance, got {type(instance).__name__}")
            seeds = [int(keyed_hash(seed, e)[0] >> np.uint64(1)) for e in range(self.num_worlds)]
        else:
            seeds = [int(keyed_hash(seed, e)[0] >> np.uint64(1)) for e in range(self.num_worlds)]
            instances = [self.config.draw_instance(s) for s in seeds]
        tile = self.config.tile_shape() if self.num_worlds > 1 else instances[0].grid.shape
        tile = (max(tile[0], *(i.grid.height for i in instances)), max(tile[1], *(i.grid.width for i in instances)))
        if self.grid is None or tile != self.tile:
            self._layout(tile)  # otherwise the canvas stays, and so do the fields of unchanged maps
        self._install(list(range(self.num_worlds)), instances, seeds)
        everyone = np.arange(self.num_agents)
        return self._observe(everyone), self._info(everyone, np.zeros(self.num_agents, np.int64), np.zeros(self.num_agents, bool))

    def step(self, actions: object):
        """Execute one joint move in every world (see the class docstring for what ends and resets)."""
        if self.grid is None:
            raise ScrimpError("call reset() before step()")
        if self.ended.any():
            raise ScrimpError(f"worlds {np.flatnonzero(self.ended).tolist()} ended: call reset() first")
        config = self.config
        n, grid = config.num_agents, self.grid
        actions = validate_actions(actions, self.num_agents)
        executed, stopped, report = resolve_by_stopping(grid, self.positions, actions)
        self.positions = report.targets
        self.time += 1
        collided = report.hit_obstacle | stopped
        on_goal = np.all(self.positions == self.goals, axis=1)
        blocked = (
            blocking_counts(self.distances, self.positions, self.goals, on_goal, config.rewards.blocking_threshold)
            if config.blocking
            else np.zeros(self.num_agents, dtype=np.int64)
        )
        self.reward_ex = extrinsic_rewards(config.rewards, actions, collided, on_goal, blocked)
        thresholds, slots = self._buffer_draws()
        reward_in, nearest = self.buffer.step(self.positions, on_goal, thresholds, slots)
        self.reward_in = reward_in.astype(np.float32) if config.intrinsic_rewards else np.zeros_like(self.reward_in)
        self.buffer_distance = nearest.astype(np.float32)
        self.last_actions = executed
        self.recorder.record(report.hit_obstacle.reshape(-1, n), on_goal.reshape(-1, n))

        solved = on_goal.reshape(-1, n).all(axis=1)
        truncated = ~solved & (self.time >= config.max_steps)
        terminations = np.repeat(solved, n)
        truncations = np.repeat(truncated, n)
        rewards = self.reward_ex.copy()
        everyone = np.arange(self.num_agents)
        observation = self._observe(everyone)
        info = self._info(everyone, blocked, collided)
        info["reward_in"] = self.reward_in.copy()
        done = np.flatnonzero(solved | truncated)
        info["episodes"] = [(int(e), self.recorder.finish(int(e))) for e in done]
        if len(done):
            ended_agents = (done[:, None] * n + np.arange(n)).ravel()
            info["final_observation"] = {key: value[ended_agents] for key, value in observation.items()}
            info["final_agents"] = ended_agents
            if self.autoreset:
                seeds = [next_seed(int(self.episode_seed[e])) for e in done]
                agents = self._install(done.tolist(), [config.draw_instance(s) for s in seeds], seeds)
                fresh = self._observe(agents)
                for key in observation:
                    observation[key][agents] = fresh[key]
                fresh_info = self._info(agents, np.zeros(len(agents), np.int64), np.zeros(len(agents), bool))
                for key in ("positions", "goals", "on_goal", "valid_actions"):
                    info[key][agents] = fresh_info[key]
            else:
                self.ended[done] = True
        return observation, rewards, terminations, truncations, info

    # ------------------------------------------------------------------ for deciding agents
    def _buffer_draws(self) -> tuple[np.ndarray, np.ndarray]:
        """This step's episodic-buffer draws (tau, overwrite slot), keyed by (episode seed, agent, time)."""
        draws = keyed_uniforms(2, self.episode_seed[self.world_of], int(Stream.EPISODIC_BUFFER), self.local_id, self.time[self.world_of])
        return self.buffer.draw_thresholds(draws[:, 0]), draws[:, 1]

    def decision_state(self) -> DecisionState:
        """The state tie-breaking values its hypotheses in (the next step's tau draws included).

        Called between steps: ``time`` is then the step about to be taken, minus one; the draws are
        those ``step`` will make after incrementing it.
        """
        self.time += 1
        try:
            thresholds, _ = self._buffer_draws()
        finally:
            self.time -= 1
        return DecisionState(
            grid=self.grid,
            distances=self.distances,
            positions=self.positions,
            goals=self.goals,
            fov=self.config.fov,
            rewards=self.config.rewards,
            buffer=self.buffer,
            buffer_thresholds=thresholds,
            intrinsic_rewards=self.config.intrinsic_rewards,
        )

    # ------------------------------------------------------------------ helpers
    def _observe(self, agents: np.ndarray) -> dict[str, np.ndarray]:
        obs, vec = build_observations(
            self.grid,
            self.distances,
            self.positions[agents],
            self.goals[agents],
            self.config.fov,
            reward_ex_prev=self.reward_ex[agents],
            reward_in_prev=self.reward_in[agents],
            buffer_distance_prev=self.buffer_distance[agents],
            last_actions=self.last_actions[agents],
        )
        return {"obs": obs, "vec": vec}

    def _info(self, agents: np.ndarray, blocked: np.ndarray, collided: np.ndarray) -> dict:
        """Per-agent arrays; positions and goals in each world's own coordinates."""
        origin = self.origins[self.world_of[agents]]
        positions = self.positions[agents]
        return {
            "positions": positions - origin,
            "goals": self.goals[agents] - origin,
            "on_goal": np.all(positions == self.goals[agents], axis=1),
            "valid_actions": valid_action_mask(self.grid, positions, self.last_actions[agents]),
            "blocking": blocked > 0,
            "collided": collided,
            "world": self.world_of[agents].copy(),
        }


class ScrimpEnv:
    """One SCRIMP world as a multi-agent environment; ``reset`` must follow the end of an episode."""

    def __init__(self, config: EnvConfig | None = None) -> None:
        self.config = config or EnvConfig()
        self._vector = VectorScrimpEnv(1, self.config, autoreset=False)
        self._seed: int | None = None

    @property
    def instance(self) -> Instance | None:
        return self._vector.instances[0]

    @property
    def positions(self) -> np.ndarray:
        return self._vector.positions.copy()

    @property
    def time(self) -> int:
        return int(self._vector.time[0])

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict[str, np.ndarray], dict]:
        """Start an episode: a random instance from ``seed`` (or the next seed), or ``options["instance"]``."""
        if seed is not None:
            self._seed = int(seed)
        else:
            self._seed = 0 if self._seed is None else next_seed(self._seed)
        instance = (options or {}).get("instance")
        if instance is None:
            instance = self.config.draw_instance(self._seed)
        elif not isinstance(instance, Instance):
            raise ScrimpError(f"options['instance'] must be an Instance, got {type(instance).__name__}")
        observation, info = self._vector.reset(self._seed, instances=[instance])
        self._vector.episode_seed[0] = self._seed
        return observation, _single(info)

    def step(self, actions: object):
        observation, rewards, terminations, truncations, info = self._vector.step(actions)
        info = _single(info)
        episodes = info.pop("episodes")
        if episodes:
            info["episode"] = episodes[0][1]
        return observation, rewards, terminations, truncations, info


def _single(info: dict) -> dict:
    info = dict(info)
    info.pop("world", None)
    info.pop("final_observation", None)
    info.pop("final_agents", None)
    return info


__all__ = ["EnvConfig", "EpisodeMetrics", "ScrimpEnv", "VectorScrimpEnv", "next_seed"]
