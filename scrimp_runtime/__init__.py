"""SCRIMP runtime: the grid world shared by training, evaluation and execution, and the deployment path.

numpy only (onnxruntime joins for model inference, zenoh for the fleet); never torch. Its layers, each
importing only those above it in this list (``tests/test_architecture.py`` holds them to it):

- ``errors``: the project's error classes; ``console``: what the command lines share (their
  ``ArgumentParser``);
- ``world``: maps, instances, distance fields, observations, joint-move rules, rewards, episodic
  buffer, metrics, keyed randomness;
- ``env``: the training environment (batched worlds with rewards and resets);
- ``planning``: the model contract, ``Planner`` and the settling of joint moves (beside ``env``, not
  on it);
- ``fleet``: the Zenoh agents, manager and their command lines, on ``planning``;
- ``integrations``: glue to other ecosystems, each behind its extra (``integrations.pogema``: POGEMA
  and pogema-toolbox), on ``planning``; nothing here imports them;
- ``evaluation`` (``scrimp-eval``), ``distributed`` (Ray helpers of ``--ray``) and ``cli``
  (``scrimp-world``) on top.

Everything a user needs is exported here: ``from scrimp_runtime import Planner, GridMap, ...``.
"""

from .world.distance import UNREACHABLE, DistanceCache
from .env.environment import EnvConfig, ScrimpEnv, VectorScrimpEnv
from .world.episodic_buffer import EpisodicBuffer, EpisodicBufferConfig
from .errors import ConflictError, InstanceError, MapFormatError, ScrimpError
from .world.grid import GridMap, builtin_map_names, load_map
from .world.metrics import EpisodeMetrics, EpisodeRecorder, summarize
from .world.observation import OBSERVATION_LAYOUT_VERSION, build_observations
from .world.rewards import RewardConfig, blocking_counts, extrinsic_rewards
from .world.rules import (
    ACTION_DELTAS,
    ACTION_NAMES,
    NUM_ACTIONS,
    JointMoveReport,
    check_joint_move,
    resolve_by_stopping,
    valid_action_mask,
)
from .world.scenario import Instance, load_instance, load_scenario, random_instance, random_instance_on
from .world.world import World
from .planning.model import Model, ModelError, load_model
from .planning.planner import AgentObservation, Decision, Planner, PlannerInputError, SolveResult
from .planning.tie_breaking import Conflict

__version__ = "0.1.0"

__all__ = [
    "AgentObservation",
    "Conflict",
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
