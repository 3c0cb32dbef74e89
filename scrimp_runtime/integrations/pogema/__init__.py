"""POGEMA and pogema-toolbox: SCRIMP's planner inside POGEMA, and POGEMA's instances here (the ``pogema`` extra).

- ``ScrimpPolicy`` (``policy``): the team's policy in a POGEMA env, ``act(observations)`` and
  ``reset_states()`` as POGEMA's batch agents and the toolbox's algorithms have them, running ``Planner``
  (or plain PIBT: ``planner="pibt"``) from the env's map, positions and targets; ``global_state_env`` gives
  any env the observations it needs.
- ``conversions``: ``GridConfig`` and env state to ``GridMap``, ``Instance`` and task streams and back
  (``instance_from_env``, ``instance_from_grid_config``, ``grid_config_from_instance``, ``PogemaTasks``).
- ``toolbox``: ``register()`` makes "SCRIMP" an algorithm of pogema-toolbox's evaluation configs;
  ``evaluation_instances`` reads such a config's instances (``scrimp-eval --pogema``).

POGEMA pins numpy <= 1.26: ``scripts/setup_pogema.sh`` makes ``.venv-pogema`` with it and this project.
The modules import without POGEMA (its packages are imported where they are used); ``docs/pogema.md``
is the guide, with a POGEMA run and a toolbox run to copy.
"""

from .conversions import (PogemaError, PogemaTasks, check_grid_config, grid_config_from_instance, instance_from_env, instance_from_grid_config,
                          read_observations, unpad)
from .policy import PLANNERS, PolicySettings, ScrimpPolicy, global_state_env
from .toolbox import evaluation_instances, register

__all__ = ["PLANNERS", "PogemaError", "PogemaTasks", "PolicySettings", "ScrimpPolicy", "check_grid_config", "evaluation_instances",
           "global_state_env", "grid_config_from_instance", "instance_from_env", "instance_from_grid_config", "read_observations", "register",
           "unpad"]
