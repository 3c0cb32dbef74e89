"""From a planner's answer to the waypoints the vehicles may take: every answer is checked here.

A planner step is a joint move on the grid. ``dispatch`` turns the answer into one target cell per
vehicle, holding (target = the vehicle's own cell) every vehicle whose answer is not a legal move:

- no answer for it, or an answer that is not a cell, or a cell that is not its own or a 4-neighbour;
- a cell that is an obstacle or off the map;
- a move in conflict with another vehicle's (a vertex or swap conflict), with the stop rule cascading
  to the vehicles that followed it (``scrimp_runtime.world.rules.resolve_by_stopping``);
- a move on a rotation cycle (``rules.rotation_cycles``): legal on the grid, where all agents of the
  cycle move at one instant, but vehicles that wait for the cell ahead to be empty would wait forever;
  the cycle holds, and so do the vehicles that were to follow it.

The first three are planner faults (reported); the last is the executor's choice (counted), and so are
the vehicles ``hold`` names (stopped ones, which the executor keeps in place) and those that were to
follow them.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from scrimp_runtime.world.grid import GridMap
from scrimp_runtime.world.rules import ACTION_DELTAS, STAY, resolve_by_stopping, rotation_cycles


@dataclass
class Dispatch:
    targets: np.ndarray  # (N, 2) the next cell of each vehicle (its own cell when held)
    faults: list[str] = field(default_factory=list)  # "vehicle k: why it was held"
    held_in_rotation: int = 0
    held_behind_stopped: int = 0  # vehicles held because they were to follow a held (stopped) vehicle


def _action_of(cell: np.ndarray, answer: object) -> tuple[int | None, str]:
    """The action that moves from ``cell`` to the answered cell, or ``None`` and why not."""
    try:
        array = np.asarray(answer, dtype=np.float64)
    except (TypeError, ValueError):
        return None, f"answer {answer!r} is not a (row, col) cell"
    if array.shape != (2,) or not np.all(np.isfinite(array)) or not np.all(array == np.round(array)):
        return None, f"answer {answer!r} is not a (row, col) cell"
    delta = array.astype(np.int64) - cell
    matches = np.flatnonzero(np.all(ACTION_DELTAS == delta, axis=1))
    if not len(matches):
        return None, f"answer {tuple(array.astype(int).tolist())} is not its cell {tuple(cell.tolist())} or a neighbour of it"
    return int(matches[0]), ""


def dispatch(grid: GridMap, cells: np.ndarray, answer: Mapping | None, ids: np.ndarray, hold: np.ndarray | None = None) -> Dispatch:
    """Check a planner's answer for vehicles ``ids`` on ``cells`` and return their next cells; ``hold``
    (optional ``(N,)`` bool) marks vehicles that stay whatever the answer (stopped ones)."""
    cells = np.asarray(cells, dtype=np.int64)
    actions = np.full(len(cells), STAY, dtype=np.int64)
    faults = []
    if not isinstance(answer, Mapping):
        return Dispatch(cells.copy(), [f"planner answered {type(answer).__name__}, not a mapping of vehicle -> cell"])
    for k, vehicle in enumerate(ids.tolist()):
        if vehicle not in answer:
            faults.append(f"vehicle {vehicle}: no answer")
            continue
        action, why = _action_of(cells[k], answer[vehicle])
        if action is None:
            faults.append(f"vehicle {vehicle}: {why}")
            continue
        wanted = cells[k] + ACTION_DELTAS[action]
        if grid.blocked_near(wanted[None])[0]:
            faults.append(f"vehicle {vehicle}: answer {tuple(wanted.tolist())} is an obstacle or off the map")
            continue
        actions[k] = action
    actions, stopped, _ = resolve_by_stopping(grid, cells, actions)
    faults += [f"vehicle {vehicle}: move conflicts with another vehicle's" for vehicle in ids[stopped].tolist()]
    behind = 0
    if hold is not None and np.any(hold & (actions != STAY)):
        before = actions != STAY
        actions[np.asarray(hold, dtype=bool)] = STAY
        actions, _, _ = resolve_by_stopping(grid, cells, actions)
        behind = int((before & (actions == STAY) & ~np.asarray(hold, dtype=bool)).sum())
    rotating = rotation_cycles(grid, cells, actions)
    held = 0
    if rotating.any():
        actions[rotating] = STAY
        actions, followers, _ = resolve_by_stopping(grid, cells, actions)
        held = int((rotating | followers).sum())
    return Dispatch(cells + ACTION_DELTAS[actions], faults, held, behind)
