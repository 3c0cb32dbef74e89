"""The fleet simulation: vehicles with mass and limits track the grid waypoints a planner issues.

Two executions (``SimConfig.execution``). The default, ``adg``, is ``fleet_sim.flow``'s: the planner
decides ahead from the cells the vehicles are committed to and vehicles enter cells in the plan's
order, driving through straight runs. ``barrier``, described here, steps the planner only when the
whole fleet has settled. How the planner's one-step view and the vehicles' continuous motion agree
under the barrier:

1. The planner is stepped only when every vehicle has *settled*: it is within ``waypoint_tolerance`` of
   the centre of the cell it holds and slower than ``settle_speed``. The cells it is told are exactly
   the cells the vehicles are in, so each planner step starts from a true grid state.
2. Its answer is checked (``fleet_sim.execution.dispatch``) and becomes one target cell per vehicle:
   a grid joint move with no vertex or swap conflict and no rotation cycle.
3. A vehicle enters its target cell only once that cell is free of every other vehicle's footprint
   (plus ``clearance``) and no other vehicle is entering it: a vehicle that follows another waits
   until the one ahead has left. Until then it holds the centre of its own cell.
4. Each vehicle then drives from its cell centre to the target's centre and stops there. When all have
   settled (a vehicle that stopped on the way keeps everyone waiting), the grid step is complete and
   the grid state it predicted is the physical one; the next planner step begins (at least
   ``min_step_interval`` after the last one, so a step in which nobody moves still takes time).

Why this is safe: between two settled states a vehicle's footprint stays inside the union of the cell
it left and the cell it enters (it tracks the straight segment between their centres; the tracking
error is measured and reported). Two vehicles' pairs of cells are disjoint, except where one follows
the other, and rule 3 makes the follower wait until the leader's footprint has left the shared cell.
So contacts need tracking errors larger than the gap a disc leaves in its cell
(``cell_size / 2 - radius``), which the run reports as ``max_tracking_error_m``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np

from scrimp_runtime.world.grid import GridMap
from scrimp_runtime.world.scenario import validate_agents
from scrimp_runtime.world.tasks import TaskStream

from .config import MAX_SEED, FleetSimError, SimConfig
from .execution import dispatch
from .physics import Contact, PhysicsWorld
from .planners import PlannerBackend

_BRAKING_MARGIN = 0.7  # plan braking at 70% of the acceleration limit (the speed loop lags)
_APPROACH_GAIN = 2.0  # 1/s: the last centimetres are approached exponentially (no chatter at the target)


@dataclass
class Frame:
    time: float
    positions: np.ndarray  # (N, 2) metres
    targets: np.ndarray  # (N, 2) cells
    goals: np.ndarray  # (N, 2) cells


@dataclass
class SimReport:
    validation_passed: bool
    failures: list[str]
    map: str
    vehicles: int
    seed: int
    planner: str
    lifelong: bool
    all_arrived: bool
    arrived: int
    makespan_s: float | None
    simulated_s: float
    planner_steps: int
    contacts_vehicle_vehicle: int
    contacts_vehicle_wall: int
    first_contacts: list[dict]
    min_separation_m: float | None  # None with one vehicle
    max_tracking_error_m: float
    max_speed_mps: float
    max_acceleration_mps2: float
    real_time_factor: float
    wall_s: float
    planner_mean_step_ms: float
    planner_max_step_ms: float
    planner_faults: int
    fault_examples: list[str]
    held_in_rotation: int
    goals_reached: int  # lifelong: every goal reached (each vehicle then gets a new one); else = arrived
    throughput: float | None = None  # lifelong: goals reached per planner step (scrimp-eval --lifelong's definition)
    tasks_per_hour: float | None = None  # lifelong: goals reached per hour of simulated time
    execution: str = "adg"  # how the plan was executed (SimConfig.execution), and the cells the planner saw:
    planner_view: str = "true cells"  # "true cells" (barrier: where the settled vehicles are) or "committed cells" (adg)
    window: int | None = None  # adg: planner steps committed ahead
    time_stopped_per_vehicle_s: float | None = None  # mean time a vehicle stood still (slower than settle_speed)
    vehicle_model: str = "disc"  # VehicleConfig.model
    max_turn_rate_rps: float | None = None  # differential drive: the largest turn rate, and its largest change per second
    max_turn_acceleration_rps2: float | None = None
    frames: list[Frame] = field(default_factory=list, repr=False)

    def to_json(self) -> dict:
        data = asdict(self)
        data.pop("frames")
        return data


class Watch:
    """What every tick of a run measures, whichever the execution: the least gap between two vehicles, the
    top speed, the top acceleration (of the velocity vector; ``accelerations=False`` leaves it to the caller)
    and how long each vehicle stood still (slower than ``settle_speed``)."""

    def __init__(self, config: SimConfig, vehicles: int, accelerations: bool = True) -> None:
        self.config, self.accelerations = config, accelerations
        self.upper = np.triu_indices(vehicles, k=1)
        self.min_separation, self.max_speed, self.max_accel = np.inf, 0.0, 0.0
        self.previous = None
        self.stopped_time = np.zeros(vehicles)

    def observe(self, positions: np.ndarray, velocities: np.ndarray) -> np.ndarray:
        """Account one tick; returns the vehicles' speeds."""
        config = self.config
        speeds = np.hypot(velocities[:, 0], velocities[:, 1])
        self.stopped_time += (speeds < config.settle_speed) * config.dt
        if len(positions) > 1:
            delta = positions[:, None, :] - positions[None, :, :]
            separation = np.hypot(delta[..., 0], delta[..., 1])[self.upper] - 2 * config.vehicle.radius
            self.min_separation = min(self.min_separation, float(separation.min()))
        self.max_speed = max(self.max_speed, float(speeds.max()))
        if self.accelerations and self.previous is not None:
            change = (velocities - self.previous) / config.dt
            self.max_accel = max(self.max_accel, float(np.hypot(change[:, 0], change[:, 1]).max()))
        self.previous = velocities
        return speeds


class FleetSim:
    """One run: ``FleetSim(grid, starts, goals, planner, config, seed).run() -> SimReport``."""

    def __init__(
        self,
        grid: GridMap,
        starts: np.ndarray,
        goals: np.ndarray,
        planner: PlannerBackend,
        config: SimConfig | None = None,
        seed: int = 0,
        frame_interval: float | None = None,
    ) -> None:
        self.config = config or SimConfig()
        starts = np.asarray(starts, dtype=np.int64)
        goals = np.asarray(goals, dtype=np.int64)
        validate_agents(grid, starts, goals, what="vehicle")
        if len(starts) == 0:
            raise FleetSimError("a fleet needs at least one vehicle")
        for stop in self.config.disturbances.stops:
            if stop.vehicle >= len(starts):
                raise FleetSimError(f"Stop.vehicle {stop.vehicle} does not exist: the fleet has vehicles 0..{len(starts) - 1}")
        if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)) or not 0 <= seed <= MAX_SEED:
            raise FleetSimError(f"FleetSim seed must be an integer in 0..2**64-1, got {seed!r}")
        if frame_interval is not None and not frame_interval > 0:
            raise FleetSimError(f"frame_interval must be > 0 s or None, got {frame_interval!r}")
        self.grid, self.planner, self.seed = grid, planner, int(seed)
        self.ids = np.arange(len(starts), dtype=np.int64)
        self.cells = starts.copy()  # the cell each vehicle holds (its last reached waypoint)
        self.targets = starts.copy()  # its next waypoint (its own cell while holding)
        self.goals = goals.copy()
        self.entering = np.zeros(len(starts), dtype=bool)  # passed the gate into its target cell
        self.world = PhysicsWorld(grid, starts, self.config)
        self.rng = np.random.default_rng([self.seed, 0xF1EE7])
        vehicle, spread = self.config.vehicle, self.config.disturbances.speed_spread
        self.max_speed = vehicle.max_speed * (1.0 - spread * self.rng.uniform(0.0, 1.0, len(starts)))
        for k, factor in self.config.disturbances.slow:
            if k >= len(starts):
                raise FleetSimError(f"Disturbances.slow names vehicle {k}: the fleet has vehicles 0..{len(starts) - 1}")
            self.max_speed[k] *= factor
        self.tasks = TaskStream(grid, starts, self.seed, first=goals) if self.config.lifelong else None  # each vehicle's goals after its first (keyed)
        self.task_index = np.zeros(len(starts), dtype=np.int64)
        self.frame_interval = frame_interval

    # ------------------------------------------------------------------ control
    def _stopped_now(self) -> np.ndarray:
        stopped = np.zeros(len(self.ids), dtype=bool)
        t = self.world.time
        for stop in self.config.disturbances.stops:
            if stop.start <= t < stop.start + stop.duration:
                stopped[stop.vehicle] = True
        return stopped

    def _accelerations(self, positions: np.ndarray, velocities: np.ndarray, stopped: np.ndarray) -> np.ndarray:
        """The tracking controller: a speed profile toward the reference point, then a speed loop."""
        vehicle = self.config.vehicle
        reference = self.world.cell_centres(np.where(self.entering[:, None], self.targets, self.cells))
        error = reference - positions
        distance = np.hypot(error[:, 0], error[:, 1])
        braking = np.sqrt(2.0 * _BRAKING_MARGIN * vehicle.max_acceleration * distance)
        speed = np.minimum(np.minimum(self.max_speed, braking), _APPROACH_GAIN * distance)
        speed[stopped] = 0.0
        direction = error / np.maximum(distance, 1e-9)[:, None]
        command = (direction * speed[:, None] - velocities) / self.config.velocity_time_constant
        noise = self.config.disturbances.actuator_noise
        if noise:
            command = command + self.rng.normal(0.0, noise * vehicle.max_acceleration, command.shape)
        norm = np.hypot(command[:, 0], command[:, 1])
        scale = np.minimum(1.0, vehicle.max_acceleration / np.maximum(norm, 1e-12))
        return command * scale[:, None]

    def _open_gates(self, positions: np.ndarray, stopped: np.ndarray) -> None:
        """Let a waiting vehicle enter its target once no other footprint is in it and nobody else enters it."""
        waiting = np.flatnonzero(np.any(self.targets != self.cells, axis=1) & ~self.entering & ~stopped)
        if not len(waiting):
            return
        inside = self.footprints_in(positions, self.targets[waiting])  # (W, N)
        inside[np.arange(len(waiting)), waiting] = False
        flat = self.targets[:, 0] * self.grid.width + self.targets[:, 1]
        claimed = np.zeros(self.grid.height * self.grid.width, dtype=bool)
        claimed[flat[self.entering]] = True
        clear = ~inside.any(axis=1) & ~claimed[flat[waiting]]
        self.entering[waiting[clear]] = True

    def footprints_in(self, positions: np.ndarray, cells: np.ndarray) -> np.ndarray:
        """``(C, N)``: whether vehicle n's footprint, plus ``clearance``, reaches into cell c (of ``cells (C, 2)``)."""
        half = self.config.cell_size / 2
        reach = self.config.vehicle.radius + self.config.clearance
        centres = self.world.cell_centres(cells)  # (C, 2)
        gap = np.maximum(np.abs(positions[None, :, :] - centres[:, None, :]) - half, 0.0)  # (C, N, 2)
        return np.hypot(gap[..., 0], gap[..., 1]) < reach

    def _arrivals(self, positions: np.ndarray, speeds: np.ndarray) -> np.ndarray:
        """Mark vehicles that reached their target; returns the ``(N,)`` bool of settled vehicles."""
        reference = self.world.cell_centres(np.where(self.entering[:, None], self.targets, self.cells))
        distance = np.hypot(*(positions - reference).T)
        close = (distance < self.config.waypoint_tolerance) & (speeds < self.config.settle_speed)
        arrived = close & self.entering
        self.cells[arrived] = self.targets[arrived]
        self.entering[arrived] = False
        return close & ~np.any(self.targets != self.cells, axis=1)

    def _tracking_error(self, positions: np.ndarray) -> float:
        """Distance from each vehicle to its reference path (the segment it drives, or its cell centre)."""
        a = self.world.cell_centres(self.cells)
        b = self.world.cell_centres(np.where(self.entering[:, None], self.targets, self.cells))
        ab = b - a
        length2 = np.maximum((ab * ab).sum(axis=1), 1e-12)
        u = np.clip(((positions - a) * ab).sum(axis=1) / length2, 0.0, 1.0)
        nearest = a + u[:, None] * ab
        return float(np.max(np.hypot(*(positions - nearest).T)))

    # ------------------------------------------------------------------ planning
    def _new_goals(self, vehicles: np.ndarray) -> None:
        """Lifelong mode: each of ``vehicles`` takes its next goal from its task stream (``world.tasks``: keyed by the
        seed and the vehicle, a free cell of its region, the same whatever the planner does)."""
        for k in vehicles.tolist():
            self.task_index[k] += 1
            self.goals[k] = self.tasks.goal(k, int(self.task_index[k]))

    def _ask(self, cells: np.ndarray, stats: dict):
        """The planner's answer for the vehicles on ``cells`` with their goals (timed), or None when it raised."""
        agents = {int(k): (tuple(cells[k].tolist()), tuple(self.goals[k].tolist())) for k in self.ids}
        began = time.perf_counter()
        try:
            answer = self.planner.step(agents)
        except Exception as error:  # noqa: BLE001 - a failing planner must not crash the vehicles: all hold
            answer = None
            stats["faults"].append(f"planner raised {type(error).__name__}: {error}")
        stats["step_seconds"].append(time.perf_counter() - began)
        return answer

    def _plan(self, stats: dict) -> None:
        answer = self._ask(self.cells, stats)
        if answer is None:
            self.targets = self.cells.copy()
            return
        result = dispatch(self.grid, self.cells, answer, self.ids)
        stats["faults"] += result.faults
        stats["held_in_rotation"] += result.held_in_rotation
        self.targets = result.targets

    # ------------------------------------------------------------------ the run
    def run(self, progress: Callable[[float, int, int], None] | None = None) -> SimReport:
        if self.config.execution == "adg":  # decide ahead, enter in the plan's order (fleet_sim.flow)
            from .flow import FlowExecutor

            return FlowExecutor(self).run(progress)
        config, world = self.config, self.world
        stats = {"faults": [], "step_seconds": [], "held_in_rotation": 0}
        steps, goals_reached, completed_at = 0, 0, None
        last_step_time = -np.inf
        max_tracking = 0.0
        watch = Watch(config, len(self.ids))
        frames: list[Frame] = []
        next_frame = 0.0
        began = time.perf_counter()
        while True:
            positions, velocities = world.state()
            speeds = watch.observe(positions, velocities)
            stopped = self._stopped_now()
            settled = self._arrivals(positions, speeds)
            max_tracking = max(max_tracking, self._tracking_error(positions))
            if self.frame_interval is not None and world.time >= next_frame:
                frames.append(Frame(world.time, positions.copy(), self.targets.copy(), self.goals.copy()))
                next_frame += self.frame_interval
            if settled.all() and world.time - last_step_time >= config.min_step_interval - 1e-9:
                on_goal = np.all(self.cells == self.goals, axis=1)
                if not config.lifelong and on_goal.all():
                    completed_at = world.time
                    break
                if config.lifelong and on_goal.any():
                    goals_reached += int(on_goal.sum())
                    self._new_goals(np.flatnonzero(on_goal))
                self._plan(stats)
                steps += 1
                last_step_time = world.time
                if progress is not None:
                    progress(world.time, steps, int(on_goal.sum()))
            if world.time >= config.time_limit:
                break
            self._open_gates(positions, stopped)
            world.step(self._accelerations(positions, velocities, stopped))
        wall = time.perf_counter() - began
        if self.frame_interval is not None:
            positions, _ = world.state()
            frames.append(Frame(world.time, positions.copy(), self.targets.copy(), self.goals.copy()))
        extremes = (watch.min_separation, max_tracking, watch.max_speed, watch.max_accel)
        report = self._report(stats, steps, goals_reached, completed_at, extremes, wall, frames)
        report.time_stopped_per_vehicle_s = round(float(watch.stopped_time.mean()), 3)
        return report

    def _report(self, stats, steps, goals_reached, completed_at, extremes, wall, frames) -> SimReport:
        min_separation, max_tracking, max_speed, max_accel = extremes
        contacts: list[Contact] = self.world.contacts
        vv = sum(c.kind == "vehicle-vehicle" for c in contacts)
        vw = sum(c.kind == "vehicle-wall" for c in contacts)
        arrived = int(np.all(self.cells == self.goals, axis=1).sum())
        if not self.config.lifelong:  # one goal each: the goals reached are the vehicles on them
            goals_reached = arrived
        all_arrived = completed_at is not None
        failures = []
        if vv or vw:
            failures.append(f"{vv} vehicle-vehicle and {vw} vehicle-wall contacts")
        if not self.config.lifelong and not all_arrived:
            failures.append(f"{arrived} of {len(self.ids)} vehicles on their goals at the {self.config.time_limit:g} s limit")
        if stats["faults"]:
            failures.append(f"{len(stats['faults'])} planner faults (vehicles held)")
        step_ms = 1000.0 * np.asarray(stats["step_seconds"] or [0.0])
        return SimReport(
            validation_passed=not failures,
            failures=failures,
            map=self.grid.name or "map",
            vehicles=len(self.ids),
            seed=self.seed,
            planner=self.planner.name,
            lifelong=self.config.lifelong,
            all_arrived=all_arrived,
            arrived=arrived,
            makespan_s=round(completed_at, 3) if completed_at is not None else None,
            simulated_s=round(self.world.time, 3),
            planner_steps=steps,
            contacts_vehicle_vehicle=vv,
            contacts_vehicle_wall=vw,
            first_contacts=[asdict(c) for c in contacts[:5]],
            min_separation_m=round(min_separation, 4) if np.isfinite(min_separation) else None,
            max_tracking_error_m=round(max_tracking, 4),
            max_speed_mps=round(max_speed, 4),
            max_acceleration_mps2=round(max_accel, 4),
            real_time_factor=round(self.world.time / max(wall, 1e-9), 2),
            wall_s=round(wall, 3),
            planner_mean_step_ms=round(float(step_ms.mean()), 3),
            planner_max_step_ms=round(float(step_ms.max()), 3),
            planner_faults=len(stats["faults"]),
            fault_examples=stats["faults"][:5],
            held_in_rotation=stats["held_in_rotation"],
            goals_reached=goals_reached,
            throughput=goals_reached / max(1, steps) if self.config.lifelong else None,
            tasks_per_hour=3600.0 * goals_reached / max(self.world.time, 1e-9) if self.config.lifelong else None,
            execution=self.config.execution,
            vehicle_model=self.config.vehicle.model,
            planner_view="committed cells" if self.config.execution == "adg" else "true cells",
            window=self.config.steps_ahead if self.config.execution == "adg" else None,
            frames=frames,
        )
