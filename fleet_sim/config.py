"""What a fleet simulation is made of: the vehicles, the run, the disturbances. Validated once, here."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from scrimp_runtime.errors import ScrimpError


MAX_SEED = 2**64 - 1  # the planner's keyed draws take the seed as one 64-bit word
# The physics step: contacts are missed above 50 ms; below 1 ms a 1200 s run takes over a million steps
# for nothing (the default, 20 ms, integrates the vehicles' 1 m/s^2 within a millimetre).
MIN_DT, MAX_DT = 1e-3, 0.05
EXECUTIONS = ("barrier", "adg")
MAX_TIME_LIMIT = 86400.0  # one simulated day: a lifelong run stops only at its time limit


class FleetSimError(ScrimpError):
    """A simulation that cannot be set up as asked (the message names the field and what is allowed)."""


def _positive(owner: str, name: str, value: object) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise FleetSimError(f"{owner}.{name} must be a finite number > 0, got {value!r}")


VEHICLE_MODELS = ("disc", "diff")


@dataclass(frozen=True)
class VehicleConfig:
    """One ground vehicle, 0.6 m across by default (a small warehouse robot), of one of two models:

    - ``disc``: a disc pushed by a force in any direction, within ``max_speed`` and ``max_acceleration``;
    - ``diff``: differential drive, a round robot that drives only along its heading: forward speed
      within ``max_speed`` (forward only), its change within ``max_acceleration``, turn rate within
      ``max_turn_rate`` and its change within ``max_turn_acceleration``. It takes a right-angle turn on a
      quarter circle through the turning cell when its next cell is cleared in time, else in place.
    """

    radius: float = 0.3  # m
    mass: float = 20.0  # kg
    max_speed: float = 1.0  # m/s
    max_acceleration: float = 1.0  # m/s^2, braking too
    model: str = "disc"
    max_turn_rate: float = 2.0  # rad/s (diff)
    max_turn_acceleration: float = 4.0  # rad/s^2 (diff)

    def __post_init__(self) -> None:
        for name in ("radius", "mass", "max_speed", "max_acceleration", "max_turn_rate", "max_turn_acceleration"):
            _positive("VehicleConfig", name, getattr(self, name))
        if self.model not in VEHICLE_MODELS:
            raise FleetSimError(f"VehicleConfig.model must be one of {', '.join(VEHICLE_MODELS)}, got {self.model!r}")


@dataclass(frozen=True)
class Stop:
    """Vehicle ``vehicle`` (its index) brakes at ``start`` seconds and stays stopped for ``duration``."""

    vehicle: int
    start: float
    duration: float

    def __post_init__(self) -> None:
        if isinstance(self.vehicle, bool) or not isinstance(self.vehicle, (int, np.integer)) or self.vehicle < 0:
            raise FleetSimError(f"Stop.vehicle must be a vehicle index >= 0, got {self.vehicle!r}")
        if not (isinstance(self.start, (int, float)) and math.isfinite(self.start) and self.start >= 0):
            raise FleetSimError(f"Stop.start must be a time >= 0 s, got {self.start!r}")
        _positive("Stop", "duration", self.duration)


@dataclass(frozen=True)
class Disturbances:
    """What validation runs throw at the vehicles; every draw comes from the run's seed.

    - ``speed_spread``: vehicle ``k``'s top speed is ``max_speed * (1 - speed_spread * u_k)``, u ~ U[0, 1).
    - ``actuator_noise``: each control step adds Gaussian noise of this standard deviation (a fraction of
      ``max_acceleration``) to the commanded acceleration, before the acceleration limit.
    - ``stops``: vehicles that brake to a standstill for a while (see ``Stop``); ``random_stops`` draws them,
      and ``random_pauses`` the pauses a fleet sees all day (a person in the aisle: a rate per second).
    - ``slow``: ``(vehicle, factor)`` pairs: that vehicle's top speed is ``factor`` of the others' (a weaker motor).
    """

    speed_spread: float = 0.0
    actuator_noise: float = 0.0
    stops: tuple[Stop, ...] = ()
    slow: tuple[tuple[int, float], ...] = ()

    def __post_init__(self) -> None:
        if not (isinstance(self.speed_spread, (int, float)) and 0.0 <= self.speed_spread < 1.0):
            raise FleetSimError(f"Disturbances.speed_spread must be in [0, 1), got {self.speed_spread!r}")
        if not (isinstance(self.actuator_noise, (int, float)) and 0.0 <= self.actuator_noise <= 1.0):
            raise FleetSimError(f"Disturbances.actuator_noise must be in [0, 1], got {self.actuator_noise!r}")
        for stop in self.stops:
            if not isinstance(stop, Stop):
                raise FleetSimError(f"Disturbances.stops must hold Stop entries, got {stop!r}")
        for entry in self.slow:
            ok = isinstance(entry, tuple) and len(entry) == 2 and isinstance(entry[0], (int, np.integer)) and not isinstance(entry[0], bool)
            if not ok or entry[0] < 0 or not (isinstance(entry[1], (int, float)) and 0.0 < entry[1] <= 1.0):
                raise FleetSimError(f"Disturbances.slow holds (vehicle >= 0, factor in (0, 1]) pairs, got {entry!r}")

    @staticmethod
    def random_pauses(rate: float, duration: float, num_vehicles: int, seed: int, until: float) -> tuple[Stop, ...]:
        """Pauses of ``duration`` seconds, each vehicle pausing at ``rate`` per second of ``[0, until)`` (a
        Poisson process, drawn from the seed; a pause does not begin while the vehicle is still paused)."""
        if not (isinstance(rate, (int, float)) and math.isfinite(rate) and rate >= 0):
            raise FleetSimError(f"random pauses: the rate must be >= 0 per second, got {rate!r}")
        if rate == 0:
            return ()
        _positive("random pauses", "duration", duration)
        rng = np.random.default_rng([int(seed), 0x9A05E])
        pauses = []
        for vehicle in range(num_vehicles):
            t = float(rng.exponential(1.0 / rate))
            while t < until:
                pauses.append(Stop(vehicle, t, float(duration)))
                t += float(duration) + float(rng.exponential(1.0 / rate))
        return tuple(pauses)

    @staticmethod
    def random_stops(count: int, num_vehicles: int, seed: int, window: float = 60.0, duration: float = 10.0) -> tuple[Stop, ...]:
        """``count`` distinct vehicles, each stopping once at a time drawn in ``[0, window)`` seconds."""
        if not isinstance(count, int) or not 0 <= count <= num_vehicles:
            raise FleetSimError(f"random stops: count must be in 0..{num_vehicles} (the vehicles), got {count!r}")
        rng = np.random.default_rng([int(seed), 0x5709])
        vehicles = rng.choice(num_vehicles, size=count, replace=False)
        starts = rng.uniform(0.0, window, size=count)
        return tuple(Stop(int(v), float(t), float(duration)) for v, t in zip(vehicles, starts))


# adg's window by vehicle model, chosen by benchmarks/fleet_motion.py (the warehouse, 20 seeds, and lifelong seed 0 for 600 s;
# the README's table): discs 3 (1.88x shorter than the barrier, 92% of the clean lifelong figure with a vehicle stopped
# 300 s; window 4: 2.04x but 75%); differential drive 4 (1.66x; window 3: 1.50x)
DEFAULT_WINDOW = {"disc": 3, "diff": 4}


@dataclass(frozen=True)
class SimConfig:
    """The run: geometry, integration, tolerances, limits.

    ``waypoint_tolerance`` and ``settle_speed`` say when a vehicle has reached a waypoint (and may be
    given the next one); ``clearance`` is the margin by which a cell must be free of every other
    vehicle's footprint before a vehicle enters it; ``min_step_interval`` is the shortest time between
    two planner steps (a step in which nobody moves still takes that long).
    """

    cell_size: float = 1.0  # m
    dt: float = 0.02  # s, physics and control step
    time_limit: float = 1200.0  # s of simulated time
    waypoint_tolerance: float = 0.05  # m
    settle_speed: float = 0.05  # m/s
    clearance: float = 0.02  # m
    min_step_interval: float = 0.25  # s
    velocity_time_constant: float = 0.15  # s, of the speed loop
    lifelong: bool = False  # a vehicle on its goal gets a new one
    execution: str = "adg"  # adg: decide ahead, enter cells in the plan's order (fleet_sim.flow); barrier: the planner steps when every vehicle has settled
    window: int | None = None  # adg: planner steps committed ahead of the slowest vehicle that is not stopped (None: DEFAULT_WINDOW)
    turn_speed: float = 0.2  # m/s, adg: the speed a vehicle takes a turn at (it drives straight runs at its top speed)
    vehicle: VehicleConfig = field(default_factory=VehicleConfig)
    disturbances: Disturbances = field(default_factory=Disturbances)

    def __post_init__(self) -> None:
        for name in ("cell_size", "dt", "time_limit", "waypoint_tolerance", "settle_speed", "min_step_interval", "velocity_time_constant"):
            _positive("SimConfig", name, getattr(self, name))
        if self.execution not in EXECUTIONS:
            raise FleetSimError(f"SimConfig.execution must be one of {', '.join(EXECUTIONS)}, got {self.execution!r}")
        if self.vehicle.model == "diff" and self.execution != "adg":
            raise FleetSimError("a differential-drive vehicle (VehicleConfig.model 'diff') runs with execution 'adg' only")
        if self.window is not None and (isinstance(self.window, bool) or not isinstance(self.window, (int, np.integer)) or self.window < 1):
            raise FleetSimError(f"SimConfig.window must be None or an integer >= 1 (planner steps ahead), got {self.window!r}")
        _positive("SimConfig", "turn_speed", self.turn_speed)
        if not (isinstance(self.clearance, (int, float)) and self.clearance >= 0):
            raise FleetSimError(f"SimConfig.clearance must be >= 0 m, got {self.clearance!r}")
        if not MIN_DT <= self.dt <= MAX_DT:
            raise FleetSimError(f"SimConfig.dt must be in {MIN_DT:g}..{MAX_DT:g} s (contacts are missed above; below, a run takes millions of steps), got {self.dt!r}")
        if self.time_limit > MAX_TIME_LIMIT:
            raise FleetSimError(f"SimConfig.time_limit must be at most {MAX_TIME_LIMIT:g} s (a simulated day), got {self.time_limit!r}")
        # the footprint, its tracking tolerance and the clearance must fit in one cell with room to spare:
        # a vehicle centred in a one-cell aisle then keeps a gap to both walls
        room = self.cell_size / 2 - self.vehicle.radius - self.waypoint_tolerance - self.clearance
        if room <= 0:
            raise FleetSimError(
                f"a vehicle of radius {self.vehicle.radius} m does not fit a {self.cell_size} m cell: radius + waypoint "
                f"tolerance + clearance must stay below half the cell ({self.cell_size / 2} m)"
            )

    @property
    def steps_ahead(self) -> int:
        """The adg window: ``window``, or when None the measured default of the vehicle model (``DEFAULT_WINDOW``)."""
        return int(self.window) if self.window is not None else DEFAULT_WINDOW[self.vehicle.model]

    @property
    def wall_gap(self) -> float:
        """The gap between a vehicle centred in its cell and the cell's edge, in metres."""
        return self.cell_size / 2 - self.vehicle.radius
