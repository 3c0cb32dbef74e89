"""Execution without a global barrier: vehicles follow the committed plan and keep moving.

``SimConfig.execution = "adg"`` (``fleet-sim run --execution adg``), the alternative to the barrier of
``sim.py``'s docstring:

1. Decide ahead. The planner plans from the cells the vehicles are committed to (the schedule's
   frontier, ``schedule.Schedule``), not from where they stand, and runs up to ``window`` steps ahead
   of the slowest vehicle that is not stopped. So a vehicle that reaches a cell already has its next
   one. A planner step takes at least ``min_step_interval`` of simulated time, as in the barrier.
2. Enter in the plan's order. A vehicle may be cleared into its next cell once the schedule's
   dependencies allow it (every vehicle before it in that cell has started to leave) and no other
   vehicle's footprint (plus ``clearance``) is in the cell; it may be cleared up to two cells ahead of
   the one it is driving to. A delayed or stopped vehicle holds only those that depend on it.
3. Drive through. Each vehicle tracks the polyline through the centres of its cleared cells: its speed
   is the least of its top speed, what lets it stop at the end of its cleared path, and what lets it
   take the next turn at ``turn_speed`` (the disc changes direction within the cell's margin). On a
   straight run of cleared cells it does not slow down.
4. Stopped vehicles (``Disturbances.stops``: the fleet knows which are paused), and those that have
   waited ``BLOCKED_AFTER`` seconds for a move the order does not allow yet (behind a stopped one), are
   held in every new plan step (``execution.dispatch(hold=...)``) and do not count for the window, so the
   planner goes on for the others around them. Once a stopped vehicle stands (``replan``), it gives back
   the cells it was cleared into that its footprint does not reach, and every move not yet cleared is
   dropped: the plan is made again from the cells the vehicles are cleared to, so the vehicles whose
   committed moves ran through the stopped one's cells are planned round it instead of waiting for it.
   (Not with the Zenoh agents, ``ZenohPlanner.follows_holds``: each agent steps from its own last decision
   and the protocol has no hold; there a stopped vehicle's moves stay in the plan and wait for it, with
   the moves that depend on them.)

Why this is safe: a vehicle's footprint stays within the cells of its cleared path (it tracks the
segments between their centres; the tracking error is measured), a cell is cleared to one vehicle at
a time in the plan's order, and only once the footprint of the vehicle before it has left.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from .execution import dispatch
from .schedule import Schedule
from .sim import _APPROACH_GAIN, _BRAKING_MARGIN, Frame, Watch  # (the barrier's speed profile and run records: one of each)

_CROSS_GAIN = 3.0  # 1/s: pull back onto the segment
_SWITCH = 0.01  # m: this short of a waypoint with another after it (plus a tick's travel), the vehicle drives on to the next
_ALIGNED = 0.03  # rad: a differential-drive vehicle rotates in place until its heading is this close to the segment's
_ARC_SPEED = 0.5  # m/s: a differential-drive vehicle takes a right-angle turn on a quarter circle at this speed
_ARC_GAIN = 2.0  # rad/s per metre off the circle
_STEER_LIMIT = 0.3  # rad: a moving one steers back onto its segment below this heading error, else stops and rotates
_HEADING_GAIN = 4.0  # 1/s: its turn rate per radian of heading error while driving
_SETTLE_CROSS = 0.05  # m/s: sideways speed above which a vehicle does not speed up along its segment
_AHEAD = 2  # cells a vehicle may be cleared into beyond the one it stands on
BLOCKED_AFTER = 3.0  # s: a vehicle waiting this long for its next move counts as held (not for the window)


class FlowExecutor:
    """Runs one ``FleetSim`` with decide-ahead planning and dependency-ordered, continuous execution."""

    def __init__(self, sim) -> None:
        self.sim = sim
        n = len(sim.ids)
        self.schedule = Schedule(sim.cells)
        # each vehicle's cleared path: its last reached cell, then up to _AHEAD cells it is cleared into, with their steps
        self.path_cells = np.zeros((n, _AHEAD + 1, 2), dtype=np.int64)
        self.path_cells[:, 0] = sim.cells
        self.path_steps = np.zeros((n, _AHEAD + 1), dtype=np.int64)
        self.length = np.ones(n, dtype=np.int64)  # cells in each path (1: holding its cell)
        self.points = np.repeat(sim.world.cell_centres(sim.cells)[:, None, :], _AHEAD + 1, axis=1)  # their centres, in metres
        self.pending: list[list[int]] = [[] for _ in range(n)]  # lifelong: steps at which a goal is reached, not yet driven
        self.reached_goals = 0
        self.waiting_since = np.full(n, np.inf)  # when each vehicle began to wait for a move it may not take yet
        self.diff = sim.config.vehicle.model == "diff"
        self.forward = np.zeros(n)  # differential drive: forward speed and turn rate, as the wheels hold them
        self.turn = np.zeros(n)
        self.arc = np.zeros(n, dtype=bool)  # on the quarter circle through the cell where its path turns
        self.arc_centre = np.zeros((n, 2))  # that cell's inner corner
        self.arc_sign = np.zeros(n)  # +1 or -1: the way it turns
        self.arc_exit = np.zeros((n, 2))  # the direction it leaves along

    # ------------------------------------------------------------------ the plan
    def progress(self) -> np.ndarray:
        """Each vehicle's last done step: it stood on its last reached cell until the step before its next move."""
        driving = self.length > 1
        return np.where(driving, self.path_steps[:, 1] - 1, self.schedule.progress())

    def plan(self, stats: dict, held: np.ndarray) -> None:
        """One planner step from the frontier; the ``held`` vehicles stay in it."""
        sim, schedule = self.sim, self.schedule
        frontier = schedule.cells()
        on_goal = np.all(frontier == sim.goals, axis=1)  # (sim.goals: the goals at the frontier, the planner's)
        if sim.config.lifelong and on_goal.any():
            for k in np.flatnonzero(on_goal).tolist():
                self.pending[k].append(schedule.frontier)
            sim._new_goals(np.flatnonzero(on_goal))
        # a backend whose agents keep their own state (Zenoh: each agent steps from its last decision) is not told of
        # holds, so nothing is held there: a stopped vehicle's moves stay in the plan and wait for it, and so do its dependents
        hold = held if getattr(sim.planner, "follows_holds", True) else None
        answer = sim._ask(frontier, stats)
        if answer is None:
            schedule.append(frontier)
            return
        result = dispatch(sim.grid, frontier, answer, sim.ids, hold=hold)
        stats["faults"] += result.faults
        stats["held_in_rotation"] += result.held_in_rotation
        schedule.append(result.targets)

    def replan(self, resting: np.ndarray, positions: np.ndarray) -> int:
        """Stopped vehicles (``resting``) have come to rest: each gives back the cells it was cleared into that
        its footprint does not reach, every move not yet cleared is dropped, and the next plan steps go round
        the stopped ones from the cells the vehicles are cleared to (a stopped one held there), rather than
        leave the vehicles whose committed moves depend on them waiting. Lifelong: an arrival in the dropped
        plan is undone, and its vehicle takes back the goal it had. Returns the number of moves dropped."""
        sim, schedule = self.sim, self.schedule
        for k in np.flatnonzero(resting & ~self.arc).tolist():  # (on a quarter circle, its path stays: the arc runs through it)
            n = int(self.length[k])
            touched = np.flatnonzero(sim.footprints_in(positions, self.path_cells[k, :n])[:, k])
            keep = int(touched.max()) + 1 if len(touched) else 1
            if keep < n:
                schedule.release(k, int(self.path_steps[k, keep - 1]))
                self.length[k] = keep
        dropped = sum(len(moves) for moves in schedule.moves)
        first = schedule.rewind(self._ends())
        for k, arrivals in enumerate(self.pending):
            undone = [step for step in arrivals if step >= first[k]]
            if undone:
                del arrivals[len(arrivals) - len(undone):]
                sim.task_index[k] -= len(undone)
                sim.goals[k] = sim.tasks.goal(k, int(sim.task_index[k]))
        self.waiting_since[:] = np.inf
        return dropped

    # ------------------------------------------------------------------ clearing cells
    def clear(self, positions: np.ndarray, stopped: np.ndarray) -> None:
        """Clear every vehicle into its next cells as far as the order and the footprints allow."""
        sim, schedule = self.sim, self.schedule
        changed = False
        now = sim.world.time
        for k in np.flatnonzero(~stopped & (self.length <= _AHEAD)).tolist():
            while self.length[k] <= _AHEAD:
                move = schedule.ready(k)
                if move is None:
                    if self.length[k] == 1 and schedule.next_move(k) is not None:
                        self.waiting_since[k] = min(self.waiting_since[k], now)  # it stands and waits for the order
                    break
                cell = np.array(move[1])
                inside = sim.footprints_in(positions, cell[None])[0]
                inside[k] = False
                if inside.any():
                    if self.length[k] == 1:
                        self.waiting_since[k] = min(self.waiting_since[k], now)  # it stands and waits for a footprint to go
                    break
                self.waiting_since[k] = np.inf
                step, _ = schedule.enter(k)
                self.path_cells[k, self.length[k]] = cell
                self.points[k, self.length[k]] = sim.world.cell_centres(cell[None])[0]
                self.path_steps[k, self.length[k]] = step
                self.length[k] += 1
                changed = True
        if changed:
            schedule.trim()

    def _advance(self, k: int) -> None:
        """Vehicle k reached the next cell of its path."""
        self.path_cells[k, :-1] = self.path_cells[k, 1:].copy()
        self.points[k, :-1] = self.points[k, 1:].copy()
        self.path_steps[k, :-1] = self.path_steps[k, 1:].copy()
        self.length[k] -= 1
        self.schedule.reach(k, int(self.path_steps[k, 0]))

    # ------------------------------------------------------------------ control
    def controls(self, positions: np.ndarray, velocities: np.ndarray, stopped: np.ndarray) -> tuple[np.ndarray, float]:
        """The accelerations that track each path, and the largest distance from a vehicle to its path."""
        sim = self.sim
        vehicle, config = sim.config.vehicle, sim.config
        points = self.points  # (N, 3, 2): kept with the paths
        segment = points[:, 1] - points[:, 0]
        speeds = np.hypot(velocities[:, 0], velocities[:, 1])
        before = ((points[:, 1] - positions) * segment).sum(axis=1) / np.maximum(np.hypot(segment[:, 0], segment[:, 1]), 1e-12)
        near = (before < _SWITCH + speeds * config.dt) & (np.hypot(*(points[:, 1] - positions).T) < 3 * _SWITCH + speeds * config.dt)
        back = ((segment * (points[:, 2] - points[:, 1])).sum(axis=1) < 0)  # the path turns back there
        through = np.flatnonzero((self.length > 2) & near & (~back | (speeds < config.settle_speed)))
        for k in through.tolist():  # through the waypoint: on along the next segment
            self._advance(k)
        lag = speeds * config.velocity_time_constant  # what the speed loop lags by, in metres
        brake = _BRAKING_MARGIN * vehicle.max_acceleration
        driving = self.length > 1
        a = points[:, 0]
        b = np.where(driving[:, None], points[:, 1], a)
        ab = b - a
        length = np.hypot(ab[:, 0], ab[:, 1])
        tangent = ab / np.maximum(length, 1e-12)[:, None]
        along = np.clip(((positions - a) * tangent).sum(axis=1), 0.0, length)
        error = a + tangent * along[:, None] - positions  # back onto the segment (holding: onto the centre)
        to_next = length - along
        third = self.length > 2
        beyond = np.where(third, np.hypot(*(points[:, 2] - points[:, 1]).T), 0.0)
        remaining = np.where(driving, to_next + beyond, np.hypot(error[:, 0], error[:, 1]))
        cosine = (tangent * _units(points[:, 2] - points[:, 1])).sum(axis=1)
        corner = np.where(cosine > 0.99, np.inf, np.where(cosine > -0.5, config.turn_speed, 0.0))  # straight on, a turn, back
        corner = np.where(third, corner, np.inf)
        speed = np.minimum(sim.max_speed, np.sqrt(2.0 * brake * np.maximum(remaining - lag, 0.0)))
        speed = np.minimum(speed, _APPROACH_GAIN * remaining)
        speed = np.minimum(speed, np.sqrt(np.minimum(corner, 1e6) ** 2 + 2.0 * brake * np.maximum(to_next - lag, 0.0)))
        along_speed = (velocities * tangent).sum(axis=1)
        cross_speed = np.hypot(*(velocities - tangent * along_speed[:, None]).T)
        settling = driving & (cross_speed > _SETTLE_CROSS)  # out of a turn: take out the sideways speed before speeding up
        speed = np.where(settling, np.minimum(speed, np.maximum(along_speed, 0.0)), speed)
        speed[stopped] = 0.0
        holding = ~driving
        direction = np.where(holding[:, None], error / np.maximum(remaining, 1e-9)[:, None], tangent)
        desired = direction * speed[:, None] + np.where(holding[:, None], 0.0, _CROSS_GAIN * error)
        norm = np.hypot(desired[:, 0], desired[:, 1])
        desired *= np.minimum(1.0, sim.max_speed / np.maximum(norm, 1e-12))[:, None]  # never above the top speed
        worst = float(np.hypot(error[:, 0], error[:, 1]).max())
        arrived = np.flatnonzero((self.length == 2) & (np.hypot(*(b - positions).T) < config.waypoint_tolerance) & (speeds < config.settle_speed))
        for k in arrived.tolist():  # arrived, and slow, at the end of its cleared path
            self._advance(k)
        commands = (desired - velocities) / config.velocity_time_constant
        noise = config.disturbances.actuator_noise
        if noise:
            commands = commands + sim.rng.normal(0.0, noise * vehicle.max_acceleration, commands.shape)
        norm = np.hypot(commands[:, 0], commands[:, 1])
        scale = np.minimum(1.0, vehicle.max_acceleration / np.maximum(norm, 1e-12))
        return commands * scale[:, None], worst

    def drive(self, positions: np.ndarray, stopped: np.ndarray) -> float:
        """Differential drive: the forward speed and turn rate that follow each path, within the wheels'
        limits, applied for one step; returns the largest distance from a vehicle to its path. A right-angle
        turn whose next cell is cleared when the vehicle reaches the turning cell's edge is taken on a
        quarter circle of half a cell at ``_ARC_SPEED``; any other turn (cleared later, or back the way it
        came) in place: it stops at the cell centre, then rotates."""
        sim = self.sim
        vehicle, config = sim.config.vehicle, sim.config
        dt = config.dt
        points = self.points
        segment, after = points[:, 1] - points[:, 0], points[:, 2] - points[:, 1]
        along_segment, along_after = _units(segment), _units(after)
        cosine = (along_segment * along_after).sum(axis=1)
        straight = cosine > 0.99
        before = ((points[:, 1] - positions) * along_segment).sum(axis=1)
        at_turn = (np.hypot(*(points[:, 1] - positions).T) < config.waypoint_tolerance) & (self.forward < config.settle_speed)
        through = (self.length > 2) & ~self.arc & np.where(straight, before < _SWITCH + self.forward * dt, at_turn)
        for k in np.flatnonzero(through).tolist():
            self._advance(k)  # on along the next segment (at a turn: stopped there, it rotates next)
        heading = sim.world.headings()
        radius = config.cell_size / 2
        # a right-angle turn whose next cell is cleared: a quarter circle of half a cell round the turning cell's inner
        # corner, from the middle of the edge it enters by to the middle of the edge it leaves by (the disc stays in the
        # three cells: half a cell from that corner, it clears the diagonal cell by radius - vehicle radius)
        square = (self.length > 2) & (np.abs(cosine) < 0.01)
        starts = square & ~self.arc & ~through & (before <= radius + self.forward * dt) & (before > radius - config.waypoint_tolerance)
        starts &= self.forward > config.settle_speed  # (at the circle's start only: cleared later, it stops at the centre and rotates)
        for k in np.flatnonzero(starts).tolist():
            t1, t2 = along_segment[k], along_after[k]
            if abs(_wrap(np.arctan2(t1[1], t1[0]) - heading[k])) < 0.1:
                self.arc[k] = True
                self.arc_centre[k] = points[k, 1] + radius * (t2 - t1)
                self.arc_sign[k] = np.sign(t1[0] * t2[1] - t1[1] * t2[0])
                self.arc_exit[k] = t2
        done = self.arc & (np.abs(_wrap(np.arctan2(self.arc_exit[:, 1], self.arc_exit[:, 0]) - heading)) < 0.02)
        for k in np.flatnonzero(done).tolist():
            self.arc[k] = False
            self._advance(k)  # out of the turn, along the next segment
        driving = self.length > 1
        a = points[:, 0]
        b = np.where(driving[:, None], points[:, 1], a)
        length = np.hypot(*(b - a).T)
        tangent = (b - a) / np.maximum(length, 1e-12)[:, None]
        along = np.clip(((positions - a) * tangent).sum(axis=1), 0.0, length)
        offset = positions - (a + tangent * along[:, None])
        worst = float(np.hypot(*offset.T).max())
        error = _wrap(np.arctan2(tangent[:, 1], tangent[:, 0]) - heading)
        rotate = driving & ~self.arc & (((np.abs(error) > _ALIGNED) & (self.forward < config.settle_speed)) | (np.abs(error) > _STEER_LIMIT))
        on = (self.length > 2) & ((tangent * _units(points[:, 2] - points[:, 1])).sum(axis=1) > 0.99)
        remaining = length - along + np.where(on, np.hypot(*(points[:, 2] - points[:, 1]).T), 0.0)  # straight on through the next cell
        brake = _BRAKING_MARGIN * vehicle.max_acceleration
        speed = np.minimum(sim.max_speed, np.minimum(np.sqrt(2.0 * brake * remaining), _APPROACH_GAIN * remaining))
        speed_goal = np.where(driving & ~rotate & ~stopped, speed * np.maximum(0.0, np.cos(error)), 0.0)
        cross = tangent[:, 0] * offset[:, 1] - tangent[:, 1] * offset[:, 0]  # signed: left of the segment is positive
        steer = np.clip(_HEADING_GAIN * error - 4.0 * _CROSS_GAIN * cross, -vehicle.max_turn_rate, vehicle.max_turn_rate)
        spin = np.sign(error) * np.minimum(vehicle.max_turn_rate, np.minimum(np.sqrt(2.0 * _BRAKING_MARGIN * vehicle.max_turn_acceleration * np.abs(error)),
                                                                              2 * _APPROACH_GAIN * np.abs(error)))
        turn_goal = np.where(rotate, spin, np.where(driving, steer, 0.0))
        if square.any():  # slow to the turning speed by the start of the quarter circle
            entry = np.maximum(before - radius, 0.0)
            cap = np.sqrt(_ARC_SPEED**2 + 2.0 * brake * entry)
            speed_goal = np.where(square & ~self.arc & ~rotate, np.minimum(speed_goal, cap), speed_goal)
        if self.arc.any():  # on the quarter circle: its speed, and the turn rate that keeps it half a cell from the corner
            out = np.hypot(*(positions - self.arc_centre).T) - radius
            arc_speed = np.where(stopped, 0.0, min(_ARC_SPEED, vehicle.max_turn_rate * radius * 0.8))
            arc_turn = self.arc_sign * (self.forward / radius + _ARC_GAIN * out)
            speed_goal = np.where(self.arc, arc_speed, speed_goal)
            turn_goal = np.where(self.arc, np.clip(arc_turn, -vehicle.max_turn_rate, vehicle.max_turn_rate), turn_goal)
            # (on the circle, the distance from it; elsewhere from the segment)
            worst = max(float(np.hypot(*np.where(self.arc[:, None], 0.0, offset).T).max()), float(np.abs(np.where(self.arc, out, 0.0)).max()))
        noise = config.disturbances.actuator_noise
        if noise:  # (on a moving vehicle's speed only: a standing one holds its brakes)
            speed_goal = np.where(speed_goal > 0, speed_goal + sim.rng.normal(0.0, noise * vehicle.max_acceleration * dt, len(speed_goal)), 0.0)
        step_v = vehicle.max_acceleration * dt
        self.forward = np.clip(self.forward + np.clip(speed_goal - self.forward, -step_v, step_v), 0.0, sim.max_speed)
        step_w = vehicle.max_turn_acceleration * dt
        self.turn = np.clip(self.turn + np.clip(turn_goal - self.turn, -step_w, step_w), -vehicle.max_turn_rate, vehicle.max_turn_rate)
        # arrived and slow at the end of its path: along it within the tolerance (it cannot move sideways to take out the
        # last centimetres across, so those may be up to twice the tolerance)
        short = np.abs(length - along) < config.waypoint_tolerance
        arrived = np.flatnonzero((self.length == 2) & ~self.arc & short & (np.hypot(*offset.T) < 2 * config.waypoint_tolerance)
                                 & (self.forward < config.settle_speed))
        for k in arrived.tolist():
            self._advance(k)
        sim.world.drive(self.forward, self.turn, heading)
        return worst

    def cells_now(self) -> np.ndarray:
        """The cell each vehicle last reached."""
        return self.path_cells[:, 0].copy()

    def idle(self) -> bool:
        """No vehicle drives or has a move left in the plan."""
        return bool((self.length == 1).all()) and all(not moves for moves in self.schedule.moves)

    # ------------------------------------------------------------------ the run
    def run(self, progress: Callable[[float, int, int], None] | None = None):
        sim = self.sim
        config, world = sim.config, sim.world
        stats = {"faults": [], "step_seconds": [], "held_in_rotation": 0, "replans": 0}
        replans = getattr(sim.planner, "follows_holds", True)  # (see the module's point 4)
        rested = np.zeros(len(sim.ids), dtype=bool)  # stopped vehicles that came to rest in this stop
        steps, completed_at = 0, None
        last_step_time = -np.inf
        max_tracking = 0.0
        watch = Watch(config, len(sim.ids), accelerations=not self.diff)  # (a diff drive's: along its heading, below)
        max_forward_accel = max_turn_rate = max_turn_accel = 0.0  # differential drive: the wheels' own limits
        frames = []
        next_frame = 0.0
        began = time.perf_counter()
        while True:
            positions, velocities = world.state()
            speeds = watch.observe(positions, velocities)
            stopped = sim._stopped_now()
            resting = stopped & ~rested & (speeds < config.settle_speed)
            rested = (rested | resting) & stopped
            if replans and resting.any():
                self.replan(resting, positions)
                stats["replans"] += 1
            done = self.progress()
            for k, arrivals in enumerate(self.pending):  # lifelong: a goal counts once the vehicle has driven there
                while arrivals and done[k] >= arrivals[0]:
                    arrivals.pop(0)
                    self.reached_goals += 1
            if sim.frame_interval is not None and world.time >= next_frame:
                frames.append(Frame(world.time, positions.copy(), self._ends(), sim.goals.copy()))
                next_frame += sim.frame_interval
            if not config.lifelong and np.all(self.cells_now() == sim.goals) and self.idle() and (speeds < config.settle_speed).all():
                completed_at = world.time
                break
            held = stopped | (world.time - self.waiting_since >= BLOCKED_AFTER)
            awake = ~held
            ahead = self.schedule.frontier - (int(done[awake].min()) if awake.any() else self.schedule.frontier)
            planned_out = not config.lifelong and np.all(self.schedule.cells() == sim.goals)
            if ahead < config.steps_ahead and not planned_out and world.time - last_step_time >= config.min_step_interval - 1e-9:
                self.plan(stats, held)
                steps += 1
                last_step_time = world.time
                if progress is not None:
                    progress(world.time, steps, int(np.all(self.cells_now() == sim.goals, axis=1).sum()))
            if world.time >= config.time_limit:
                break
            self.clear(positions, stopped)
            if self.diff:
                before = self.forward.copy(), self.turn.copy()
                max_tracking = max(max_tracking, self.drive(positions, stopped))
                max_forward_accel = max(max_forward_accel, float(np.abs(self.forward - before[0]).max()) / config.dt)
                max_turn_rate = max(max_turn_rate, float(np.abs(self.turn).max()))
                max_turn_accel = max(max_turn_accel, float(np.abs(self.turn - before[1]).max()) / config.dt)
            else:
                commands, tracking = self.controls(positions, velocities, stopped)
                max_tracking = max(max_tracking, tracking)
                world.step(commands)
        wall = time.perf_counter() - began
        sim.cells, sim.targets = self.cells_now(), self._ends()
        if sim.frame_interval is not None:
            positions, _ = world.state()
            frames.append(Frame(world.time, positions.copy(), sim.targets.copy(), sim.goals.copy()))
        max_accel = max_forward_accel if self.diff else watch.max_accel  # (a diff drive's along its heading: it has no other limit)
        extremes = (watch.min_separation, max_tracking, watch.max_speed, max_accel)
        report = sim._report(stats, steps, self.reached_goals, completed_at, extremes, wall, frames)
        report.time_stopped_per_vehicle_s = round(float(watch.stopped_time.mean()), 3)
        if self.diff:
            report.max_turn_rate_rps = round(max_turn_rate, 4)
            report.max_turn_acceleration_rps2 = round(max_turn_accel, 4)
        return report

    def _ends(self) -> np.ndarray:
        """The last cell of each vehicle's cleared path (where it is heading)."""
        return self.path_cells[np.arange(len(self.length)), self.length - 1].copy()


def _wrap(angle):
    """Angles (a number or an array) into [-pi, pi)."""
    return (angle + np.pi) % (2 * np.pi) - np.pi


def _units(vectors: np.ndarray) -> np.ndarray:
    norm = np.hypot(vectors[:, 0], vectors[:, 1])
    return vectors / np.maximum(norm, 1e-12)[:, None]
