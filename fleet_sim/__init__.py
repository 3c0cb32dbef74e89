"""fleet_sim: pymunk continuous-dynamics validation of SCRIMP plans on ground vehicles.

>>> from scrimp_runtime import GridMap
>>> from fleet_sim import FleetSim, InProcessPlanner, SimConfig
>>> grid = GridMap.builtin("empty-10")
>>> starts, goals = [(0, 0), (9, 9)], [(9, 9), (0, 0)]          # (row, col): two vehicles swap corners
>>> report = FleetSim(grid, starts, goals, InProcessPlanner(grid, seed=0), SimConfig(), seed=0).run()
>>> report.validation_passed, report.contacts_vehicle_vehicle
(True, 0)

``fleet-sim run`` (also ``python -m fleet_sim``) is the command line. How the planner's grid steps and
the vehicles' continuous motion agree, and why that is safe, is written in ``fleet_sim.sim``.
"""

from .config import Disturbances, FleetSimError, SimConfig, Stop, VehicleConfig
from .execution import Dispatch, dispatch
from .physics import Contact, PhysicsWorld, obstacle_rectangles
from .planners import InProcessPlanner, PlannerBackend, RecordingPlanner, ReplayPlanner
from .sim import FleetSim, Frame, SimReport

__all__ = [
    "Contact",
    "Disturbances",
    "Dispatch",
    "FleetSim",
    "FleetSimError",
    "Frame",
    "InProcessPlanner",
    "PhysicsWorld",
    "PlannerBackend",
    "RecordingPlanner",
    "ReplayPlanner",
    "SimConfig",
    "SimReport",
    "Stop",
    "VehicleConfig",
    "dispatch",
    "obstacle_rectangles",
]
