"""The joint-move rules of the SCRIMP grid world, vectorized over agents.

Actions follow POGEMA's order: ``0 stay, 1 up (-1, 0), 2 down (+1, 0), 3 left (0, -1), 4 right (0, +1)``.
All agents move at once. A move into an obstacle or off the map leaves the agent where it is (a
collision, penalised by the reward table). A *vertex conflict* is two or more agents ending in one cell
(an agent that stays, or bumps, ends in its own cell); a *swap conflict* is two agents exchanging
cells. Following an agent into the cell it leaves in the same step is allowed, and so is a rotation of
three or more agents around a cycle of cells (every cell is left as it is entered).

``check_joint_move`` reports all of it for a proposed joint move; ``resolve_by_stopping`` turns any
joint move into a conflict-free one by keeping every conflicting agent in place (the "stop" rule of
PRIMAL, the paper's ablation and the training environment's fallback).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import ScrimpError, integer_array
from .grid import GridMap

try:  # the compiled check (optional: the numpy form below gives the same report)
    from . import _rules
except ImportError:  # pragma: no cover - built by setup.py where a C compiler exists
    _rules = None

NUM_ACTIONS = 5
STAY, UP, DOWN, LEFT, RIGHT = range(NUM_ACTIONS)
ACTION_NAMES = ("stay", "up", "down", "left", "right")
ACTION_DELTAS = np.array([[0, 0], [-1, 0], [1, 0], [0, -1], [0, 1]], dtype=np.int64)
OPPOSITE_ACTION = np.array([STAY, DOWN, UP, RIGHT, LEFT], dtype=np.int64)


def validate_actions(actions: object, num_agents: int) -> np.ndarray:
    """``actions`` as an ``(N,)`` int64 array, or a ``ScrimpError`` naming the first bad agent."""
    array = np.asarray(actions)
    if array.shape != (num_agents,):
        raise ScrimpError(f"actions must have shape ({num_agents},), got {array.shape}")
    array = integer_array(array, f"actions (0..{NUM_ACTIONS - 1})")
    bad = (array < 0) | (array >= NUM_ACTIONS)
    if bad.any():
        agent = int(np.argmax(bad))
        raise ScrimpError(f"agent {agent}: action {array[agent]} is out of range 0..{NUM_ACTIONS - 1}")
    return array.astype(np.int64, copy=False)


@dataclass(frozen=True)
class JointMoveReport:
    """What a proposed joint move would do, before anything is executed.

    - ``targets (N, 2)``: where each agent would end, obstacle and edge bumps already undone.
    - ``hit_obstacle (N,)``: the agent's move ran into an obstacle or off the map.
    - ``vertex_group (N,)``: for agents in a vertex conflict, the id of their group (a dense 0..G-1
      numbering, one group per contested cell, in the cells' row-major order); -1 for the others.
    - ``swap_pairs (S, 2)``: agent pairs ``(i, j)``, ``i < j``, that would exchange cells.
    """

    targets: np.ndarray
    hit_obstacle: np.ndarray
    vertex_group: np.ndarray
    swap_pairs: np.ndarray

    @property
    def vertex_groups(self) -> list[np.ndarray]:
        """Each vertex-conflict group as an array of agent indices (ascending), by group id."""
        order = np.argsort(self.vertex_group, kind="stable")
        order = order[self.vertex_group[order] >= 0]
        if not len(order):
            return []
        cuts = np.flatnonzero(np.diff(self.vertex_group[order])) + 1
        return np.split(order, cuts)

    @property
    def in_conflict(self) -> np.ndarray:
        """``(N,)`` bool: the agent takes part in a vertex or a swap conflict."""
        flags = self.vertex_group >= 0
        flags[self.swap_pairs.ravel()] = True
        return flags

    @property
    def conflict_free(self) -> bool:
        return not (self.vertex_group >= 0).any() and len(self.swap_pairs) == 0


def move_targets(grid: GridMap, positions: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where each agent's action leads, and whether it bumped into an obstacle or the edge (then it stays)."""
    wanted = positions + ACTION_DELTAS[actions]
    hit = grid.blocked_near(wanted)
    return np.where(hit[:, None], positions, wanted), hit


DENSE_JOINT_MOVE_CELLS = 1 << 14
"""Up to this many map cells ``check_joint_move`` finds shared cells and occupants with map-sized tables;
on larger maps it sorts the agents' cells instead (the tables' cost grows with the map, not the team:
a 1024x1024 map took 676 us per call with them, 27 us sorted, for 64 agents)."""


def check_joint_move(grid: GridMap, positions: np.ndarray, actions: np.ndarray) -> JointMoveReport:
    """Report obstacle bumps, vertex-conflict groups and swap pairs of a proposed joint move.

    ``positions`` is ``(N, 2)`` of distinct free cells, ``actions`` ``(N,)`` in 0..4 (validated by the
    callers at their edge; see ``validate_actions``). The optional extension ``_rules`` makes the same
    report in one call (11 against 70 us for 16 agents, 16 against 59 us for 128); anything outside
    these rules (actions that are not integers of shape ``(N,)``, a cell off the map, two agents on
    one cell) goes to the numpy form below, which answers it as it always has.
    """
    positions = np.asarray(positions, dtype=np.int64)
    num = len(positions)
    actions = np.asarray(actions)
    if _rules is not None and positions.shape == (num, 2) and actions.shape == (num,) and actions.dtype.kind in "iu":
        positions = np.ascontiguousarray(positions)
        targets, hit = np.empty((num, 2), dtype=np.int64), np.empty(num, dtype=bool)
        vertex_group, swaps = np.empty(num, dtype=np.int64), np.empty((num // 2, 2), dtype=np.int64)
        count = _rules.check_joint_move(positions, np.ascontiguousarray(actions, dtype=np.int64), grid.padded(1).view(np.uint8), grid.height,
                                        grid.width, targets, hit.view(np.uint8), vertex_group, swaps)
        if count is not None:
            return JointMoveReport(targets=targets, hit_obstacle=hit, vertex_group=vertex_group, swap_pairs=swaps[:count])
    targets, hit = move_targets(grid, positions, actions)
    width = grid.width
    target_flat = targets[:, 0] * width + targets[:, 1]
    position_flat = positions[:, 0] * width + positions[:, 1]
    dense = grid.height * width <= DENSE_JOINT_MOVE_CELLS

    # vertex conflicts: two or more agents ending in one cell; a group's id is its cell's rank among the
    # contested cells (ascending)
    vertex_group = np.full(num, -1, dtype=np.int64)
    if dense:
        shared = np.bincount(target_flat, minlength=grid.height * width) > 1
        contested = shared[target_flat]
        if contested.any():  # the rank by a running count over the map (np.unique's inverse, without its sort)
            vertex_group[contested] = np.cumsum(shared)[target_flat[contested]] - 1
    else:
        order = np.argsort(target_flat, kind="stable")
        same = target_flat[order[1:]] == target_flat[order[:-1]]
        contested = np.zeros(num, dtype=bool)
        contested[order[1:][same]] = True
        contested[order[:-1][same]] = True
        if contested.any():
            _, group = np.unique(target_flat[contested], return_inverse=True)
            vertex_group[contested] = group

    # swaps: i moves into j's cell while j moves into i's cell (j: the agent standing on i's target)
    if dense:
        occupant = np.full(grid.height * width, -1, dtype=np.int64)
        occupant[position_flat] = np.arange(num)
        j = occupant[target_flat]
    elif num:
        by_position = np.argsort(position_flat)
        at = np.minimum(np.searchsorted(position_flat[by_position], target_flat), num - 1)
        j = np.where(position_flat[by_position[at]] == target_flat, by_position[at], -1)
    else:
        j = np.zeros(0, dtype=np.int64)
    i_idx = np.flatnonzero((j >= 0) & (target_flat != position_flat))
    j_idx = j[i_idx]
    swapping = (target_flat[j_idx] == position_flat[i_idx]) & (i_idx < j_idx)
    swap_pairs = np.empty((int(np.count_nonzero(swapping)), 2), dtype=np.int64)  # (np.stack's wrapper cost more)
    swap_pairs[:, 0], swap_pairs[:, 1] = i_idx[swapping], j_idx[swapping]
    return JointMoveReport(targets=targets, hit_obstacle=hit, vertex_group=vertex_group, swap_pairs=swap_pairs)


def resolve_by_stopping(
    grid: GridMap, positions: np.ndarray, actions: np.ndarray
) -> tuple[np.ndarray, np.ndarray, JointMoveReport]:
    """Make a joint move conflict-free by keeping every conflicting agent in place.

    Stopping one agent can create a new conflict (an agent that followed it now runs into it), so this
    repeats until no conflict is left; it ends because each round stops at least one more agent and a
    joint move where every agent stays is conflict-free. Returns the executed actions (``STAY`` for
    agents that were stopped or bumped into an obstacle or the edge: they did not move), the ``(N,)``
    bool of agents that were stopped (an agent-agent collision in the reward table), and the report of
    the executed, conflict-free joint move.
    """
    positions = np.asarray(positions, dtype=np.int64)
    actions = np.array(actions, dtype=np.int64, copy=True)
    stopped = np.zeros(len(actions), dtype=bool)
    while True:
        report = check_joint_move(grid, positions, actions)
        moving = (report.targets != positions).any(axis=1)
        conflicted = report.in_conflict & moving
        if not conflicted.any():
            actions[report.hit_obstacle] = STAY
            return actions, stopped, report
        actions[conflicted] = STAY
        stopped |= conflicted


def rotation_cycles(grid: GridMap, positions: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """``(N,)`` bool: agents of a conflict-free joint move that rotate around a cycle of cells.

    In such a rotation every agent enters the cell the next one leaves at the same instant: fine on the
    grid, but a vehicle that waits until the cell ahead is empty (``fleet_sim``, robots) would wait
    forever. Followers form chains and cycles (each cell has at most one agent entering it); this marks
    the cycles. ``actions`` must be conflict-free (``resolve_by_stopping`` makes any move so).
    """
    positions = np.asarray(positions, dtype=np.int64)
    targets, _ = move_targets(grid, positions, np.asarray(actions, dtype=np.int64))
    occupant = occupancy(grid, positions)
    moving = (targets != positions).any(axis=1)
    ahead = np.where(moving, occupant[targets[:, 0], targets[:, 1]], -1)  # the agent whose cell i enters
    # With at most one agent entering each cell, a chain can never run into a cycle: i is on a cycle iff
    # following "ahead" from i never ends. Pointer doubling: jump = ahead applied 2^k times.
    jump = ahead
    for _ in range(max(1, int(np.ceil(np.log2(max(len(positions), 2))))) + 1):
        jump = np.where(jump >= 0, jump[np.maximum(jump, 0)], -1)
    on_cycle = jump >= 0
    return on_cycle & moving


def valid_action_mask(grid: GridMap, positions: np.ndarray, last_actions: np.ndarray) -> np.ndarray:
    """``(N, 5)`` bool: actions that hit no obstacle or edge and do not go straight back.

    The target of the valid-action loss of the paper. Staying is always valid.
    """
    positions = np.asarray(positions, dtype=np.int64)
    wanted = positions[:, None, :] + ACTION_DELTAS[None, :, :]  # (N, 5, 2)
    mask = ~grid.blocked_near(wanted)
    back = OPPOSITE_ACTION[np.asarray(last_actions, dtype=np.int64)]
    mask[np.arange(len(positions)), back] &= back == STAY
    mask[:, STAY] = True
    return mask


def occupancy(grid: GridMap, positions: np.ndarray) -> np.ndarray:
    """``(H, W)`` int: the index of the agent in each cell, -1 where none (positions must be distinct)."""
    positions = np.asarray(positions, dtype=np.int64)
    occupant = np.full(grid.shape, -1, dtype=np.int64)
    occupant[positions[:, 0], positions[:, 1]] = np.arange(len(positions))
    return occupant
