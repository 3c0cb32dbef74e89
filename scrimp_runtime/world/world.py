"""The discrete SCRIMP world: agents on a grid, executing conflict-free joint moves.

``World(grid, starts, goals)`` holds the positions and the goals; ``step(actions)`` executes a joint
move that has no vertex or swap conflict and refuses, with a ``ConflictError`` and nothing changed,
one that has. Obstacle and edge bumps are legal (the agent stays; the report says who bumped).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .distance import DistanceCache
from ..errors import ConflictError, ScrimpError
from .grid import GridMap
from .rules import JointMoveReport, check_joint_move, validate_actions
from .scenario import Instance


@dataclass(frozen=True)
class StepOutcome:
    """What one executed joint move did: ``hit_obstacle (N,)``, ``moved (N,)``, ``on_goal (N,)`` after it."""

    hit_obstacle: np.ndarray
    moved: np.ndarray
    on_goal: np.ndarray


class World:
    """Positions and goals of ``N`` agents on a ``GridMap``, stepped by joint moves.

    ``distances`` may be shared between worlds on the same map (the BFS fields are per goal, not per
    world); by default each world makes its own.
    """

    def __init__(self, grid: GridMap, starts: np.ndarray, goals: np.ndarray, distances: DistanceCache | None = None) -> None:
        instance = Instance(grid, starts, goals)  # validates every agent
        self.grid = grid
        self.positions = instance.starts.copy()
        self.goals = instance.goals.copy()
        self.starts = instance.starts.copy()
        self.time = 0
        if distances is not None and distances.grid != grid:
            raise ScrimpError("the distance cache belongs to another map")
        self.distances = distances if distances is not None else DistanceCache(grid)

    @classmethod
    def from_instance(cls, instance: Instance, distances: DistanceCache | None = None) -> World:
        return cls(instance.grid, instance.starts, instance.goals, distances)

    @property
    def num_agents(self) -> int:
        return len(self.positions)

    @property
    def on_goal(self) -> np.ndarray:
        return np.all(self.positions == self.goals, axis=1)

    @property
    def solved(self) -> bool:
        return bool(self.on_goal.all())

    def check(self, actions: object) -> JointMoveReport:
        """The rules' report on a proposed joint move (nothing is executed)."""
        return check_joint_move(self.grid, self.positions, validate_actions(actions, self.num_agents))

    def step(self, actions: object) -> StepOutcome:
        """Execute a conflict-free joint move; raise ``ConflictError`` (state unchanged) otherwise."""
        report = self.check(actions)
        if not report.conflict_free:
            raise ConflictError(_describe_conflicts(report, self.positions))
        moved = np.any(report.targets != self.positions, axis=1)
        self.positions = report.targets
        self.time += 1
        return StepOutcome(hit_obstacle=report.hit_obstacle, moved=moved, on_goal=self.on_goal)

    def distance_to_goal(self) -> np.ndarray:
        """``(N,)`` BFS distance of each agent to its goal."""
        return self.distances.distances(self.goals, self.positions)


def _describe_conflicts(report: JointMoveReport, positions: np.ndarray) -> str:
    parts = []
    for group in report.vertex_groups[:3]:
        cell = tuple(int(v) for v in report.targets[group[0]])
        parts.append(f"vertex conflict of agents {group.tolist()} in cell {cell}")
    for i, j in report.swap_pairs[:3]:
        parts.append(
            f"swap conflict of agents {int(i)} and {int(j)} between cells "
            f"{tuple(int(v) for v in positions[i])} and {tuple(int(v) for v in positions[j])}"
        )
    more = len(report.vertex_groups) + len(report.swap_pairs) - len(parts)
    return "joint move refused: " + "; ".join(parts) + (f"; and {more} more" if more > 0 else "")
