"""The committed plan and the order in which vehicles may enter cells: an action-dependency graph.

Hönig et al. (RA-L 2019, "Persistent and Robust Execution of MAPF Schedules in Warehouses") execute a
grid plan on robots without a global clock: a robot may run ahead of the others as long as every cell
is entered in the order the plan gives. ``Schedule`` holds the joint plan the planner has committed to
(``frontier``: its last step) as each vehicle's moves, the steps at which its cell changes (waits in
the plan are no actions), and each cell's visits in plan order. ``entered[k]`` is the step of the last
move vehicle k has been cleared into, ``reached[k]`` that of the last cell it has physically reached
(the executor reports it: ``reach``); a vehicle may be cleared several cells ahead of where it stands.

The dependency: vehicle k may enter cell v for its visit that begins at step s only once every other
vehicle j whose visit of v comes before s has reached v for that visit and been cleared out of it
(the simulator also waits for j's footprint to be gone). Every edge points from an earlier step to a
later one, so the graph has no cycle and the vehicle with the earliest pending move can always go: a
delayed or stopped vehicle holds only the vehicles whose moves depend on its own.
"""

from __future__ import annotations

from collections import deque

import numpy as np

Cell = tuple[int, int]


class Schedule:
    """``Schedule(starts)``: the plan begins with the vehicles on ``starts (N, 2)`` at step 0."""

    def __init__(self, starts: np.ndarray) -> None:
        starts = np.asarray(starts, dtype=np.int64)
        n = len(starts)
        self.frontier = 0
        self.last = starts.copy()  # each vehicle's cell at the frontier
        self.entered = np.zeros(n, dtype=np.int64)
        self.reached = np.zeros(n, dtype=np.int64)
        self.moves: list[deque[tuple[int, Cell]]] = [deque() for _ in range(n)]  # moves not yet cleared, in order
        # each cell's visits in plan order: [vehicle, first step, last step]; the open visit of a vehicle grows while it waits
        self.visits: dict[Cell, list[list[int]]] = {}
        self.current: list[list[int]] = []
        for k, cell in enumerate(map(tuple, starts.tolist())):
            visit = [k, 0, 0]
            self.visits.setdefault(cell, []).append(visit)
            self.current.append(visit)

    def append(self, cells: np.ndarray) -> None:
        """Commit the joint move from the frontier to ``cells`` (checked by the caller: ``execution.dispatch``)."""
        cells = np.asarray(cells, dtype=np.int64)
        step = self.frontier + 1
        for k in range(len(cells)):
            if (cells[k] == self.last[k]).all():
                self.current[k][2] = step  # waits: its visit goes on
                continue
            cell = (int(cells[k, 0]), int(cells[k, 1]))
            self.moves[k].append((step, cell))
            visit = [k, step, step]
            self.visits.setdefault(cell, []).append(visit)
            self.current[k] = visit
        self.last = cells.copy()
        self.frontier = step

    def cells(self) -> np.ndarray:
        """The configuration at the frontier (the one the planner plans from)."""
        return self.last

    def next_move(self, k: int) -> tuple[int, Cell] | None:
        """``(step, cell)`` of vehicle k's next move after the last it was cleared into; None when it has none."""
        return self.moves[k][0] if self.moves[k] else None

    def ready(self, k: int) -> tuple[int, Cell] | None:
        """Vehicle k's next move when every vehicle before it in that cell's order has reached the cell
        for that visit and been cleared out of it."""
        move = self.next_move(k)
        if move is None:
            return None
        step, cell = move
        for j, first, last in self.visits.get(cell, ()):
            if first >= step:
                break  # (in plan order: the rest come after)
            if j != k and (self.entered[j] <= last or self.reached[j] < first):
                return None
        return move

    def enter(self, k: int) -> tuple[int, Cell]:
        """Vehicle k is cleared into its next move (``ready`` said so); returns it."""
        move = self.moves[k].popleft()
        self.entered[k] = move[0]
        return move

    def reach(self, k: int, step: int) -> None:
        """Vehicle k has physically reached the cell it was cleared into at ``step``."""
        self.reached[k] = step

    def progress(self) -> np.ndarray:
        """Each vehicle's last done step if it stands on the cell it was last cleared into: the step before
        its next move, the frontier if it has none (``flow`` takes the step before the cell it drives to)."""
        return np.array([moves[0][0] - 1 if moves else self.frontier for moves in self.moves], dtype=np.int64)

    def release(self, k: int, step: int) -> None:
        """Vehicle k gives back the moves it was cleared into after ``step`` (it stopped short of their cells):
        their visits are forgotten and its last cleared step is ``step`` again. (``rewind`` follows: the moves
        given back are not in ``moves`` any more.)"""
        for cell in list(self.visits):
            kept = [visit for visit in self.visits[cell] if not (visit[0] == k and visit[1] > step and visit[1] <= self.entered[k])]
            if kept:
                self.visits[cell] = kept
            else:
                del self.visits[cell]
        self.entered[k] = step

    def rewind(self, ends: np.ndarray) -> list[int]:
        """Drop every move not yet cleared, so the plan can be made again from ``ends`` (N, 2): each vehicle's
        last cleared cell. The frontier becomes the latest step any vehicle was cleared into, and each vehicle
        waits on its last cleared cell until then. Returns, per vehicle, the step of its first dropped move
        (the frontier + 1 when it had none): the plan beyond it no longer holds for that vehicle."""
        frontier = int(self.entered.max())
        first_dropped = []
        for k, moves in enumerate(self.moves):
            first_dropped.append(moves[0][0] if moves else frontier + 1)
            for step, cell in moves:
                kept = [visit for visit in self.visits[cell] if not (visit[0] == k and visit[1] == step)]
                if kept:
                    self.visits[cell] = kept
                else:
                    del self.visits[cell]
            moves.clear()
            end = (int(ends[k][0]), int(ends[k][1]))
            self.current[k] = next(visit for visit in reversed(self.visits[end]) if visit[0] == k)
            self.current[k][2] = frontier  # (its waits in the dropped plan went beyond: they would hold others)
        self.last = np.asarray(ends, dtype=np.int64).copy()
        self.frontier = frontier
        return first_dropped

    def trim(self) -> None:
        """Forget the visits their vehicle has left behind (it reached a later cell: no dependency waits on them)."""
        for cell in list(self.visits):
            kept = [visit for visit in self.visits[cell] if self.reached[visit[0]] <= visit[2]]
            if kept:
                self.visits[cell] = kept
            else:
                del self.visits[cell]
