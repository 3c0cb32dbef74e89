"""``ScrimpPolicy``: SCRIMP's ``Planner`` as a POGEMA policy for the whole team.

It has the interface of POGEMA's batch agents (``pogema.BatchAStarAgent``) and of pogema-toolbox's
algorithms: ``act(observations) -> actions``, one action per agent for the env's ``step``, and
``reset_states()`` between episodes. It plans from the env's global state (map, positions, targets),
which POGEMA's observations carry with ``observation_type="MAPF"``; ``global_state_env(env)`` gives any
env those observations, and checks at each reset that the runtime can play it.

Each step it takes the positions and targets out of the env's padding, hands them to ``Planner.step``
(agent ``k`` is id ``k``) and returns the actions of the decisions: POGEMA's action order is ours. The
joint move is conflict-free, so POGEMA's ``collision_system="soft"`` executes it unchanged; its
``"priority"`` and ``"block_both"`` systems hold some followers back (an agent may not enter a cell its
occupant leaves in the same step there), which the planner takes as a held agent, as it does for any
executor that holds one. In a lifelong env (``on_target="restart"``) the targets the env draws on arrival
come with the next observations, and ``Planner`` turns to its lifelong settling at the first new target.
A new map, or another number of agents, starts a new episode even without ``reset_states()``.

``planner="pibt"`` (or ``"pibt-guided"``, ``"lacam"``) runs a reference planner of
``planning.lifelong.LIFELONG_REFERENCES`` through the same adapter instead: plain PIBT, candidates by
distance alone, no learning.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ...planning.lifelong import LIFELONG_REFERENCES
from ...planning.model import Model, load_model
from ...planning.pibt import _actions_into
from ...planning.planner import DEFAULT_TIE_BREAK, SETTLE_MODES, Planner
from .conversions import GLOBAL_KEYS, PogemaError, check_grid_config, inside, instance_from_env, read_observations, unpad

PLANNERS = ("scrimp",) + tuple(LIFELONG_REFERENCES)  # our Planner, then the references by distance alone


@dataclass(frozen=True)
class PolicySettings:
    """What ``ScrimpPolicy`` runs: ``planner`` ("scrimp", or a reference: "pibt", "pibt-guided", "lacam"); for
    "scrimp" the ``model`` package (None: the bundled one), ``tie_break`` (``Planner``'s settling modes),
    ``greedy`` and onnxruntime ``threads``; ``seed`` keys every draw (``Planner``'s and the references')."""

    planner: str = "scrimp"
    model: str | None = None
    seed: int = 0
    tie_break: str = DEFAULT_TIE_BREAK
    greedy: bool = False
    threads: int = 1
    planner_options: dict = field(default_factory=dict)  # more keyword arguments of Planner (hold_goals, lookahead_nodes, ...)

    def __post_init__(self) -> None:
        if self.planner not in PLANNERS:
            raise PogemaError(f"planner must be one of {', '.join(PLANNERS)}, got {self.planner!r}")
        if self.tie_break not in SETTLE_MODES:
            raise PogemaError(f"tie_break must be one of {', '.join(SETTLE_MODES)}, got {self.tie_break!r}")
        if isinstance(self.seed, (bool, np.bool_)) or not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise PogemaError(f"seed must be an integer >= 0, got {self.seed!r}")
        if self.planner != "scrimp" and (self.model is not None or self.planner_options):
            raise PogemaError(f"the reference planner {self.planner!r} has no model and no Planner options")


class ScrimpPolicy:
    """The team's policy in a POGEMA env: ``act(observations)`` each step, ``reset_states()`` between episodes.

    ``ScrimpPolicy(settings=None, **fields)``: a ``PolicySettings`` or its fields. The model is loaded once;
    each episode gets a fresh ``Planner`` (``self.planner``) on the env's map.
    """

    def __init__(self, settings: PolicySettings | None = None, **fields) -> None:
        if settings is not None and fields:
            raise PogemaError("give ScrimpPolicy either a PolicySettings or its fields, not both")
        self.settings = settings if settings is not None else PolicySettings(**fields)
        self.model: Model | None = load_model(self.settings.model, self.settings.threads) if self.settings.planner == "scrimp" else None
        self.reset_states()

    def reset_states(self) -> None:
        """Forget the episode: the next ``act`` starts a new one."""
        self.planner: Planner | None = None
        self.reference = None
        self.grid = None
        self._padded: np.ndarray | None = None
        self.steps = 0

    def act(self, observations) -> list[int]:
        """One action per agent (0 stay, 1 up, 2 down, 3 left, 4 right) for the env's next step."""
        padded, radius, cells, targets = read_observations(observations)
        if self._padded is None or len(cells) != self._agents or padded.shape != self._padded.shape or not np.array_equal(padded, self._padded):
            self._start(padded, radius, len(cells))
        cells = inside(self.grid, cells - radius, "position", radius)
        targets = inside(self.grid, targets - radius, "target", radius)
        flat = np.sort(cells[:, 0] * self.grid.width + cells[:, 1])
        if np.any(flat[1:] == flat[:-1]):
            cell = int(flat[1:][flat[1:] == flat[:-1]][0])
            pair = np.flatnonzero(cells[:, 0] * self.grid.width + cells[:, 1] == cell)[:2].tolist()
            raise PogemaError(f"agents {pair[0]} and {pair[1]} stand on one cell {tuple(int(v) for v in cells[pair[0]])}: in POGEMA only"
                              " arrived agents of on_target='finish' do (they leave the map); use 'nothing' or 'restart'"
                              " (global_state_env checks the env at each reset)")
        if self.planner is not None:
            decisions = self.planner.step({k: (cell, target) for k, (cell, target) in enumerate(zip(cells.tolist(), targets.tolist()))})
            actions = [decisions[k].action for k in range(len(cells))]
        else:
            actions = _actions_into(self.reference(cells, targets, self.steps), cells).tolist()
        self.steps += 1
        return actions

    def _start(self, padded: np.ndarray, radius: int, agents: int) -> None:
        """A new episode on the map inside ``padded`` (POGEMA's padding of ``radius``) for ``agents`` agents."""
        self.reset_states()
        self.grid = unpad(padded, radius)
        self._padded, self._agents = np.array(padded, copy=True), agents
        settings = self.settings
        if settings.planner == "scrimp":
            self.planner = Planner(self.grid, self.model, seed=settings.seed, tie_break=settings.tie_break, greedy=settings.greedy,
                                   threads=settings.threads, **settings.planner_options)
        else:
            self.reference = LIFELONG_REFERENCES[settings.planner](self.grid, seed=settings.seed)


_WRAPPER = None


def global_state_env(env):
    """``env`` wrapped so that its observations are POGEMA's MAPF ones (the map, each agent's position and
    target: what ``ScrimpPolicy`` plans from) whatever its ``observation_type``, and so that each reset checks
    that the runtime can play the env's episode (``check_grid_config``; in a one-shot env every agent with a
    target of its own: ``instance_from_env``). Observations that are MAPF ones already pass unchanged."""
    global _WRAPPER
    if _WRAPPER is None:
        from gymnasium import Wrapper

        class GlobalStateObservations(Wrapper):
            """POGEMA's MAPF observations (its ``observation_type="MAPF"``) of any env, checked at each reset."""

            def reset(self, **kwargs):
                observations, infos = self.env.reset(**kwargs)
                config = self.env.unwrapped.grid_config
                check_grid_config(config)
                if config.on_target == "nothing":
                    instance_from_env(self.env)  # (raises on what an instance cannot be: shared targets, unreachable ones)
                return self._global(observations), infos

            def step(self, actions):
                observations, rewards, terminated, truncated, infos = self.env.step(actions)
                return self._global(observations), rewards, terminated, truncated, infos

            def _global(self, observations):
                if observations and isinstance(observations[0], dict) and all(key in observations[0] for key in GLOBAL_KEYS):
                    return observations
                grid = self.env.unwrapped.grid
                obstacles, xy, targets = grid.get_obstacles(), grid.get_agents_xy(), grid.get_targets_xy()
                return [{"obstacles": grid.get_obstacles_for_agent(k), "global_obstacles": obstacles, "global_xy": xy[k],
                         "global_target_xy": targets[k]} for k in range(len(xy))]

        _WRAPPER = GlobalStateObservations
    return _WRAPPER(env)


__all__ = ["PLANNERS", "PolicySettings", "ScrimpPolicy", "global_state_env"]
