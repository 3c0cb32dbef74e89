"""Both ways between POGEMA (``GridConfig``, an env's state, its observations) and ``GridMap``, ``Instance``
and task streams.

POGEMA's conventions and how they map:

- a cell is ``(row, col)`` in both (POGEMA's ``x`` is the row: ``agents_xy``, ``targets_xy``), obstacles
  are 1 and free cells 0, and the action order (stay, up, down, left, right) is ours (``world.rules``);
- an env pads its map with ``obs_radius`` cells on every side, the ring of cells just around the map
  blocked: the env's positions and targets, and the ``global_*`` entries of its observations, are padded
  (``unpad`` takes the map out and checks the ring), a ``GridConfig``'s ``agents_xy`` and ``targets_xy``
  are not;
- ``on_target="nothing"`` is our one-shot world (agents stay on their targets; solved when all stand on
  theirs at once) and ``on_target="restart"`` our lifelong one (a new target on arrival). ``"finish"``
  removes an agent from the map when it arrives, which no part of the runtime models: refused.

A lifelong env draws each agent's next target from its own generator, seeded from the config's seed, at
the arrival (``PogemaTasks`` replays those draws with POGEMA's own functions, so our ``run_lifelong`` and
POGEMA's env hand out the same targets); a lifelong ``GridConfig`` made from an instance lists every
agent's targets instead (``grid_config_from_instance``).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from ...errors import InstanceError, ScrimpError
from ...world.distance import DistanceCache
from ...world.grid import GridMap
from ...world.scenario import Instance
from ...world.tasks import TaskStream, free_flow_goals

ON_TARGET_MODES = ("nothing", "restart")  # POGEMA's modes that the runtime models: one-shot, lifelong
POGEMA_DEFAULT_OBS_RADIUS = 5  # GridConfig's defaults, for configs made from our instances
POGEMA_DEFAULT_EPISODE_STEPS = 64
GLOBAL_KEYS = ("global_obstacles", "global_xy", "global_target_xy")  # what observation_type="MAPF" adds


class PogemaError(ScrimpError):
    """A POGEMA config, env or observation that the runtime cannot map (the message says what and why)."""


def require_pogema():
    """``import pogema``, or a ``PogemaError`` saying how to install it."""
    try:
        import pogema
    except ImportError:
        raise PogemaError("POGEMA is not installed: pip install 'scrimp[pogema]' (it pins numpy <= 1.26: scripts/setup_pogema.sh"
                          " makes a separate .venv-pogema)") from None
    return pogema


def check_grid_config(config) -> None:
    """Raise ``PogemaError`` unless the runtime can play ``config`` (a ``GridConfig`` or its dict): ``on_target``
    must be ``"nothing"`` or ``"restart"``."""
    on_target = config.get("on_target", "finish") if isinstance(config, Mapping) else getattr(config, "on_target", None)
    if on_target not in ON_TARGET_MODES:
        raise PogemaError(f"on_target={on_target!r}: SCRIMP's agents stay on the map when they arrive; use 'nothing' (one-shot: the"
                          " episode ends when all stand on their targets) or 'restart' (lifelong: a new target on arrival). 'finish'"
                          " (POGEMA's default) takes arriving agents off the map, which the planner does not model")


# ------------------------------------------------------------------------------------------ maps
def unpad(padded_obstacles, obs_radius: int) -> GridMap:
    """The map inside an env's border: ``padded_obstacles`` ``(H + 2r, W + 2r)`` of 0/1 with ``r = obs_radius``,
    the ring at distance ``r - 1`` from the edge all obstacles (POGEMA's ``add_artificial_border``)."""
    if isinstance(obs_radius, (bool, np.bool_)) or not isinstance(obs_radius, (int, np.integer)) or obs_radius < 1:
        raise PogemaError(f"obs_radius must be an integer >= 1 (POGEMA's range is 1..128), got {obs_radius!r}")
    grid = np.asarray(padded_obstacles)
    r = int(obs_radius)
    if grid.ndim != 2 or grid.shape[0] < 2 * r + 1 or grid.shape[1] < 2 * r + 1:
        raise PogemaError(f"a map padded by obs_radius {r} is at least {2 * r + 1}x{2 * r + 1} cells, got an array of shape {grid.shape}:"
                          " not POGEMA's padded obstacles, or not padded by this obs_radius")
    if not np.isin(grid, (0, 1)).all():
        raise PogemaError("POGEMA's obstacles are 0 (free) and 1 (blocked); the grid has other values")
    ring = np.concatenate([grid[r - 1, r - 1:-r + 1], grid[-r, r - 1:-r + 1], grid[r - 1:-r + 1, r - 1], grid[r - 1:-r + 1, -r]])
    if not ring.all():
        raise PogemaError(f"the cells around the map (row and column {r - 1} from each edge) are not all obstacles: these are not"
                          f" POGEMA's obstacles padded by obs_radius {r} (a mismatched obs_radius?)")
    return GridMap(grid[r:-r, r:-r] == 1)


def read_observations(observations) -> tuple[np.ndarray, int, np.ndarray, np.ndarray]:
    """The env's global state in POGEMA's MAPF observations (``observation_type="MAPF"``, or an env wrapped
    by ``policy.global_state_env``): ``(padded obstacles, obs_radius, cells (N, 2), targets (N, 2))``, the
    cells and targets padded as the env keeps them. The radius is read off the agents' own view."""
    if not isinstance(observations, (list, tuple)) or not observations:
        raise PogemaError(f"POGEMA's observations are a non-empty list, one per agent; got {type(observations).__name__}")
    first = observations[0]
    if not isinstance(first, Mapping) or not all(key in first for key in GLOBAL_KEYS + ("obstacles",)):
        got = sorted(first) if isinstance(first, Mapping) else type(first).__name__
        raise PogemaError("the planner plans from the env's global state (map, positions, targets), which POGEMA's observations"
                          " carry with observation_type='MAPF' in the GridConfig (or wrap the env: scrimp_runtime.integrations.pogema"
                          f".global_state_env); got observations with {got}")
    view = np.shape(first["obstacles"])
    if len(view) != 2 or view[0] != view[1] or view[0] % 2 != 1:
        raise PogemaError(f"an agent's view of obstacles is (2 obs_radius + 1) cells square, got shape {view}")
    try:
        cells = np.array([o["global_xy"] for o in observations], dtype=np.int64).reshape(len(observations), 2)
        targets = np.array([o["global_target_xy"] for o in observations], dtype=np.int64).reshape(len(observations), 2)
    except (KeyError, TypeError, ValueError):
        raise PogemaError("every observation needs global_xy and global_target_xy, each a (row, col) pair of integers") from None
    return np.asarray(first["global_obstacles"]), view[0] // 2, cells, targets


def inside(grid: GridMap, cells: np.ndarray, what: str, obs_radius: int) -> np.ndarray:
    """``cells`` (unpadded) after checking that every one lies on ``grid``: a ``PogemaError`` names the first that does not."""
    outside = ~grid.in_bounds(cells)
    if outside.any():
        k = int(np.argmax(outside))
        raise PogemaError(f"agent {k}: its {what} {tuple(int(v) + obs_radius for v in cells[k])} (padded) lies outside the"
                          f" {grid.height}x{grid.width} map inside the env's border")
    return cells


# ------------------------------------------------------------------------------------------ instances
def instance_from_env(env, name: str = "") -> Instance:
    """The instance a reset POGEMA env stands at: its map, every agent's position and current target (unpadded),
    its seed and ``max_episode_steps`` (``Instance.max_steps``). Agents must have targets of their own."""
    base = getattr(env, "unwrapped", env)
    config, grid = getattr(base, "grid_config", None), getattr(base, "grid", None)
    if config is None:
        raise PogemaError(f"not a POGEMA env (no grid_config): {type(env).__name__}")
    if grid is None:
        raise PogemaError("the env has no state yet: call env.reset() first")
    check_grid_config(config)
    world = unpad(grid.get_obstacles(), config.obs_radius)
    starts = np.array(grid.get_agents_xy(ignore_borders=True), dtype=np.int64).reshape(-1, 2)
    goals = np.array(grid.get_targets_xy(ignore_borders=True), dtype=np.int64).reshape(-1, 2)
    if not name:
        place = config.map_name or f"{config.height}x{config.width}/{config.density:g}"
        name = f"pogema/{place}/{len(starts)}/seed{config.seed}"
    try:
        return Instance(world, starts, goals, name=name, seed=config.seed, max_steps=int(config.max_episode_steps))
    except InstanceError as error:  # (it says why: shared targets, an unreachable one)
        raise PogemaError(f"POGEMA's instance ({name}) is not one the runtime plays: {error}") from None


def instance_from_grid_config(config) -> Instance:
    """The instance POGEMA builds from ``config`` (a ``GridConfig`` or a dict of its fields), generated maps
    and placements included: the env made and reset, then read (``instance_from_env``)."""
    pogema = require_pogema()
    if isinstance(config, Mapping):
        config = pogema.GridConfig(**config)
    check_grid_config(config)
    env = pogema.pogema_v0(grid_config=config)
    env.reset(seed=config.seed)
    return instance_from_env(env)


def grid_config_from_instance(instance: Instance, *, on_target: str = "nothing", max_episode_steps: int | None = None,
                              tasks: TaskStream | None = None, obs_radius: int = POGEMA_DEFAULT_OBS_RADIUS, seed: int | None = None,
                              collision_system: str = "soft", observation_type: str = "MAPF", **fields):
    """A POGEMA ``GridConfig`` of ``instance``: its map, starts and goals (``targets_xy``), soft collisions
    and MAPF observations unless told otherwise, ``max_episode_steps`` the instance's ``max_steps`` (else
    POGEMA's default, 64), ``fields`` passed on. Lifelong (``on_target="restart"``): every agent's targets
    from ``tasks`` (default the instance's keyed stream, ``TaskStream(grid, starts, instance.seed, first=goals)``,
    what ``scrimp-eval --lifelong`` plays) up to the first it could not reach alone within the episode
    (``tasks.free_flow_goals``), so POGEMA never runs out of listed targets."""
    pogema = require_pogema()
    check_grid_config({"on_target": on_target})
    steps = int(max_episode_steps or instance.max_steps or POGEMA_DEFAULT_EPISODE_STEPS)
    targets = instance.goals.tolist()
    if on_target == "restart":
        if tasks is None:
            if instance.seed is None:
                raise PogemaError("a lifelong GridConfig lists every agent's targets: give tasks=TaskStream(...) or an instance with a seed")
            tasks = TaskStream(instance.grid, instance.starts, instance.seed, first=instance.goals)
        if tasks.num_agents != instance.num_agents:
            raise PogemaError(f"the task stream has {tasks.num_agents} agents, the instance {instance.num_agents}")
        distances = DistanceCache(instance.grid)
        targets = []
        for k in range(instance.num_agents):
            if not tasks.has_tasks(k):
                raise PogemaError(f"agent {k} is alone in a region of one cell: POGEMA would count it arriving at every step")
            goals = free_flow_goals(distances, tasks, k, steps)
            targets.append([list(goal) for goal in (goals if len(goals) >= 2 else goals + [tasks.goal(k, 1)])])  # (POGEMA wants two at least)
    return pogema.GridConfig(map=instance.grid.obstacles.astype(int).tolist(), agents_xy=instance.starts.tolist(), targets_xy=targets,
                             num_agents=instance.num_agents, on_target=on_target, max_episode_steps=steps, obs_radius=obs_radius,
                             seed=seed if seed is not None else instance.seed, collision_system=collision_system,
                             observation_type=observation_type, **fields)


class PogemaTasks:
    """A lifelong POGEMA env's targets as a task stream (``world.tasks.TaskStream``'s interface, for
    ``planning.lifelong.run_lifelong``): agent ``k``'s goal number ``j`` is the target the env hands it at its
    ``j``-th arrival. Made right after ``env.reset()``; replays POGEMA's draws (its per-agent generators, seeded
    from the config's seed, and its ``generate_new_target``) on copies, so the env's own run is untouched."""

    def __init__(self, env) -> None:
        from pogema.generator import generate_from_possible_targets, generate_new_target

        base = getattr(env, "unwrapped", env)
        config, grid = base.grid_config, base.grid
        if grid is None:
            raise PogemaError("the env has no state yet: call env.reset() first")
        if config.on_target != "restart":
            raise PogemaError(f"a task stream is a lifelong env's (on_target='restart'), this one has on_target={config.on_target!r}")
        self.obs_radius = r = int(config.obs_radius)
        self.starts = np.array(grid.get_agents_xy(ignore_borders=True), dtype=np.int64).reshape(-1, 2)
        first = [tuple(int(v) - r for v in xy) for xy in grid.get_targets_xy()]
        self._goals = [[goal] for goal in first]
        n = len(first)
        listed = config.targets_xy if config.targets_xy is not None and isinstance(config.targets_xy[0][0], (list, tuple)) else None
        seeds = np.random.default_rng(config.seed).integers(np.iinfo(np.int32).max, size=n)  # (PogemaLifeLong._initialize_grid)
        generators = [np.random.default_rng(seed) for seed in seeds]
        if listed is not None:  # the config's own sequences, taken in turn and round again
            self._next = lambda k, j, before: tuple(int(v) for v in listed[k][j % len(listed[k])])
        elif config.possible_targets_xy is not None:  # (POGEMA passes the padded cell to leave out of unpadded candidates)
            self._next = lambda k, j, before: tuple(int(v) for v in generate_from_possible_targets(
                generators[k], config.possible_targets_xy, (before[0] + r, before[1] + r)))
        else:
            self._next = lambda k, j, before: tuple(int(v) - r for v in generate_new_target(
                generators[k], grid.point_to_component, grid.component_to_points, (before[0] + r, before[1] + r)))

    @property
    def num_agents(self) -> int:
        """The team's size."""
        return len(self.starts)

    def goal(self, agent: int, index: int) -> tuple[int, int]:
        """Agent ``agent``'s goal number ``index`` (0 the env's first target), unpadded ``(row, col)``."""
        known = self._goals[agent]
        while len(known) <= index:
            known.append(self._next(agent, len(known), known[-1]))
        return known[index]

    def first_goals(self) -> np.ndarray:
        """``(N, 2)``: every agent's first target."""
        return np.array([goals[0] for goals in self._goals], dtype=np.int64).reshape(-1, 2)

    def has_tasks(self, agent: int) -> bool:
        """Always: every agent of a POGEMA env gets targets."""
        return True  # (POGEMA's generator has no answer for a region of one cell: it draws forever)


__all__ = ["ON_TARGET_MODES", "PogemaError", "PogemaTasks", "check_grid_config", "grid_config_from_instance", "instance_from_env",
           "instance_from_grid_config", "read_observations", "unpad"]
