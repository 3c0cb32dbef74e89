"""The pymunk world of a grid map: merged static obstacles, border walls, disc vehicles, contact records.

Coordinates: cell ``(row, col)`` has its centre at ``x = (col + 0.5) * cell_size``,
``y = (row + 0.5) * cell_size`` (y grows downward like the rows; there is no gravity, this is a top view).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pymunk

try:  # (pymunk's batch access: all bodies' state in one call; experimental in pymunk 7, so checked below and optional)
    from pymunk import batch as _batch
except ImportError:
    _batch = None

from scrimp_runtime.world.grid import GridMap

from .config import SimConfig

VEHICLE, WALL = 1, 2


def obstacle_rectangles(obstacles: np.ndarray) -> list[tuple[int, int, int, int]]:
    """Cover the obstacle cells with few rectangles ``(row0, col0, row1, col1)`` (exclusive ends).

    Runs of obstacles along each row, then a run merged with the identical runs of the rows below it:
    every obstacle cell is in exactly one rectangle.
    """
    obstacles = np.asarray(obstacles, dtype=bool)
    height, width = obstacles.shape
    open_runs: dict[tuple[int, int], int] = {}  # (col0, col1) -> first row of the rectangle growing downward
    rectangles = []
    for row in range(height + 1):
        runs = set()
        if row < height:
            line = np.concatenate([[False], obstacles[row], [False]]).astype(np.int8)
            edges = np.flatnonzero(np.diff(line))
            runs = {(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2])}
        for run in [r for r in open_runs if r not in runs]:
            rectangles.append((open_runs.pop(run), run[0], row, run[1]))
        for run in runs:
            open_runs.setdefault(run, row)
    return sorted(rectangles)


@dataclass
class Contact:
    time: float
    kind: str  # "vehicle-vehicle" or "vehicle-wall"
    vehicles: tuple[int, ...]
    point: tuple[float, float]  # metres


class PhysicsWorld:
    """The space, its static geometry and the vehicles' bodies; every contact that begins is recorded."""

    def __init__(self, grid: GridMap, starts: np.ndarray, config: SimConfig) -> None:
        self.grid = grid
        self.config = config
        self.space = pymunk.Space()
        self.space.gravity = (0.0, 0.0)
        self.time = 0.0
        self.contacts: list[Contact] = []
        self.wall_shapes = self._build_walls()
        self.bodies, self.shapes = self._build_vehicles(np.asarray(starts))
        self._vehicle_of = {shape: k for k, shape in enumerate(self.shapes)}
        self.space.on_collision(VEHICLE, VEHICLE, begin=self._on_vehicle_vehicle)
        self.space.on_collision(VEHICLE, WALL, begin=self._on_vehicle_wall)
        self._batch = self._batched_access()
        self._snapshot: tuple[float, np.ndarray, np.ndarray, np.ndarray] | None = None  # (time, positions, velocities, headings)

    def _batched_access(self):
        """pymunk's batch functions for the vehicles' state, when they go through the vehicles' bodies first,
        in the order of ``bodies`` (checked once by id; the space's static body follows, its records are
        written back as they were); None otherwise, and the bodies are read one by one."""
        try:
            read = _batch.BodyFields.BODY_ID | _batch.BodyFields.POSITION | _batch.BodyFields.VELOCITY | _batch.BodyFields.ANGLE
            layout = _batch.get_body_layout(read)
            buffer = _batch.Buffer()
            _batch.get_space_bodies(self.space, read, buffer)
            ids = np.frombuffer(memoryview(buffer.int_buf()), dtype=np.uintp)
            others = [body for body in self.space.bodies if body not in self.bodies] + [self.space.static_body]
            if ids.tolist() != [body.id for body in self.bodies] + [body.id for body in others][: len(ids) - len(self.bodies)]:
                return None
            if any(body.velocity != (0, 0) or body.angular_velocity != 0 for body in others):
                return None
            write = _batch.BodyFields.VELOCITY | _batch.BodyFields.ANGULAR_VELOCITY
            write_layout = _batch.get_body_layout(write)
            records = np.zeros((len(ids), write_layout.float_stride), dtype=np.float64)  # (the static body's rows: at rest)
            written = _batch.Buffer()
            written.set_float_buf(records)  # (pymunk reads this array itself: it is filled in place each tick)
            return read & ~_batch.BodyFields.BODY_ID, layout, buffer, write, write_layout, records, written  # (ids checked: not read again)
        except Exception:  # noqa: BLE001 - an older or changed pymunk: the plain accessors
            return None

    def _read(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Positions, velocities and headings of the vehicles at this tick (read once a tick)."""
        if self._snapshot is not None and self._snapshot[0] == self.time:
            return self._snapshot[1:]
        if self._batch is None:
            positions = np.array([tuple(body.position) for body in self.bodies], dtype=np.float64).reshape(-1, 2)
            velocities = np.array([tuple(body.velocity) for body in self.bodies], dtype=np.float64).reshape(-1, 2)
            headings = np.array([body.angle for body in self.bodies], dtype=np.float64)
        else:
            read, layout, buffer = self._batch[:3]
            buffer.clear()  # (one buffer for every tick's read)
            _batch.get_space_bodies(self.space, read, buffer)
            records = np.frombuffer(memoryview(buffer.float_buf()), dtype=np.float64).reshape(-1, layout.float_stride)[: len(self.bodies)]
            at = lambda field, width: records[:, layout[field][0] : layout[field][0] + width]  # noqa: E731
            positions = at(_batch.BodyFields.POSITION, 2).copy()
            velocities = at(_batch.BodyFields.VELOCITY, 2).copy()
            headings = at(_batch.BodyFields.ANGLE, 1)[:, 0].copy()
        self._snapshot = (self.time, positions, velocities, headings)
        return positions, velocities, headings

    def cell_centres(self, cells: np.ndarray) -> np.ndarray:
        """``(N, 2)`` cells -> ``(N, 2)`` points ``(x, y)`` in metres."""
        cells = np.asarray(cells, dtype=np.float64)
        return (cells[:, ::-1] + 0.5) * self.config.cell_size

    # ------------------------------------------------------------------ building
    def _build_walls(self) -> list[pymunk.Shape]:
        s = self.config.cell_size
        height, width = self.grid.shape
        body = self.space.static_body
        shapes = []
        for row0, col0, row1, col1 in obstacle_rectangles(self.grid.obstacles):
            shapes.append(pymunk.Poly.create_box_bb(body, pymunk.BB(col0 * s, row0 * s, col1 * s, row1 * s)))
        thick = s  # the border: four boxes just outside the map
        for bb in (
            pymunk.BB(-thick, -thick, width * s + thick, 0.0),
            pymunk.BB(-thick, height * s, width * s + thick, height * s + thick),
            pymunk.BB(-thick, 0.0, 0.0, height * s),
            pymunk.BB(width * s, 0.0, width * s + thick, height * s),
        ):
            shapes.append(pymunk.Poly.create_box_bb(body, bb))
        for shape in shapes:
            shape.collision_type = WALL
            shape.friction = 0.5
            shape.elasticity = 0.0
        self.space.add(*shapes)
        return shapes

    def _build_vehicles(self, starts: np.ndarray) -> tuple[list[pymunk.Body], list[pymunk.Circle]]:
        vehicle = self.config.vehicle
        moment = pymunk.moment_for_circle(vehicle.mass, 0.0, vehicle.radius)
        bodies, shapes = [], []
        for x, y in self.cell_centres(starts):
            body = pymunk.Body(vehicle.mass, moment)
            body.position = (float(x), float(y))
            shape = pymunk.Circle(body, vehicle.radius)
            shape.collision_type = VEHICLE
            shape.friction = 0.5
            shape.elasticity = 0.0
            self.space.add(body, shape)
            bodies.append(body)
            shapes.append(shape)
        return bodies, shapes

    # ------------------------------------------------------------------ contacts
    def _record(self, arbiter: pymunk.Arbiter, kind: str) -> None:
        vehicles = tuple(sorted(self._vehicle_of[s] for s in arbiter.shapes if s in self._vehicle_of))
        points = arbiter.contact_point_set.points
        point = tuple(points[0].point_a) if points else (float("nan"), float("nan"))
        self.contacts.append(Contact(self.time, kind, vehicles, (float(point[0]), float(point[1]))))

    def _on_vehicle_vehicle(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data) -> None:
        self._record(arbiter, "vehicle-vehicle")

    def _on_vehicle_wall(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data) -> None:
        self._record(arbiter, "vehicle-wall")

    # ------------------------------------------------------------------ stepping
    def state(self) -> tuple[np.ndarray, np.ndarray]:
        """Positions and velocities, ``(N, 2)`` each, in metres and metres per second."""
        positions, velocities, _ = self._read()
        return positions.copy(), velocities.copy()

    def headings(self) -> np.ndarray:
        """Each body's heading, radians from the +x axis (the differential-drive model steers it)."""
        return self._read()[2].copy()

    def drive(self, speeds: np.ndarray, turn_rates: np.ndarray, headings: np.ndarray | None = None) -> None:
        """Differential drive for one ``dt``: each body moves at ``speeds[k]`` along its heading (``headings``, if
        given, are ``headings()``'s, read this tick) and turns at ``turn_rates[k]`` (the wheels hold it: no sideways
        motion); a contact still pushes within the step. (No force acts: ``step`` is the disc's.)"""
        headings = self.headings() if headings is None else headings
        vx, vy = speeds * np.cos(headings), speeds * np.sin(headings)
        if self._batch is None:
            for body, x, y, w in zip(self.bodies, vx.tolist(), vy.tolist(), turn_rates.tolist()):
                body.velocity = (x, y)
                body.angular_velocity = w
        else:
            write, layout, records, written = self._batch[3:]
            at = layout[_batch.BodyFields.VELOCITY][0]
            n = len(self.bodies)
            records[:n, at], records[:n, at + 1] = vx, vy
            records[:n, layout[_batch.BodyFields.ANGULAR_VELOCITY][0]] = turn_rates
            _batch.set_space_bodies(self.space, write, written)
        self.space.step(self.config.dt)
        self.time += self.config.dt

    def step(self, accelerations: np.ndarray) -> None:
        """Apply ``(N, 2)`` accelerations as forces for one ``dt`` and integrate."""
        mass = self.config.vehicle.mass
        for body, (ax, ay) in zip(self.bodies, accelerations.tolist()):
            body.force = (mass * ax, mass * ay)
        self.space.step(self.config.dt)
        self.time += self.config.dt
