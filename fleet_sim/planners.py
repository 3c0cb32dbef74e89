"""The planners that drive the simulated vehicles, behind one small interface.

A planner backend takes every vehicle's held cell and goal, ``{id: ((row, col), (row, col))}``, and
answers with the next cell of each, ``{id: (row, col)}``. The simulator checks every answer itself
(``fleet_sim.execution``): a backend that returns nonsense gets its vehicles held, never obeyed.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from typing import Protocol

import numpy as np

from scrimp_runtime.world.grid import GridMap
from scrimp_runtime.planning.planner import DEFAULT_TIE_BREAK, Planner

Cell = tuple[int, int]


class PlannerBackend(Protocol):
    name: str

    def step(self, agents: Mapping[int, tuple[Cell, Cell]]) -> Mapping[int, object]: ...

    def close(self) -> None: ...


class InProcessPlanner:
    """``scrimp_runtime.Planner`` in this process (the bundled model unless ``model`` is given)."""

    def __init__(self, grid: GridMap, model=None, *, seed: int = 0, greedy: bool = False, tie_break: str = DEFAULT_TIE_BREAK) -> None:
        self.planner = Planner(grid, model, seed=seed, greedy=greedy, tie_break=tie_break)
        self.name = f"inprocess ({self.planner.model.info.path.name}, tie-break {tie_break}{', greedy' if greedy else ''})"

    def step(self, agents: Mapping[int, tuple[Cell, Cell]]) -> dict[int, Cell]:
        return {agent: decision.next_cell for agent, decision in self.planner.step(agents).items()}

    def close(self) -> None:
        pass


class ReplayPlanner:
    """Answers with recorded joint moves, one per call (for benchmarks without inference, and tests)."""

    name = "replay"

    def __init__(self, steps: list[Mapping[int, Cell]]) -> None:
        self.steps = list(steps)
        self.calls = 0

    def step(self, agents: Mapping[int, tuple[Cell, Cell]]) -> Mapping[int, Cell]:
        if self.calls < len(self.steps):
            answer = self.steps[self.calls]
        else:
            answer = {agent: cell for agent, (cell, _) in agents.items()}
        self.calls += 1
        return answer

    def close(self) -> None:
        pass


class RecordingPlanner:
    """Wraps a backend and keeps every answer it gave (``ReplayPlanner(recording.answers)`` replays them)."""

    def __init__(self, backend: PlannerBackend) -> None:
        self.backend = backend
        self.name = backend.name
        self.follows_holds = getattr(backend, "follows_holds", True)
        self.answers: list[dict[int, Cell]] = []

    def step(self, agents: Mapping[int, tuple[Cell, Cell]]) -> Mapping[int, object]:
        answer = self.backend.step(agents)
        self.answers.append({int(k): tuple(int(x) for x in np.asarray(v).tolist()) for k, v in answer.items()})
        return answer

    def close(self) -> None:
        self.backend.close()


class ZenohPlanner:
    """SCRIMP agents over Zenoh, one process per vehicle, paced by the simulator (extra ``zenoh``).

    A router and one ``scrimp-agent --paced`` process per vehicle start on this machine. Each ``step``
    lets the agents take one step (a tick on ``scrimp/<fleet>/control``) and answers with the cell
    each agent reports next: the agents decide and settle among themselves; the simulator only reads
    where they went and drives the vehicles there. An agent that does not report in ``step_timeout``
    seconds gets no answer (its vehicle holds: a planner fault).
    """

    def __init__(self, grid: GridMap, map_spec: str, starts: np.ndarray, *, seed: int = 0, model=None,
                 fleet: str = "fleetsim", step_timeout: float = 10.0, tie_break: str = DEFAULT_TIE_BREAK) -> None:
        from scrimp_runtime.fleet.manager import LocalFleet

        self.grid, self.step_timeout = grid, step_timeout
        self.ids = list(range(len(starts)))
        self.local = LocalFleet(fleet, map_spec, grid, starts, seed=seed, model=model, agent_args=["--paced", "--tie-break", tie_break])
        try:
            for agent in self.ids:
                self.local.spawn(agent)
            self.local.manager.wait_for(set(self.ids), timeout=120.0)
        except BaseException:
            self.local.close()
            raise
        self.name = f"zenoh ({len(self.ids)} agent processes, fleet {fleet!r}, tie-break {tie_break})"
        self.follows_holds = False  # each agent steps from its own last decision: the executor may not hold one (fleet_sim.flow)
        self.steps = 0
        self.goals: dict[int, Cell] = {}

    def step(self, agents: Mapping[int, tuple[Cell, Cell]]) -> dict[int, Cell]:
        manager = self.local.manager
        goals = {int(k): tuple(int(v) for v in goal) for k, (_, goal) in agents.items()}
        if goals != self.goals:
            changed = {k: g for k, g in goals.items() if self.goals.get(k) != g}
            manager.assign(changed)
            if not self.goals:
                time.sleep(0.3)  # the first goals reach every agent before the start
                manager.start()
            self.goals = goals
        step = self.steps
        manager.tick(step)
        states = manager.wait_for_states(step + 1, set(self.ids), self.step_timeout)
        self.steps += 1
        return {agent: state.cell for agent, state in states.items()}

    def close(self) -> None:
        self.local.close()
