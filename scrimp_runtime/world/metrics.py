"""Episode metrics: the paper's EL, MR, CO, SR and POGEMA's ISR, CSR, sum of costs and makespan.

- EL: episode length (steps until all agents stood on their goals at once, or the step limit);
  averaged over solved episodes only, as the paper does.
- MR: the most agents on their goals at the same time during the episode (a count).
- CO: obstacle and map-edge collisions / (episode length x agents), in percent.
- SR: the episode was solved (all agents on goal at once) within the step limit; an episode solved at
  the last allowed step counts as solved.
- ISR: fraction of agents on their goal at the end of the episode.
- CSR: 1 if all agents are on their goal at the end (in this world, where agents stay after arriving,
  it equals SR).
- Sum of costs: per agent, the step after which it never left its goal again (the episode length for
  agents not on goal at the end), summed. Makespan: the largest of those.

POGEMA's own definitions (``pogema.wrappers.metrics`` for ``on_target="nothing"``, its one-shot mode where
agents stay on their targets, as here) are ``pogema_metrics`` of the same episode. CSR and ISR are the
same numbers; ``ep_length`` is our EL of a solved episode and the step limit otherwise, but at least one
step (POGEMA's env always takes one). Its per-agent cost (of SoC and makespan) differs from ours in two
cases: POGEMA looks at who is on goal after each step, never before the first, so an agent on its goal
from the start costs 1 there and 0 here; and at the last step it forgets no arrival, so an agent that
steps off its goal in the episode's last step costs the step since which it had stood there (here: the
whole episode). The recorder accounts both (``EpisodeMetrics.pogema_sum_of_costs``, ``pogema_makespan``).
Lifelong throughput (arrivals per step, ``planning.lifelong``) is POGEMA's ``avg_throughput`` as it is.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import asdict, dataclass

import numpy as np


# The same definitions, short, as the legend of a results table (scrimp-eval's markdown and --help).
COLUMNS = """Columns (mean (std) over the case's episodes):
- EL: episode length in steps, over the solved episodes only (as the paper does; "-" when none was
  solved), so it can be below the makespan, which counts every episode;
- MR: the most agents on their goals at the same time; CO: obstacle and edge collisions per agent-step, %;
- SR: % of episodes where all agents stood on their goals at once within the step limit;
- ISR: fraction of agents on their goal at the end; SoC: sum over agents of the step after which each
  never left its goal again (the episode length for those not on it); makespan: the largest of those,
  over all episodes; ms/step: planning time per step."""


@dataclass(frozen=True)
class EpisodeMetrics:
    """One episode's metrics (defined in this module's docstring); ``as_dict()`` for JSON."""

    episode_length: int
    solved: bool
    max_reached: int
    collision_rate: float  # percent
    num_agents: int
    individual_success_rate: float
    sum_of_costs: int
    makespan: int
    pogema_sum_of_costs: int = 0  # the same in POGEMA's definitions (the module's docstring)
    pogema_makespan: int = 0

    @property
    def cooperative_success_rate(self) -> float:
        return float(self.individual_success_rate == 1.0)

    def as_dict(self) -> dict:
        return asdict(self) | {"cooperative_success_rate": self.cooperative_success_rate}


class EpisodeRecorder:
    """Accumulates the metrics of episodes step by step, vectorized over agents and over worlds.

    ``on_goal_at_start`` is ``(N,)`` for one world or ``(E, N)`` for ``E`` worlds of ``N`` agents each;
    ``record`` takes arrays of the same shape, ``finish(e)`` returns world ``e``'s metrics so far and
    ``restart(worlds, on_goal_rows)`` begins new episodes in some worlds while the others go on.
    """

    def __init__(self, on_goal_at_start: np.ndarray) -> None:
        on_goal = np.asarray(on_goal_at_start, dtype=bool)
        self.single = on_goal.ndim == 1
        on_goal = np.atleast_2d(on_goal)
        num_worlds, self.num_agents = on_goal.shape
        self.steps = np.zeros(num_worlds, dtype=np.int64)
        self.obstacle_collisions = np.zeros(num_worlds, dtype=np.int64)
        self.max_reached = np.zeros(num_worlds, dtype=np.int64)
        self.arrival = np.zeros(on_goal.shape, dtype=np.int64)  # step since which on goal, -1 if not
        self.arrival_before = np.zeros(on_goal.shape, dtype=np.int64)  # the same one step earlier (POGEMA's cost: finish)
        self.solved_at = np.zeros(num_worlds, dtype=np.int64)  # -1 while unsolved
        self.restart(np.arange(num_worlds), on_goal)

    def restart(self, worlds: np.ndarray, on_goal: np.ndarray) -> None:
        """Begin new episodes in ``worlds`` whose agents start with ``on_goal (len(worlds), N)``."""
        on_goal = np.atleast_2d(np.asarray(on_goal, dtype=bool))
        self.steps[worlds] = 0
        self.obstacle_collisions[worlds] = 0
        self.max_reached[worlds] = on_goal.sum(axis=1)
        self.arrival[worlds] = np.where(on_goal, 0, -1)
        self.arrival_before[worlds] = -1
        self.solved_at[worlds] = np.where(on_goal.all(axis=1), 0, -1)

    def record(self, hit_obstacle: np.ndarray, on_goal: np.ndarray) -> None:
        """Account one executed step in every world: who bumped into an obstacle or edge, who is on goal."""
        hit = np.atleast_2d(np.asarray(hit_obstacle, dtype=bool))
        on_goal = np.atleast_2d(np.asarray(on_goal, dtype=bool))
        self.steps += 1
        self.obstacle_collisions += hit.sum(axis=1)
        np.maximum(self.max_reached, on_goal.sum(axis=1), out=self.max_reached)
        self.arrival_before = self.arrival
        self.arrival = np.where(on_goal, np.where(self.arrival >= 0, self.arrival, self.steps[:, None]), -1)
        newly_solved = on_goal.all(axis=1) & (self.solved_at < 0)
        self.solved_at[newly_solved] = self.steps[newly_solved]

    def finish(self, world: int = 0) -> EpisodeMetrics:
        steps = int(self.steps[world])
        solved = bool(self.solved_at[world] >= 0)
        arrival_row = self.arrival[world]
        arrival = np.where(arrival_row >= 0, arrival_row, steps)
        before = self.arrival_before[world]  # POGEMA: an agent off its goal only after the last step keeps its arrival
        pogema_cost = np.maximum(1, np.where((arrival_row < 0) & (before >= 0) & (steps > 0), before, arrival))
        num = self.num_agents
        return EpisodeMetrics(
            episode_length=int(self.solved_at[world]) if solved else steps,
            solved=solved,
            max_reached=int(self.max_reached[world]),
            collision_rate=100.0 * int(self.obstacle_collisions[world]) / max(1, steps * num),
            num_agents=num,
            individual_success_rate=float((arrival_row >= 0).mean()) if num else 1.0,
            sum_of_costs=int(arrival.sum()),
            makespan=int(arrival.max()) if num else 0,
            pogema_sum_of_costs=int(pogema_cost.sum()),
            pogema_makespan=int(pogema_cost.max()) if num else 1,
        )


def path_metrics(paths: np.ndarray, goals: np.ndarray) -> EpisodeMetrics:
    """The metrics of an episode given as every agent's cells ``(T + 1, N, 2)`` (no obstacle collisions
    counted: a plan's moves never hit one), as ``EpisodeRecorder`` accounts them step by step."""
    paths = np.asarray(paths, dtype=np.int64)
    goals = np.asarray(goals, dtype=np.int64)
    recorder = EpisodeRecorder(np.all(paths[0] == goals, axis=1))
    hit = np.zeros(len(goals), dtype=bool)
    for positions in paths[1:]:
        recorder.record(hit, np.all(positions == goals, axis=1))
    return recorder.finish()


def pogema_metrics(metrics: EpisodeMetrics) -> dict[str, float | int]:
    """The episode in POGEMA's definitions (``on_target="nothing"``, this module's docstring): ``CSR``, ``ISR``,
    ``SoC``, ``makespan`` and ``ep_length``, the numbers POGEMA's metric wrappers report at its end."""
    return {
        "CSR": metrics.cooperative_success_rate,
        "ISR": metrics.individual_success_rate,
        "SoC": metrics.pogema_sum_of_costs,
        "makespan": metrics.pogema_makespan,
        "ep_length": max(1, metrics.episode_length),
    }


def summarize_pogema(episodes: Iterable[EpisodeMetrics]) -> dict[str, float]:
    """The means over episodes of ``pogema_metrics`` (what pogema-toolbox's tables average)."""
    rows = [pogema_metrics(e) for e in episodes]
    if not rows:
        raise ValueError("summarize_pogema needs at least one episode")
    return {key: float(np.mean([row[key] for row in rows])) for key in rows[0]}


def summarize(episodes: Iterable[EpisodeMetrics]) -> dict[str, float | int | None]:
    """Means and standard deviations over episodes, shaped like the paper's tables.

    EL is averaged over solved episodes only (``None`` when none was solved).
    """
    episodes = list(episodes)
    if not episodes:
        raise ValueError("summarize needs at least one episode")
    solved = [e for e in episodes if e.solved]
    lengths = np.array([e.episode_length for e in solved], dtype=np.float64)

    def stats(values: list[float]) -> tuple[float, float]:
        array = np.asarray(values, dtype=np.float64)
        return float(array.mean()), float(array.std())

    mr, mr_std = stats([e.max_reached for e in episodes])
    co, co_std = stats([e.collision_rate for e in episodes])
    isr, isr_std = stats([e.individual_success_rate for e in episodes])
    soc, soc_std = stats([e.sum_of_costs for e in episodes])
    makespan, makespan_std = stats([e.makespan for e in episodes])
    return {
        "episodes": len(episodes),
        "EL": float(lengths.mean()) if len(solved) else None,
        "EL_std": float(lengths.std()) if len(solved) else None,
        "MR": mr,
        "MR_std": mr_std,
        "CO": co,
        "CO_std": co_std,
        "SR": 100.0 * len(solved) / len(episodes),
        "ISR": isr,
        "ISR_std": isr_std,
        "CSR": float(np.mean([e.cooperative_success_rate for e in episodes])),
        "sum_of_costs": soc,
        "sum_of_costs_std": soc_std,
        "makespan": makespan,
        "makespan_std": makespan_std,
    }
