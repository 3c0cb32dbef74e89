"""SCRIMP runtime: the grid world, observations and rules shared by training, evaluation and execution.

numpy only (onnxruntime joins for model inference); never torch.
"""

from .distance import UNREACHABLE, DistanceCache
from .env import EnvConfig, ScrimpEnv, VectorScrimpEnv
from .episodic_buffer import EpisodicBuffer, EpisodicBufferConfig
from .errors import ConflictError, InstanceError, MapFormatError, ScrimpError
from .grid import GridMap, builtin_map_names, load_map
from .metrics import EpisodeMetrics, EpisodeRecorder, summarize
from .observation import OBSERVATION_LAYOUT_VERSION, build_observations
from .rewards import RewardConfig, blocking_counts, extrinsic_rewards
from .rules import (
    ACTION_DELTAS,
    ACTION_NAMES,
    NUM_ACTIONS,
    JointMoveReport,
    check_joint_move,
    resolve_by_stopping,
    valid_action_mask,
)
from .scenario import Instance, load_instance, load_scenario, random_instance, random_instance_on
from .world import World
from .model import Model, ModelError, load_model
from .planner import AgentObservation, Decision, Planner, PlannerInputError, SolveResult

__version__ = "0.1.0"

__all__ = [
    "AgentObservation",
    "Decision",
    "Model",
    "ModelError",
    "Planner",
    "PlannerInputError",
    "SolveResult",
    "load_model",
    "ACTION_DELTAS",
    "ACTION_NAMES",
    "NUM_ACTIONS",
    "OBSERVATION_LAYOUT_VERSION",
    "UNREACHABLE",
    "ConflictError",
    "DistanceCache",
    "EnvConfig",
    "EpisodeMetrics",
    "EpisodeRecorder",
    "EpisodicBuffer",
    "EpisodicBufferConfig",
    "GridMap",
    "Instance",
    "InstanceError",
    "JointMoveReport",
    "MapFormatError",
    "RewardConfig",
    "ScrimpEnv",
    "ScrimpError",
    "VectorScrimpEnv",
    "World",
    "blocking_counts",
    "build_observations",
    "builtin_map_names",
    "check_joint_move",
    "extrinsic_rewards",
    "load_instance",
    "load_map",
    "load_scenario",
    "random_instance",
    "random_instance_on",
    "resolve_by_stopping",
    "summarize",
    "valid_action_mask",
]
