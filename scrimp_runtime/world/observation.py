"""Observations of all agents at once, in the layout of the SCRIMP paper (layout version 1).

``obs (N, 8, F, F)`` float32, the agent at the centre of its FxF field of view, channels:

====  =========================================================================================
0-3   "closer" maps for up, down, left, right: 1 where taking that action from the cell brings the
      agent one step closer to its goal (BFS distance over free cells, other agents ignored)
4     obstacles (outside the map counts as obstacle)
5     other agents (the agent itself is not marked: its cell is always the centre)
6     own goal, when it lies inside the field of view
7     goals of the other agents visible in the field of view, projected (clamped) onto the border of
      the field of view when they lie outside it
====  =========================================================================================

``vec (N, 7)`` float32: ``dx/d, dy/d, distance feature, extrinsic reward at t-1, intrinsic reward at
t-1, min distance from the previous position to the episodic buffer at t-1, last executed action``.
``dx`` is the column offset to the goal (x is the column, as in MovingAI), ``dy`` the row offset (row
grows downward), ``d = hypot(dx, dy)``; ``dx/d = dy/d = 0`` on the goal. The distance feature is
``d / (d + DISTANCE_SCALE)``, not the raw ``d`` the authors' code feeds: it is monotonic, keeps its
resolution near the goal where decisions are made, and stays in ``[0, 1)`` on any map, so a policy
trained on 40x40 worlds sees familiar values on a 256x256 one.

Where the optional extension ``_observe`` is built, the eight channels are written by it in one call
(the numpy form ``_channels`` stays for maps whose occupancy lookup is not dense, and as the reference
the tests hold it equal to); the distance windows and ``vec`` are numpy's either way.
"""

from __future__ import annotations

import numpy as np

try:
    from . import _observe
except ImportError:  # built without a C compiler: the numpy form
    _observe = None

from .distance import UNREACHABLE, DistanceCache
from ..errors import ScrimpError
from .grid import GridMap

OBSERVATION_LAYOUT_VERSION = 1
NUM_CHANNELS = 8
VECTOR_SIZE = 7
DISTANCE_SCALE = 10.0
CHANNEL_NAMES = ("closer_up", "closer_down", "closer_left", "closer_right", "obstacles", "agents", "goal", "other_goals")


_OFFSETS: dict[tuple[int, int], np.ndarray] = {}


def _window_offsets(radius: int, width: int) -> np.ndarray:
    """Flat offsets of the (2r+1)x(2r+1) window around a cell of a map ``width`` wide, row-major."""
    key = (radius, width)
    offsets = _OFFSETS.get(key)
    if offsets is None:
        span = np.arange(-radius, radius + 1)
        offsets = _OFFSETS[key] = (span[:, None] * width + span[None, :]).ravel()
    return offsets


def validate_fov(fov: object) -> int:
    if not isinstance(fov, (int, np.integer)) or isinstance(fov, bool) or fov < 3 or fov % 2 == 0:
        raise ScrimpError(f"fov must be an odd integer >= 3, got {fov!r}")
    return int(fov)


def distance_feature(distance: np.ndarray) -> np.ndarray:
    """The bounded distance-to-goal feature of ``vec[:, 2]``."""
    return distance / (distance + DISTANCE_SCALE)


DENSE_OCCUPANCY_CELLS = 1 << 20
"""Up to this many (layer, cell) entries the agents' cells are looked up in a dense map, above it by a
sorted search (a round's hypotheses on a 1024x1024 map would take 8 MiB per layer)."""


def _occupants(flat: np.ndarray, query: np.ndarray, cells: int) -> np.ndarray:
    """The agent on each queried ``layer * cells + cell`` (-1 for none); ``flat (L, N)`` are the agents'
    cells per layer. A hypothesis of one conflict keeps the other conflicts' proposals, so two agents
    may share a cell there: the later agent is the one found, in both lookups."""
    layers, team = flat.shape
    keys = (flat + cells * np.arange(layers)[:, None]).ravel()
    who = np.tile(np.arange(team), layers)
    if layers * cells <= DENSE_OCCUPANCY_CELLS:
        occupant_map = np.full(layers * cells, -1, dtype=np.int64)
        occupant_map[keys] = who
        clash = occupant_map[keys] != who  # a shared cell (numpy does not say which assignment stays)
        if clash.any():
            np.maximum.at(occupant_map, keys[clash], who[clash])
        return occupant_map[query]
    order = np.argsort(keys, kind="stable")
    sorted_keys, who = keys[order], who[order]
    if not len(sorted_keys):
        return np.full(query.shape, -1, dtype=np.int64)
    at = np.maximum(np.searchsorted(sorted_keys, query, side="right") - 1, 0)
    return np.where(sorted_keys[at] == query, who[at], -1)


def _channels(obs, dist, padded, width, layered, all_goals, me, layer, positions, offset_to_goal, radius) -> None:
    """The eight channels into ``obs``, in numpy (``_observe.channels`` gives the same in one call)."""
    num, fov = len(obs), 2 * radius + 1
    centre = dist[:, 1:-1, 1:-1]
    one_closer = np.where(centre == UNREACHABLE, -2, centre - 1)  # -2 never matches a distance
    np.equal(dist[:, :-2, 1:-1], one_closer, out=obs[:, 0], casting="unsafe")  # up
    np.equal(dist[:, 2:, 1:-1], one_closer, out=obs[:, 1], casting="unsafe")  # down
    np.equal(dist[:, 1:-1, :-2], one_closer, out=obs[:, 2], casting="unsafe")  # left
    np.equal(dist[:, 1:-1, 2:], one_closer, out=obs[:, 3], casting="unsafe")  # right

    # Obstacles and agents from the map padded by the window (padding = obstacle / no agent).
    pad = radius
    cells = padded.size
    all_flat = (layered[..., 0] + pad) * width + layered[..., 1] + pad  # (L, N)
    centre_flat = all_flat[layer, me]
    inner = _window_offsets(radius, width)  # (F^2,)
    window = centre_flat[:, None] + inner  # (N, F^2) flat cells of the padded map
    obs[:, 4] = padded.reshape(-1)[window].reshape(num, fov, fov)
    occupant = _occupants(all_flat, window + cells * layer[:, None], cells).reshape(num, fov, fov)
    others = occupant >= 0
    others[:, radius, radius] = False  # the agent itself
    obs[:, 5] = others

    agents = np.flatnonzero(np.all(np.abs(offset_to_goal) <= radius, axis=1))
    obs[agents, 6, offset_to_goal[agents, 0] + radius, offset_to_goal[agents, 1] + radius] = 1.0

    viewer, win_r, win_c = np.nonzero(others)
    seen = occupant[viewer, win_r, win_c]
    projected = np.minimum(np.maximum(all_goals[seen] - positions[viewer], -radius), radius) + radius  # np.clip's wrapper costs more
    obs[viewer, 7, projected[:, 0], projected[:, 1]] = 1.0


def build_observations(
    grid: GridMap,
    distances: DistanceCache,
    positions: np.ndarray,
    goals: np.ndarray,
    fov: int = 3,
    *,
    reward_ex_prev: np.ndarray | None = None,
    reward_in_prev: np.ndarray | None = None,
    buffer_distance_prev: np.ndarray | None = None,
    last_actions: np.ndarray | None = None,
    viewers: np.ndarray | None = None,
    layers: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Build ``obs (V, 8, F, F)`` and ``vec (V, 7)`` in one vectorized pass.

    ``positions`` and ``goals`` are ``(N, 2)`` int arrays of ``(row, col)`` of all agents: distinct free
    cells for the positions, free cells for the goals. ``viewers`` (default: all ``N``) selects whose
    observations to build; every agent still occupies its cell for the others. The four per-viewer
    histories (length ``V``) default to zeros.

    Several worlds of the same team at once (the hypotheses of a conflict): ``positions`` ``(L, N, 2)``,
    one configuration per layer, and ``layers (V,)`` the layer each viewer looks at; each viewer sees
    the agents of its own layer only. The result equals one call per layer, row for row.
    """
    fov = validate_fov(fov)
    if distances.grid is not grid and distances.grid != grid:
        raise ScrimpError("the distance cache belongs to another map")
    all_goals = np.asarray(goals, dtype=np.int64).reshape(-1, 2)
    team = len(all_goals)
    layered = np.asarray(positions, dtype=np.int64).reshape(-1, team, 2) if team else np.zeros((1, 0, 2), dtype=np.int64)  # (L, N, 2)
    me = np.arange(team) if viewers is None else np.asarray(viewers, dtype=np.int64)
    layer = np.zeros(len(me), dtype=np.int64) if layers is None else np.asarray(layers, dtype=np.int64)
    if layers is None and len(layered) != 1:
        raise ScrimpError("positions of several layers need the layer of each viewer")
    positions, goals = layered[layer, me], all_goals[me]
    num = len(me)
    radius = fov // 2
    obs = np.zeros((num, NUM_CHANNELS, fov, fov), dtype=np.float32)

    # Gather a window one cell wider than the FOV on each side (every FOV cell needs its 4 neighbours)
    # from the padded distance fields: flat offsets, no bounds checks.
    slots = distances.slots(goals)
    span = np.arange(-radius - 1, radius + 2)
    dist = distances.at(slots[:, None, None], positions[:, 0, None, None] + span[None, :, None],
                        positions[:, 1, None, None] + span[None, None, :])  # (N, F+2, F+2)
    pad = radius
    height, width = grid.height + 2 * pad, grid.width + 2 * pad
    cells = height * width
    offset_to_goal = goals - positions  # (N, 2) as (d_row, d_col)
    if _observe is not None and len(layered) * cells <= DENSE_OCCUPANCY_CELLS:  # one call of the extension
        _observe.channels(np.ascontiguousarray(dist, dtype=np.int32), grid.padded(pad).view(np.uint8), width, np.ascontiguousarray(layered),
                          np.ascontiguousarray(all_goals), np.ascontiguousarray(me), np.ascontiguousarray(layer), fov, int(UNREACHABLE), obs)
    else:
        _channels(obs, dist, grid.padded(pad), width, layered, all_goals, me, layer, positions, offset_to_goal, radius)

    vec = np.zeros((num, VECTOR_SIZE), dtype=np.float32)
    d_col = offset_to_goal[:, 1].astype(np.float64)
    d_row = offset_to_goal[:, 0].astype(np.float64)
    euclid = np.hypot(d_col, d_row)
    safe = np.where(euclid > 0, euclid, 1.0)
    vec[:, 0] = d_col / safe
    vec[:, 1] = d_row / safe
    vec[:, 2] = distance_feature(euclid)
    for column, history in ((3, reward_ex_prev), (4, reward_in_prev), (5, buffer_distance_prev), (6, last_actions)):
        if history is not None:
            vec[:, column] = history
    return obs, vec
