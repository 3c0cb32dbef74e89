"""scrimp-eval: run a model package through ``Planner.solve`` on seeded instance sets and report.

    scrimp-eval --paper --episodes 100 --workers 2 --out results/   # the paper's grid of cases
    scrimp-eval --case 8/10/0.3 --case 32/30/0.3 --model path/to/model --expert
    scrimp-eval --map warehouse --agents 16,32 --episodes 20        # random starts and goals on a built-in map or a .map file
    scrimp-world instance --map warehouse --agents 32 --out wh      # a MovingAI pair: wh.map and wh.scen
    scrimp-eval --map wh.map --scen wh.scen --agents 16,32          # the first 16 and 32 agents of the scenario
    scrimp-eval --paper --ray HEAD:6379 --out results/             # the episodes on a Ray cluster
    scrimp-eval --pogema config.yaml                               # POGEMA's instances (in .venv-pogema)

Every case is ``agents/side/density``; its instances are ``random_instance(seed + i, ...)`` with a
seed derived from the case, so a set regenerates bit-identically (``--write-instances DIR`` writes
them as ``.map`` + ``.scen``). ``--map`` with ``--agents`` draws ``--episodes`` instances per team
size on that map the same way (``random_instance_on``), or with ``--scen`` takes the scenario's first
agents. Progress goes to stderr: one line redrawn in place on a terminal, one line per finished case
in a log file. Reported per case: EL, MR, CO, SR with standard deviations (docs/method.md),
ISR, sum of costs, makespan and planning time per step; as JSON, a markdown table shaped like the
paper's, and a PNG of SR per case (when matplotlib is installed). ``--expert`` adds the centralized
planner on the same instances as a reference row (``--reference NAME`` any installed reference
planner: the entry-point group ``scrimp.reference_planners``); a reference row also says how its
unsolved instances ended (timed out, gave up, or proved unsolvable: counts below the table, each
instance's index, seed and reason in the JSON). The row "pibt" is always there (unless
``--no-baseline``): plain PIBT that orders each agent's moves by distance to its goal alone, no
learning, the floor a learned policy must beat.

``--pogema CONFIG`` reads the instances of a pogema-toolbox evaluation config as the toolbox builds them
(``integrations.pogema.evaluation_instances``), each played for its ``max_episode_steps``, and its rows
add the same episodes in POGEMA's metric definitions (``world.metrics.pogema_metrics``).

``--workers N`` runs the episodes in N processes, ``--ray [ADDRESS]`` on Ray actors (a local instance,
or the cluster at ADDRESS); each worker is initialised once per method, and the results come in the
order of the instances, so every way gives the same rows (timings aside).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .console import ArgumentParser
from .distributed import FunctionActor, actor_count, cluster_nodes, connect, ordered_map, remote_class
from .errors import ScrimpError
from .world.grid import builtin_map_names, load_map, read_text_file
from .world.keyed_random import keyed_hash
from .world.metrics import COLUMNS, EpisodeMetrics, path_metrics, summarize, summarize_pogema
from .planning.pibt import CANDIDATE_ORDERS, DEFAULT_CANDIDATE_ORDER, SHIELD_PRIORITIES
from .planning.planner import DEFAULT_TIE_BREAK, SETTLE_MODES
from .planning.tie_breaking import holds_goals
from .world.scenario import Instance, load_scenario, random_instance, random_instance_on

PAPER_TEAMS = ((8, 10), (16, 20), (32, 30), (64, 40), (128, 40), (256, 40))
PAPER_DENSITIES = (0.0, 0.15, 0.3)
MAX_STEPS = 256


@dataclass(frozen=True)
class Case:
    agents: int
    side: int
    density: float
    label: str = ""
    pogema: bool = False  # POGEMA's instances (--pogema): the rows report POGEMA's metric definitions too

    @property
    def name(self) -> str:
        return self.label or f"{self.agents} agents / {self.side}x{self.side} / {int(round(self.density * 100))}%"

    def seed(self, base: int) -> int:
        return int(keyed_hash(base, self.agents, self.side, int(round(self.density * 1000)))[0] >> np.uint64(2))

    def instances(self, episodes: int, base_seed: int) -> list[Instance]:
        first = self.seed(base_seed)
        return [random_instance(first + i, self.agents, self.side, self.density) for i in range(episodes)]


def parse_case(text: str) -> Case:
    """``AGENTS/SIDE/DENSITY``, for example 8/10/0.3; the error names the field that is wrong."""
    parts = text.split("/")
    if len(parts) != 3:
        raise ScrimpError(f"a case is AGENTS/SIDE/DENSITY, for example 8/10/0.3; got {text!r}")
    what = f"case {text!r}"
    return Case(_case_field(what, "number of agents", parts[0], int, 1), _case_field(what, "side", parts[1], int, 2),
                _case_field(what, "density", parts[2], float))


def _case_field(what: str, field: str, raw: str, kind: type, least: int | None = None):
    """Field ``field`` of a case (``what`` names it in the error): an integer >= ``least``, or (``kind`` float) a
    density in [0, 1)."""
    try:
        value = kind(raw)
    except ValueError:
        value = None
    if kind is float:
        if value is None or not 0.0 <= value < 1.0:  # (nan fails the range check too)
            raise ScrimpError(f"{what}: the {field} must be a fraction in [0, 1) (0.3 for 30% obstacles), got {raw!r}")
    elif value is None or value < least:
        raise ScrimpError(f"{what}: the {field} must be >= {least} (an integer), got {raw!r}")
    return value


def paper_cases() -> list[Case]:
    return [Case(n, side, d) for n, side in PAPER_TEAMS for d in PAPER_DENSITIES]


# ------------------------------------------------------------------------------------------ running
_WORKER: dict = {}


def _init_worker(model_path, tie_break: str, greedy: bool, seed: int, hold_goals: bool | None = None, shield_priority: str | None = None,
                 candidate_order: str | None = None) -> None:
    from .planning.model import load_model

    _WORKER.update(model=load_model(model_path, threads=1), tie_break=tie_break, greedy=greedy, seed=seed, hold_goals=hold_goals,
                   shield_priority=shield_priority, candidate_order=candidate_order)  # None: the settling mode's own


def _worker_planner(instance: Instance):
    """This worker's ``Planner`` (its model and settings, ``_init_worker``'s) on ``instance``'s map."""
    from .planning.planner import Planner

    return Planner(instance.grid, _WORKER["model"], seed=_WORKER["seed"], greedy=_WORKER["greedy"], tie_break=_WORKER["tie_break"],
                   hold_goals=_WORKER["hold_goals"], shield_priority=_WORKER["shield_priority"], candidate_order=_WORKER["candidate_order"])


def _run_planner(instance: Instance) -> tuple[EpisodeMetrics, float]:
    result = _worker_planner(instance).solve(instance.starts, instance.goals, max_steps=instance.max_steps or MAX_STEPS)
    return result.metrics, result.seconds_per_step


# Reference planners: rows computed on the same instances by planners that are not the model. They
# plug in through the entry-point group below: ``solve(instance, max_steps) -> (paths, solved)`` with
# ``paths (T + 1, N, 2)`` the cells after each step (``paths[0]`` the starts) and ``solved`` whether the
# planner found a solution, or ``(paths, solved, outcome, reason)`` with ``outcome`` one of ``OUTCOMES``
# and ``reason`` a sentence (or None) saying what stopped it. "unsolvable" means the planner proved that
# no plan of at most ``max_steps`` steps exists; a planner that says nothing more "gave up". The
# project's centralized expert registers itself as "expert" (pyproject); the runtime never imports the trainer.
REFERENCE_GROUP = "scrimp.reference_planners"
OUTCOMES = ("solved", "timed out", "unsolvable", "gave up")
_OUTCOME_WORDS = {"unsolvable": "proved unsolvable"}
_OUTCOME_MEANINGS = {"timed out": "the planner's time limit ran out (a plan may exist)",
                     "gave up": "the planner stopped without a plan and without a proof that none exists",
                     "unsolvable": "no plan within the step limit exists"}


def outcome_summary(counts: dict) -> str:
    """``counts`` by outcome in words, for example "93 solved, 5 timed out, 2 proved unsolvable"."""
    return ", ".join(f"{counts[name]} {_OUTCOME_WORDS.get(name, name)}" for name in OUTCOMES if counts.get(name)) or "none"


def reference_planners() -> dict:
    """The installed reference planners by name (entry points of ``REFERENCE_GROUP``)."""
    from importlib.metadata import entry_points

    return {entry.name: entry for entry in entry_points(group=REFERENCE_GROUP)}


def load_reference(name: str):
    available = reference_planners()
    if name not in available:
        known = ", ".join(sorted(available)) or "none"
        hint = " (the expert comes with the training package: pip install 'scrimp[train]')" if name == "expert" else ""
        raise ScrimpError(f"no reference planner {name!r} is installed{hint}; installed: {known}")
    try:
        return available[name].load()
    except ImportError as error:
        raise ScrimpError(f"reference planner {name!r} cannot be imported: {error}") from None


def _run_reference(instance: Instance) -> tuple[EpisodeMetrics, float, tuple[str, str | None]]:
    solve = _WORKER["reference"]
    max_steps = instance.max_steps or MAX_STEPS
    started = time.perf_counter()
    answer = tuple(solve(instance, max_steps))
    seconds = time.perf_counter() - started
    if len(answer) not in (2, 4):
        raise ScrimpError(f"a reference planner returns (paths, solved) or (paths, solved, outcome, reason), got {len(answer)} items")
    paths, solved = answer[:2]
    outcome, reason = answer[2:] if len(answer) == 4 else ("solved" if solved else "gave up", None)
    if outcome not in OUTCOMES or (outcome == "solved") != bool(solved):
        raise ScrimpError(f"a reference planner's outcome is one of {', '.join(OUTCOMES)}, 'solved' exactly when solved; got {outcome!r} with solved={solved}")
    metrics = path_metrics(paths, instance.goals)
    if not solved:  # the planner gave up: no solution, as the paper counts ODrM*'s time-outs
        metrics = dataclasses.replace(metrics, episode_length=max_steps, solved=False, collision_rate=0.0)
    return metrics, seconds / max(1, len(paths) - 1), (outcome, reason)


def _outcomes(instances: list[Instance], outcomes: list[tuple[str, str | None]]) -> dict:
    """A reference row's counts by outcome and, per unsolved instance, its index, seed, outcome and reason."""
    counts = dict.fromkeys(OUTCOMES, 0)
    unsolved = []
    for index, (instance, (outcome, reason)) in enumerate(zip(instances, outcomes)):
        counts[outcome] += 1
        if outcome != "solved":
            unsolved.append({"index": index, "seed": instance.seed, "outcome": outcome, "reason": reason})
    return {"outcomes": counts, "unsolved": unsolved}


def _init_reference(name: str) -> None:
    _WORKER.update(reference=load_reference(name))


def evaluate_cases(
    cases: list[tuple[Case, list[Instance]]],
    model_path,
    *,
    workers: int | None = None,
    tie_break: str = DEFAULT_TIE_BREAK,
    greedy: bool = False,
    seed: int = 0,
    hold_goals: bool | None = None,
    shield_priority: str | None = None,
    candidate_order: str | None = None,
    expert: bool = False,
    references: tuple[str, ...] = (),
    progress: bool = True,
    ray_address: str | None = None,
) -> list[dict]:
    """Run every instance of every case; returns one summary dict per case and method.

    The methods are SCRIMP (the model) and then each reference planner named in ``references``
    (``expert=True`` adds "expert"). ``workers`` processes run the episodes (default 1), or with
    ``ray_address`` (``distributed.connect``'s: "local", "auto", "HOST:PORT", "ray://HOST:PORT") that
    many Ray actors (default: one per CPU of the cluster); the rows are the same every way.
    ``hold_goals`` is ``Planner``'s (None: the settling mode's default), and so is ``shield_priority`` (None: its default).
    """
    references = tuple(references) + (("expert",) if expert and "expert" not in references else ())
    for name in references:
        load_reference(name)  # a missing reference fails before any episode runs
    if ray_address is not None and model_path is not None:
        model_path = Path(model_path).absolute()  # the actors do not share this process's working folder
    tasks = [(k, instance) for k, (_, instances) in enumerate(cases) for instance in instances]
    methods = [("SCRIMP", _run_planner, _init_worker, (model_path, tie_break, greedy, seed, hold_goals, shield_priority, candidate_order))]
    methods += [(name, _run_reference, _init_reference, (name,)) for name in references]
    rows: list[dict] = []
    for results, (method, runner, _, _) in zip(_run_methods(methods, tasks, [c.name for c, _ in cases], workers, ray_address, progress), methods):  # (the run first: it ends, closing Ray, when the methods do)
        rows += _rows(method, runner, cases, results)
    return rows


def _run_methods(methods: list[tuple], tasks: list[tuple[int, Instance]], case_names: list[str], workers: int | None, ray_address: str | None,
                 progress: bool):
    """For each ``(method, runner, initializer, initargs)`` in turn: its results by case index (``tasks``: ``(case index,
    instance)``, each case's together), in the order of the instances, from ``workers`` processes or Ray actors."""
    with connect(ray_address, num_cpus=workers) if ray_address is not None else nullcontext():
        if ray_address is not None:
            workers = min(actor_count(workers), len(tasks))
            print(f"scrimp-eval: running on Ray: {workers} actor(s) on {cluster_nodes()} node(s)", file=sys.stderr)
        for method, runner, initializer, initargs in methods:
            results: dict[int, list] = {k: [] for k in range(len(case_names))}
            outcomes = _run(runner, initializer, initargs, [t[1] for t in tasks], workers or 1, ray_address is not None, progress)
            for done, outcome in enumerate(outcomes, start=1):
                case = tasks[done - 1][0]
                results[case].append(outcome)
                finished = done == len(tasks) or tasks[done][0] != case
                _progress(progress, method, done, len(tasks), case_names[case] if finished else None)
            yield results
    if _on_terminal(progress):
        print(file=sys.stderr)


def _run(runner, initializer, initargs, instances: list[Instance], workers: int, ray: bool, progress: bool):
    """``runner`` on every instance, the results in their order: here, in ``workers`` processes or on as many Ray actors.

    Every worker runs ``initializer(*initargs)`` once first. A Ray actor that dies is replaced and its episode run again.
    """
    if ray:
        actor = remote_class(FunctionActor)

        def replaced(index: int, error: Exception) -> None:
            start = "\n" if _on_terminal(progress) else ""  # (below the progress line)
            print(f"{start}scrimp-eval: a Ray actor died ({type(error).__name__}) on episode {index + 1} of {len(instances)};"
                  " replaced it and running that episode again", file=sys.stderr)

        def make_actor():
            return actor.remote(initializer, initargs, runner)

        yield from ordered_map(make_actor, "run", instances, workers, on_replace=replaced)
    elif workers > 1:
        with ProcessPoolExecutor(workers, initializer=initializer, initargs=initargs) as pool:
            yield from pool.map(runner, instances, chunksize=1)
    else:
        initializer(*initargs)
        yield from map(runner, instances)


def _rows(method: str, runner, cases: list[tuple[Case, list[Instance]]], results: dict[int, list]) -> list[dict]:
    """One summary row per case of ``method``'s episode results."""
    rows = []
    for k, (case, instances) in enumerate(cases):
        metrics = [r[0] for r in results[k]]
        times = [r[1] for r in results[k]]
        row = ({"method": method, "case": case.name, "agents": case.agents, "side": case.side, "density": case.density}
               | summarize(metrics) | {"seconds_per_step": float(np.mean(times))})
        if runner is _run_reference:
            row |= _outcomes(instances, [r[2] for r in results[k]])
        if case.pogema:
            row["pogema"] = summarize_pogema(metrics)
        rows.append(row)
    return rows


def _on_terminal(progress: bool) -> bool:
    """Whether the progress is one line redrawn in place: stderr is a terminal (not a log file)."""
    return progress and sys.stderr.isatty()


def _progress(enabled: bool, method: str, done: int, total: int, finished_case: str | None) -> None:
    """``done`` of ``total`` episodes: on a terminal one line redrawn in place; in a log file one line per finished case."""
    if _on_terminal(enabled):
        print(f"\r{method}: {done}/{total} episodes", end="", file=sys.stderr, flush=True)
    elif enabled and finished_case is not None:
        print(f"{method}: {finished_case} done ({done}/{total} episodes)", file=sys.stderr, flush=True)


# ------------------------------------------------------------------------------------------ lifelong
LIFELONG_FAMILIES = ("warehouse", "maze", "random", "city", "rooms")  # world.families' maps, and the paper's random worlds


@dataclass(frozen=True)
class LifelongCase:
    """A lifelong instance set: ``agents`` on maps of ``family`` (``side x side``; ``density`` for "random"),
    a new map per instance; each instance's seed keys its map, its starts and its task stream."""

    family: str
    side: int
    agents: int
    density: float = 0.2

    @property
    def name(self) -> str:
        world = f"{self.side}x{self.side}" + (f" {int(round(self.density * 100))}%" if self.family == "random" else "")
        return f"{self.family} {world} / {self.agents} agents"

    def seed(self, base: int) -> int:
        code = LIFELONG_FAMILIES.index(self.family)
        return int(keyed_hash(base, 0x11FE, code, self.side, self.agents, int(round(self.density * 1000)))[0] >> np.uint64(34))  # < 2**30

    def instances(self, episodes: int, base_seed: int) -> list[Instance]:
        """The set's instances: their goals are the first tasks, ``Instance.seed`` keys the task streams after them."""
        from .world.families import family_map

        first, out = self.seed(base_seed), []
        for i in range(episodes):
            seed = first + i
            grid = random_instance(seed, 2, self.side, self.density).grid if self.family == "random" else family_map(self.family, self.side, seed)
            placed = random_instance_on(grid, self.agents, seed)  # its goals are the first tasks (distinct), then the stream's
            out.append(Instance(grid, placed.starts, placed.goals, name=f"{self.name} #{i}", seed=seed))
        return out


def lifelong_cases() -> list[LifelongCase]:
    """The default lifelong sets: a warehouse of one-cell aisles with 64, 128 and 192 agents, mazes, random worlds, rooms, a city."""
    return [LifelongCase("warehouse", 40, 64), LifelongCase("warehouse", 40, 128), LifelongCase("warehouse", 40, 192),
            LifelongCase("maze", 21, 32), LifelongCase("maze", 21, 64), LifelongCase("random", 20, 64, 0.2),
            LifelongCase("rooms", 32, 96), LifelongCase("city", 64, 256)]


def parse_lifelong_case(text: str) -> LifelongCase:
    """``FAMILY/SIDE/AGENTS`` or ``random/SIDE/AGENTS/DENSITY``, for example warehouse/40/128; the error names
    the field that is wrong."""
    parts = text.split("/")
    if len(parts) not in (3, 4) or (len(parts) == 4) != (parts[0] == "random"):
        raise ScrimpError(f"a lifelong case is FAMILY/SIDE/AGENTS (random/SIDE/AGENTS/DENSITY), for example warehouse/40/128; got {text!r}")
    if parts[0] not in LIFELONG_FAMILIES:
        raise ScrimpError(f"lifelong case {text!r}: the family must be one of {', '.join(LIFELONG_FAMILIES)}, got {parts[0]!r}")
    what = f"lifelong case {text!r}"
    side = _case_field(what, "side", parts[1], int, 2 if parts[0] == "random" else 9)
    agents = _case_field(what, "number of agents", parts[2], int, 1)
    return LifelongCase(parts[0], side, agents, *(_case_field(what, "density", parts[3], float),) if len(parts) == 4 else ())


def _lifelong(stepper, instance: Instance) -> tuple[int, int, int, float]:
    from .planning.lifelong import run_lifelong
    from .world.tasks import TaskStream

    stream = TaskStream(instance.grid, instance.starts, instance.seed, first=instance.goals)
    result = run_lifelong(stepper, instance.grid, instance.starts, stream, _WORKER["steps"])
    return int(result.arrivals.sum()), int(result.free_flow.sum()), result.starved, result.seconds_per_step


def _init_lifelong_worker(model_path, tie_break, greedy, seed, hold_goals, steps, shield_priority, candidate_order) -> None:
    _init_worker(model_path, tie_break, greedy, seed, hold_goals, shield_priority, candidate_order)
    _WORKER.update(steps=steps)


def _run_lifelong_planner(instance: Instance) -> tuple[int, int, int, float]:
    from .planning.lifelong import PlannerStepper

    return _lifelong(PlannerStepper(_worker_planner(instance)), instance)


def _init_lifelong_reference(name: str, steps: int) -> None:
    from .planning.lifelong import LIFELONG_REFERENCES

    _WORKER.update(reference=LIFELONG_REFERENCES[name], steps=steps)


def _run_lifelong_reference(instance: Instance) -> tuple[int, int, int, float]:
    return _lifelong(_WORKER["reference"](instance.grid), instance)


def evaluate_lifelong(
    cases: list[tuple[LifelongCase, list[Instance]]],
    model_path,
    *,
    steps: int = MAX_STEPS,
    workers: int | None = None,
    tie_break: str = DEFAULT_TIE_BREAK,
    greedy: bool = False,
    seed: int = 0,
    hold_goals: bool | None = None,
    shield_priority: str | None = None,
    candidate_order: str | None = None,
    references: tuple[str, ...] = ("pibt",),
    progress: bool = True,
    ray_address: str | None = None,
) -> list[dict]:
    """Lifelong runs of every instance (``planning.lifelong.run_lifelong``, ``steps`` steps): one row per case
    and method, SCRIMP first, then each of ``references`` (``planning.lifelong.LIFELONG_REFERENCES``)."""
    from .planning.lifelong import LIFELONG_REFERENCES

    for name in references:
        if name not in LIFELONG_REFERENCES:
            raise ScrimpError(f"no lifelong form of the reference planner {name!r}; lifelong references: {', '.join(LIFELONG_REFERENCES)}")
    if ray_address is not None and model_path is not None:
        model_path = Path(model_path).absolute()
    tasks = [(k, instance) for k, (_, instances) in enumerate(cases) for instance in instances]
    methods = [("SCRIMP", _run_lifelong_planner, _init_lifelong_worker, (model_path, tie_break, greedy, seed, hold_goals, steps, shield_priority, candidate_order))]
    methods += [(name, _run_lifelong_reference, _init_lifelong_reference, (name, steps)) for name in references]
    rows: list[dict] = []
    for results, (method, _, _, _) in zip(_run_methods(methods, tasks, [c.name for c, _ in cases], workers, ray_address, progress), methods):
        for k, (case, _) in enumerate(cases):
            arrivals, bound, starved, seconds = (np.array(column, dtype=np.float64) for column in zip(*results[k]))
            throughput = arrivals / steps
            rows.append({"method": method, "case": case.name, "family": case.family, "side": case.side, "agents": case.agents,
                         "density": case.density if case.family == "random" else None, "episodes": len(results[k]), "steps": steps,
                         "throughput": float(throughput.mean()), "throughput_std": float(throughput.std()),
                         "free_flow_throughput": float((bound / steps).mean()), "free_flow_share": float((arrivals / np.maximum(bound, 1)).mean()),
                         "starved": float(starved.mean()), "starved_max": int(starved.max()), "seconds_per_step": float(seconds.mean())})
    return rows


LIFELONG_COLUMNS = """Columns (mean (std) over the case's episodes):
- throughput: goal arrivals per step (an agent on its goal after a step counts one and gets its next goal
  from its task stream, the same for every planner);
- free flow: the throughput the agents would reach each alone on shortest paths (the bound), and share:
  arrivals / that bound;
- starved: agents without a single arrival (mean; the most in one episode in brackets); ms/step:
  planning time per step."""


def lifelong_table(rows: list[dict]) -> str:
    """Throughput (mean (std)), the free-flow bound and share, starved agents per case and method."""
    lines = ["| method | case | throughput | free flow | share | starved | ms/step |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['method']} | {r['case']} | {r['throughput']:.3f} ({r['throughput_std']:.3f}) | {r['free_flow_throughput']:.2f} |"
                     f" {100 * r['free_flow_share']:.1f}% | {r['starved']:.2f} ({r['starved_max']}) | {1000 * r['seconds_per_step']:.2f} |")
    return "\n".join(lines) + "\n\n" + LIFELONG_COLUMNS + "\n"


# ------------------------------------------------------------------------------------------ output
def markdown_table(rows: list[dict]) -> str:
    """EL, MR, CO, SR (mean (std)) per case and method, like the paper's tables, with the columns explained below.

    Below the table, each reference row with unsolved instances says why, by count of outcome.
    """
    lines = ["| method | case | EL | MR | CO | SR | ISR | SoC | makespan | ms/step |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        el = f"{r['EL']:.2f} ({r['EL_std']:.2f})" if r["EL"] is not None else "-"
        lines.append(
            f"| {r['method']} | {r['case']} | {el} | {r['MR']:.2f} ({r['MR_std']:.2f}) | {r['CO']:.2f}% ({r['CO_std']:.2f}%) | {r['SR']:.0f}% |"
            f" {r['ISR']:.3f} | {r['sum_of_costs']:.1f} | {r['makespan']:.1f} | {1000 * r['seconds_per_step']:.2f} |"
        )
    why = [f"- {r['method']}, {r['case']}: {outcome_summary(r['outcomes'])}" for r in rows if r.get("unsolved")]
    if why:
        ended = [name for name in OUTCOMES[1:] if any(r.get("outcomes", {}).get(name) for r in rows)]  # what the lines below count
        meanings = "; ".join(f"{_OUTCOME_WORDS.get(name, name)}: {_OUTCOME_MEANINGS[name]}" for name in ended)
        lines += ["", f"Unsolved by the reference planners ({meanings}):", *why]
    pogema = [r for r in rows if "pogema" in r]
    if pogema:
        lines += ["", "The same episodes in POGEMA's definitions (pogema-toolbox's columns; docs/pogema.md says where they differ from ours):", "",
                  "| method | case | CSR | ISR | SoC | makespan | ep_length |", "|---|---|---|---|---|---|---|"]
        lines += [f"| {r['method']} | {r['case']} | {p['CSR']:.3f} | {p['ISR']:.3f} | {p['SoC']:.1f} | {p['makespan']:.1f} | {p['ep_length']:.1f} |"
                  for r in rows if (p := r.get("pogema"))]
    return "\n".join(lines) + "\n\n" + COLUMNS + "\n"


def plot_success(rows: list[dict], path: Path) -> Path | None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("scrimp-eval: matplotlib is not installed: no PNG", file=sys.stderr)
        return None
    methods = sorted({r["method"] for r in rows}, key=lambda m: m != "SCRIMP")
    cases = list(dict.fromkeys(r["case"] for r in rows))
    figure, axis = plt.subplots(figsize=(max(6, 0.6 * len(cases) + 2), 4))
    width = 0.8 / len(methods)
    for k, method in enumerate(methods):
        values = [next((r["SR"] for r in rows if r["method"] == method and r["case"] == case), 0) for case in cases]
        axis.bar(np.arange(len(cases)) + k * width, values, width, label=method)
    axis.set_xticks(np.arange(len(cases)) + width * (len(methods) - 1) / 2)
    axis.set_xticklabels(cases, rotation=60, ha="right", fontsize=7)
    axis.set_ylabel("success rate (%)")
    axis.set_ylim(0, 105)
    axis.legend()
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return path


# ------------------------------------------------------------------------------------------ CLI
def build_parser() -> argparse.ArgumentParser:
    parser = ArgumentParser(prog="scrimp-eval", description=__doc__, epilog=COLUMNS, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", help="model package folder (default: the bundled model)")
    parser.add_argument("--paper", action="store_true", help="the paper's 18 cases (8/10x10 ... 256/40x40 at 0/15/30%%)")
    parser.add_argument("--case", action="append", default=[], help="AGENTS/SIDE/DENSITY (repeatable)")
    parser.add_argument("--max-agents", type=int, default=0, help="with --paper: leave out cases with more agents")
    parser.add_argument("--map", help=f"a built-in map ({', '.join(builtin_map_names())}) or a MovingAI .map file: with --agents,"
                                      " --episodes instances of random starts and goals per team size (with --scen, the scenario's)")
    parser.add_argument("--scen", action="append", default=[], help="MovingAI .scen file(s) on --map: their first --agents")
    parser.add_argument("--agents", default="", help="team sizes on --map, comma separated")
    parser.add_argument("--pogema", metavar="CONFIG",
                        help="POGEMA's instances: a pogema-toolbox evaluation config (YAML or JSON; its environment section: GridConfig"
                             " fields, grid_search lists, on_target 'nothing'), each variant built as the toolbox builds it and played for"
                             " its max_episode_steps; the rows add POGEMA's metric definitions (needs the pogema extra, in"
                             " .venv-pogema: scripts/setup_pogema.sh)")
    parser.add_argument("--pogema-maps", action="append", default=[], metavar="MAPS",
                        help="with --pogema: a YAML file of named maps to register with the toolbox (its map_name entries), repeatable")
    parser.add_argument("--episodes", type=int, default=100, help="instances per case")
    parser.add_argument("--seed", type=int, default=0, help="base seed of the instance sets and of the planner")
    parser.add_argument("--tie-break", default=DEFAULT_TIE_BREAK, choices=SETTLE_MODES,
                        help=f"how conflicts are settled: pibt (the collision shield), value (the paper's), random, stop, lacam (a real-time LaCAM lookahead over the shield's PIBT: backs off in corridors), auto (the lookahead, then in lifelong runs the shield with the congestion-aware order) (default {DEFAULT_TIE_BREAK})")
    parser.add_argument("--greedy", action="store_true", help="argmax actions instead of sampling")
    parser.add_argument("--hold-goals", choices=("on", "off"),
                        help="on: an agent on its goal whose most likely action is stay stays instead of sampling; off: it samples"
                             " (default: on with the pibt shield, off in the paper's modes)")
    parser.add_argument("--expert", action="store_true", help="add the centralized expert on the same instances (= --reference expert)")
    parser.add_argument("--reference", action="append", default=[], metavar="NAME",
                        help="add an installed reference planner's row on the same instances (repeatable; 'pibt' is always added;"
                             " one-shot: pibt-swap, pibt-guided, lacam, expert; with --lifelong: pibt-guided, lacam)")
    parser.add_argument("--no-baseline", action="store_true",
                        help="leave out the baseline row 'pibt': PIBT ordering each agent's moves by distance alone, no learning")
    parser.add_argument("--workers", type=int, metavar="N",
                        help="processes, or with --ray Ray actors, each with its own single-threaded model"
                             " (default: 1 process; with --ray one actor per CPU of the cluster)")
    parser.add_argument("--ray", nargs="?", const="local", metavar="ADDRESS",
                        help="run the episodes on Ray actors (pip install 'scrimp[ray]'): without ADDRESS on a local Ray"
                             " instance, with ADDRESS (auto, HOST:PORT of the head, ray://HOST:PORT) on that cluster; the"
                             " rows equal --workers 1's. On a cluster every node needs the project installed and the model"
                             " package at the same path (the actors load it from there; the bundled model is inside the"
                             " installed package)")
    parser.add_argument("--lifelong", action="store_true",
                        help="lifelong runs instead: each agent gets its next task the step it finishes one (a keyed stream, the same"
                             " for every planner); reports throughput (arrivals per step), its share of the free-flow bound and the"
                             " starved agents, on the default lifelong sets unless --lifelong-case")
    parser.add_argument("--lifelong-case", action="append", default=[], metavar="CASE",
                        help="a lifelong set FAMILY/SIDE/AGENTS (warehouse, maze, rooms, city) or random/SIDE/AGENTS/DENSITY (repeatable)")
    parser.add_argument("--steps", type=int, default=MAX_STEPS, help=f"with --lifelong: steps per run (default {MAX_STEPS})")
    parser.add_argument("--shield-priority", choices=SHIELD_PRIORITIES,
                        help="the shield's and the lookahead's priority rule (Planner's shield_priority; default: the mode's, distance, and"
                             " pibt for --tie-break pibt and for --tie-break auto in lifelong runs)")
    parser.add_argument("--candidate-order", choices=CANDIDATE_ORDERS,
                        help="how the policy ranks each agent's cells under the shield and the lookahead (Planner's candidate_order;"
                             f" default: the mode's, {DEFAULT_CANDIDATE_ORDER}, guided for --tie-break pibt and for --tie-break auto in"
                             " lifelong runs)")
    parser.add_argument("--write-instances", help="write every instance as .map + .scen into this folder")
    parser.add_argument("--out", help="folder for results.json, results.md and success.png")
    parser.add_argument("--json", action="store_true", help="print JSON instead of the markdown table")
    parser.add_argument("--no-progress", action="store_true")
    return parser


def pogema_cases(path: str, maps: list[str] = ()) -> list[tuple[Case, list[Instance]]]:
    """The instances of a pogema-toolbox evaluation config (``integrations.pogema.evaluation_instances``), one case
    per variant with its seeds left out, in the config's order; ``maps``: YAML files of named maps to register first."""
    from .integrations.pogema.toolbox import evaluation_instances, register_maps, require_toolbox

    require_toolbox()  # (a PogemaError, a ScrimpError, saying how to install it)
    import yaml  # (the toolbox's dependency)

    for file in maps:
        named = yaml.safe_load(read_text_file(Path(file), "a maps file"))
        if not isinstance(named, dict) or not all(isinstance(text, str) for text in named.values()):
            raise ScrimpError(f"{file}: a maps file maps names to map texts ('.' free, '#' blocked)")
        register_maps(named)
    text = read_text_file(Path(path), "a POGEMA config")
    try:
        config = json.loads(text) if Path(path).suffix == ".json" else yaml.safe_load(text)
    except (ValueError, yaml.YAMLError) as error:
        raise ScrimpError(f"{path}: not a YAML or JSON config: {error}") from None
    section = config.get("environment", config) if isinstance(config, dict) else None
    on_target = section.get("on_target") if isinstance(section, dict) else None
    if "restart" in (on_target.get("grid_search", ()) if isinstance(on_target, dict) else (on_target,)):
        raise ScrimpError(f"{path}: on_target 'restart' (lifelong): scrimp-eval --pogema plays one-shot instances; run a lifelong POGEMA"
                          " config through pogema-toolbox with the registered algorithm (docs/pogema.md)")
    grouped: dict[str, list[Instance]] = {}
    for label, instance in evaluation_instances(config):
        if instance.max_steps is None:
            raise ScrimpError(f"{path}: {label}: no max_episode_steps")
        grouped.setdefault(label, []).append(instance)
    cases = []
    for label, instances in grouped.items():
        first = instances[0]
        cases.append((Case(first.num_agents, max(first.grid.shape), float(first.grid.obstacles.mean()), f"pogema: {label}" if label else "pogema", pogema=True), instances))
    return cases


def _team_sizes(text: str) -> list[int]:
    try:
        sizes = [int(a) for a in text.split(",")]
    except ValueError:
        raise ScrimpError(f"--agents is a comma-separated list of team sizes, for example 16,32; got {text!r}") from None
    if any(n < 1 for n in sizes):
        raise ScrimpError(f"--agents: team sizes must be >= 1, got {text!r}")
    return sizes


def _map_cases(args) -> list[tuple[Case, list[Instance]]]:
    """``--map`` (a built-in map or a .map file) with ``--agents``: per team size ``--episodes`` instances of random
    starts and goals on it (``random_instance_on``, seeds keyed like a case's), or with ``--scen`` each scenario's
    first agents."""
    if not args.map:
        given = "--scen" if args.scen else "--agents"
        raise ScrimpError(f"{given} needs --map: a built-in map ({', '.join(builtin_map_names())}) or a .map file")
    if not args.agents:
        raise ScrimpError("--map needs --agents: the team sizes, comma separated (for example 16,32)")
    grid = load_map(args.map)
    density = float(grid.obstacles.mean())
    cases = []
    for scen in args.scen:
        for n in _team_sizes(args.agents):
            starts, goals = load_scenario(scen, n, grid)
            label = f"{Path(scen).stem} / {n} agents"
            cases.append((Case(n, max(grid.shape), density, label), [Instance(grid, starts, goals, name=label)]))
    if not args.scen:
        name = Path(args.map).stem if str(args.map).endswith(".map") else str(args.map)
        for n in _team_sizes(args.agents):
            case = Case(n, max(grid.shape), density, f"{name} / {n} agents")
            first = case.seed(args.seed)
            cases.append((case, [random_instance_on(grid, n, first + i) for i in range(args.episodes)]))
    return cases


def _references(args) -> tuple[str, ...]:
    chosen = ([] if args.no_baseline else ["pibt"]) + [name for name in args.reference if name != "pibt" or args.no_baseline]
    return tuple(dict.fromkeys(chosen))


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    hold_goals = None if args.hold_goals is None else args.hold_goals == "on"
    try:
        if args.episodes < 1 or (args.workers is not None and args.workers < 1):
            raise ScrimpError("--episodes and --workers must be >= 1")
        if args.lifelong or args.lifelong_case:
            return _lifelong_main(args, hold_goals)
        cases: list[tuple[Case, list[Instance]]] = []
        chosen = [parse_case(c) for c in args.case] + (paper_cases() if args.paper else [])
        if args.max_agents:
            chosen = [c for c in chosen if c.agents <= args.max_agents]
        for case in chosen:
            cases.append((case, case.instances(args.episodes, args.seed)))
        if args.pogema:
            cases += pogema_cases(args.pogema, args.pogema_maps)
        elif args.pogema_maps:
            raise ScrimpError("--pogema-maps goes with --pogema")
        if args.map or args.scen or args.agents:
            cases += _map_cases(args)
        if not cases:
            raise ScrimpError("nothing to evaluate: give --paper, --case, --map with --agents (and --scen for a MovingAI"
                              " scenario), or --pogema")
        if args.write_instances:
            folder = Path(args.write_instances)
            for case, instances in cases:
                for i, instance in enumerate(instances):
                    instance.save(folder / f"{case.agents}-{case.side}-{int(round(case.density * 100))}-{i:03d}")
        rows = evaluate_cases(
            cases, args.model, workers=args.workers, tie_break=args.tie_break, greedy=args.greedy, seed=args.seed, hold_goals=hold_goals,
            expert=args.expert, references=_references(args), progress=not args.no_progress, ray_address=args.ray,
            shield_priority=args.shield_priority, candidate_order=args.candidate_order,
        )
    except ScrimpError as error:
        print(f"scrimp-eval: error: {error}", file=sys.stderr)
        return 2
    table = markdown_table(rows)
    result = {"model": args.model or "bundled", "episodes": args.episodes, "seed": args.seed, "tie_break": args.tie_break, "greedy": args.greedy,
              "hold_goals": holds_goals(args.tie_break, hold_goals), "shield_priority": args.shield_priority,
              "candidate_order": args.candidate_order, "cases": rows}  # (None: the mode's own)
    return _report(args, result, table, lambda out: plot_success(rows, out / "success.png"))


def _lifelong_main(args, hold_goals: bool | None) -> int:
    """``scrimp-eval --lifelong``: the rows of ``evaluate_lifelong``, printed and written like the one-shot ones."""
    if args.paper or args.case or args.scen or args.expert:
        raise ScrimpError("--lifelong runs lifelong sets only (--lifelong-case): not with --paper, --case, --scen or --expert")
    if args.steps < 1:
        raise ScrimpError("--steps must be >= 1")
    chosen = [parse_lifelong_case(c) for c in args.lifelong_case] or lifelong_cases()
    if args.max_agents:
        chosen = [c for c in chosen if c.agents <= args.max_agents]
    cases = [(case, case.instances(args.episodes, args.seed)) for case in chosen]
    if args.write_instances:
        for case, instances in cases:
            for i, instance in enumerate(instances):
                instance.save(Path(args.write_instances) / f"lifelong-{case.family}-{case.side}-{case.agents}-{i:03d}")
    rows = evaluate_lifelong(cases, args.model, steps=args.steps, workers=args.workers, tie_break=args.tie_break, greedy=args.greedy,
                             seed=args.seed, hold_goals=hold_goals, shield_priority=args.shield_priority, candidate_order=args.candidate_order, references=_references(args),
                             progress=not args.no_progress, ray_address=args.ray)
    table = lifelong_table(rows)
    result = {"mode": "lifelong", "model": args.model or "bundled", "episodes": args.episodes, "steps": args.steps, "seed": args.seed,
              "tie_break": args.tie_break, "greedy": args.greedy, "hold_goals": holds_goals(args.tie_break, hold_goals),
              "shield_priority": args.shield_priority, "candidate_order": args.candidate_order, "cases": rows}  # (None: the mode's own)
    return _report(args, result, table)


def _report(args, result: dict, table: str, also=None) -> int:
    """Write ``results.json`` and ``results.md`` into ``--out`` (and ``also(out)``), print the table or the JSON."""
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "results.json").write_text(json.dumps(result, indent=2))
        (out / "results.md").write_text(table)
        if also is not None:
            also(out)
    print(json.dumps(result, indent=2) if args.json else table, end="" if not args.json else "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
