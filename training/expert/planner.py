"""``plan``: the centralized expert's one entry point.

CBS (or ECBS when ``suboptimality > 1``) searches until it finds a conflict-free joint plan or its time
limit passes; then, when ``fallback`` is on, PIBT plans instead (and LaCAM, when ``lacam_time_limit``
is set and PIBT does not reach every goal). Whatever produced it, the plan is
checked step by step against the world's rules before it is returned, with its outcome: solved, timed
out, gave up, or unsolvable (only with a proof: an agent farther from its goal than the horizon, a
search that ran out of nodes within the horizon, or LaCAM having explored every configuration; then
LaCAM is not run, but PIBT still makes the partial plan).
"""

from __future__ import annotations

import time

import numpy as np

from scrimp_runtime.world.distance import DistanceCache
from scrimp_runtime.errors import ScrimpError
from scrimp_runtime.world.grid import GridMap
from scrimp_runtime.world.scenario import Instance
from scrimp_runtime.planning.pibt import run_pibt

from .cbs import ConflictBasedSearch, SearchOutcome
from .config import ExpertConfig, ExpertResult
from .conflicts import padded_paths
from .lacam import lacam
from .problem import Problem, SearchTimeout
from .validate import actions_from_paths, plan_costs, validate_plan

_DEFAULT = ExpertConfig()


def plan(
    grid: GridMap,
    starts: np.ndarray,
    goals: np.ndarray,
    config: ExpertConfig = _DEFAULT,
    distances: DistanceCache | None = None,
) -> ExpertResult:
    """Plan a joint solution taking every agent from ``starts`` to ``goals`` (both ``(N, 2)`` (row, col)).

    ``starts`` may be any state of an episode (agents already on their goal included), which is what
    DAgger relabelling needs. ``distances`` may be a ``DistanceCache`` of ``grid`` shared between calls
    (the BFS fields of the goals are then computed once). Raises ``ScrimpError`` on a bad config or
    instance, and ``ExpertPlanError`` (an ``AssertionError``) if a plan broke the rules (a bug).
    """
    began = time.perf_counter()
    if not isinstance(config, ExpertConfig):
        raise ScrimpError(f"config must be an ExpertConfig, got {type(config).__name__}")
    if not isinstance(grid, GridMap):
        raise ScrimpError(f"grid must be a GridMap, got {type(grid).__name__}")
    instance = Instance(grid, starts, goals)  # validates every agent (InstanceError is a ScrimpError)
    if distances is None:
        distances = DistanceCache(grid)
    elif distances.grid != grid:
        raise ScrimpError("the distance cache belongs to another map")
    problem = Problem(grid, instance.starts, instance.goals, distances)

    expanded = generated = None
    reason = None
    proved = timed_out = False  # a proof that no plan within the horizon exists; a time limit cut a search short
    if problem.num_agents:
        lengths = distances.distances(instance.goals, instance.starts)  # finite: Instance checked reachability
        if lengths.max() > config.max_steps:
            agent = int(np.argmax(lengths > config.max_steps))
            reason = f"agent {agent} is {int(lengths[agent])} steps from its goal, beyond the horizon of {config.max_steps} steps"
            proved = True
    if config.solver == "cbs":
        name = "cbs" if config.suboptimality == 1.0 else "ecbs"
        if problem.num_agents == 0:
            return _result(problem, instance, np.zeros((1, 0), dtype=np.int64), name, began, 0, 0, None, "solved")
        if not proved:
            problem.deadline = began + config.time_limit
            search = ConflictBasedSearch(problem, config.max_steps, config.suboptimality)
            try:
                outcome = search.solve()
            except SearchTimeout:
                timed_out = True
                outcome = SearchOutcome(
                    None, search.expanded, search.generated,
                    f"{name} reached its time limit of {config.time_limit:g} s after {search.expanded} expansions",
                )
            expanded, generated = outcome.expanded, outcome.generated
            if outcome.paths is not None:
                ids = padded_paths(outcome.paths).T  # (T + 1, N)
                return _result(problem, instance, ids, name, began, expanded, generated, None, "solved")
            reason = outcome.reason
            proved = not timed_out  # the search ends without a plan only when none within the horizon exists
        if not config.fallback:
            ids = problem.starts[None, :]
            return _result(problem, instance, ids, name, began, expanded, generated, reason, _unsolved(proved, timed_out))
    problem.deadline = float("inf")
    ids, solved = run_pibt(problem.distances, problem.start_cells, problem.goal_cells, config.max_steps, config.seed)
    if not solved:
        why = f"pibt did not bring every agent to its goal within {config.max_steps} steps"
        reason = why if reason is None else f"{reason}; {why}"
    if not solved and config.lacam_time_limit > 0 and not proved:
        found, verdict, why = lacam(problem, config.max_steps, config.seed, time.perf_counter() + config.lacam_time_limit)
        if found is not None:
            return _result(problem, instance, found, "lacam", began, expanded, generated, reason, "solved")
        reason = f"{reason}; {why}"
        proved = verdict == "unsolvable"
        timed_out = timed_out or verdict == "timed out"
    return _result(problem, instance, ids, "pibt", began, expanded, generated, reason, _unsolved(proved, timed_out))


def _unsolved(proved: bool, timed_out: bool) -> str:
    """The outcome of a plan that does not solve the instance: a proof beats a time limit beats nothing."""
    return "unsolvable" if proved else "timed out" if timed_out else "gave up"


def _result(problem: Problem, instance: Instance, ids: np.ndarray, solver: str, began: float, expanded, generated, reason, unsolved: str) -> ExpertResult:
    """The checked result of the plan ``ids``; ``unsolved`` is its outcome if it does not solve the instance."""
    paths = problem.cells_of(ids)  # (T + 1, N, 2)
    if not np.array_equal(paths[0], instance.starts):
        raise AssertionError(f"expert bug: the {solver} plan does not begin at the starts")
    actions = actions_from_paths(paths)
    validate_plan(instance.grid, paths, actions, solver)
    sum_of_costs, makespan = plan_costs(paths, instance.goals)
    solved = bool(np.array_equal(paths[-1], instance.goals))
    if solved and unsolved == "unsolvable":
        raise AssertionError(f"expert bug: the {solver} plan solves an instance proved unsolvable ({reason})")
    return ExpertResult(
        actions=actions,
        paths=paths,
        solved=solved,
        solver=solver,
        seconds=time.perf_counter() - began,
        sum_of_costs=sum_of_costs,
        makespan=makespan,
        expanded=expanded,
        generated=generated,
        fallback_reason=reason,
        outcome="solved" if solved else unsolved,
    )
