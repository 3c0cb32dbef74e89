"""pogema-toolbox: SCRIMP as an algorithm its evaluation configs can name, and those configs' instances.

``register()`` registers the algorithm ``"SCRIMP"`` with ``ToolboxRegistry`` (and the toolbox's own
environment under the names its examples use, ``"Environment"`` and ``"Pogema-v0"``, where nothing is
registered under them yet), so that an evaluation config can say::

    algorithms:
      SCRIMP:
        name: SCRIMP
        parallel_backend: sequential
      PIBT:
        name: SCRIMP
        planner: pibt        # plain PIBT through the same adapter
        parallel_backend: sequential

An algorithm's config takes the toolbox's fields (``num_process``, ``parallel_backend``, ``seed``, ...)
and ``PolicySettings``' (``planner``, ``model``, ``tie_break``, ``greedy``, ``threads``); any other key is
refused by name. Its preprocessing (on by default) is ``policy.global_state_env``, so the environment's
``observation_type`` may be any of POGEMA's. The functions registered are this module's, so the
toolbox's process and Dask backends find them in their workers (they must import this module).

``evaluation_instances(config)`` builds the instances of a config's ``environment`` section as the toolbox
does (its grid-search expansion, its environment with the registered maps, reset with the variant's seed)
for ``scrimp-eval --pogema``.
"""

from __future__ import annotations

from ...planning.planner import DEFAULT_TIE_BREAK
from .conversions import PogemaError, instance_from_env
from .policy import PolicySettings, ScrimpPolicy, global_state_env

ALGORITHM = "SCRIMP"
ENVIRONMENTS = ("Environment", "Pogema-v0")  # the names pogema-toolbox's own examples give its environment
_CONFIG = None


def require_toolbox():
    """``import pogema_toolbox``, or a ``PogemaError`` saying how to install it."""
    try:
        import pogema_toolbox
    except ImportError:
        raise PogemaError("pogema-toolbox is not installed: pip install 'scrimp[pogema]' (POGEMA pins numpy <= 1.26:"
                          " scripts/setup_pogema.sh makes a separate .venv-pogema)") from None
    return pogema_toolbox


def register(environments: tuple[str, ...] = ENVIRONMENTS) -> None:
    """Register the algorithm "SCRIMP" with pogema-toolbox, and its environment under ``environments`` where
    those names are free."""
    from pogema_toolbox.create_env import Environment, create_env_base
    from pogema_toolbox.registry import ToolboxRegistry

    registered = ToolboxRegistry.get_state()  # (sets the registry's logger up, which registering again warns through)
    ToolboxRegistry.register_algorithm(ALGORITHM, make_algorithm, algorithm_config, preprocess)
    for name in environments:
        if name not in registered["envs"]:
            ToolboxRegistry.register_env(name, create_env_base, Environment)


def register_maps(named: dict[str, str]) -> None:
    """Register named map texts (``.`` free, ``#`` blocked) with the toolbox, for ``map_name`` in configs."""
    from pogema_toolbox.registry import ToolboxRegistry

    ToolboxRegistry.get_state()  # (sets the registry's logger up, which registering a known name warns through)
    ToolboxRegistry.register_maps(named)


def algorithm_config(**fields):
    """The toolbox's config of the algorithm (an ``AlgoBase`` with ``PolicySettings``' fields; unknown keys refused)."""
    global _CONFIG
    if _CONFIG is None:
        from typing import Optional

        from pogema_toolbox.algorithm_config import AlgoBase
        from pydantic import Extra
        from typing_extensions import Literal

        class ScrimpAlgorithmConfig(AlgoBase, extra=Extra.forbid):
            name: Literal["SCRIMP"] = ALGORITHM
            planner: str = "scrimp"
            model: Optional[str] = None
            tie_break: str = DEFAULT_TIE_BREAK
            greedy: bool = False
            threads: int = 1
            device: str = "cpu"
            preprocessing: Optional[str] = "global_state_env"

        ScrimpAlgorithmConfig.update_forward_refs(Optional=Optional, Literal=Literal)  # (this module's annotations are strings)
        _CONFIG = ScrimpAlgorithmConfig
    return _CONFIG(**fields)


def make_algorithm(config) -> ScrimpPolicy:
    """The policy a toolbox config asks for."""
    return ScrimpPolicy(PolicySettings(planner=config.planner, model=config.model, seed=int(config.seed or 0), tie_break=config.tie_break,
                                       greedy=config.greedy, threads=config.threads))


def preprocess(env, config):
    """The toolbox's preprocessing of an environment for the algorithm: ``global_state_env``."""
    return global_state_env(env)


def evaluation_instances(config: dict) -> list[tuple[str, object]]:
    """``(case label, Instance)`` for every variant of ``config``'s environment section (``config`` may be a
    whole evaluation config or the section alone), built as pogema-toolbox builds them; the label names the
    variant's grid-search values except the seed ("" when it has none). Maps named by ``map_name`` must be registered
    (``ToolboxRegistry.register_maps``)."""
    from pogema_toolbox.config_variant_generator import generate_variants
    from pogema_toolbox.create_env import Environment, create_env_base

    if not isinstance(config, dict):
        raise PogemaError(f"an evaluation config is a mapping (its environment section: GridConfig fields), got {type(config).__name__}")
    section = config.get("environment", config)
    if not isinstance(section, dict):
        raise PogemaError("an evaluation config's environment section is a mapping of GridConfig fields")
    out = []
    for changes, variant in generate_variants(section):
        try:
            env_config = Environment(**variant)
        except (ValueError, TypeError) as error:  # (pydantic's ValidationError is a ValueError)
            raise PogemaError(f"POGEMA refuses the environment {variant}: {error}") from None
        env = create_env_base(env_config)
        env.reset(seed=env.grid_config.seed)  # (as the toolbox's run_episode does)
        label = ", ".join(f"{path[-1]}={value}" for path, value in changes.items() if path[-1] != "seed")
        out.append((label, instance_from_env(env)))
    if not out:
        raise PogemaError("the evaluation config's environment section has no variant")
    return out


__all__ = ["ALGORITHM", "algorithm_config", "evaluation_instances", "make_algorithm", "preprocess", "register", "register_maps", "require_toolbox"]
