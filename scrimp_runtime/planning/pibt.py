"""PIBT: Priority Inheritance with Backtracking (Okumura et al. 2019, 2022), written once.

Three users share it:
- the collision shield of ``Planner`` (``tie_break="pibt"``), in the manner of CS-PIBT (Veerapaneni et
  al., ICAPS 2024): each agent's candidate cells are ordered by its SCRIMP policy (``settle_with_shield``);
- the non-learned PIBT baseline (``scrimp-eval --reference pibt``): candidates by distance alone;
- the centralized expert's fallback (``training.expert``), also by distance.

The shield's step (a preference, no rotations) also has a compiled form, the optional extension
``_pibt`` (``shield`` calls it for teams of up to ``COMPILED_MAX_AGENTS``; where the map keeps whole
distance fields it also reads the next cells and their distances itself, ``shield_on_fields``); it ranks
and decides exactly as ``CandidateOrder.rank`` and ``joint_move`` do, and ``tests/test_pibt.py`` holds
the forms equal.

One step: agents decide in order of priority. An agent takes its first candidate cell that is free;
when that cell holds an agent that has not decided yet, that agent inherits the priority and must move
out first (recursively); if it cannot, the asker tries its next candidate (backtracking). An agent never
moves into the cell of an agent that moves into its own (a swap), and a cell is taken by at most one
agent, so the joint move has neither vertex nor swap conflicts; chains of agents following each other
come out of it. An agent resting on its goal is pushed aside when a higher-priority agent needs its
cell, instead of blocking a corridor.

Rotations (three or more agents moving around a cycle of cells at once) are legal on the grid and the
expert uses them (``rotations=True``), but robots that wait for the cell ahead to empty cannot execute
them (the Zenoh agents and ``fleet_sim`` hold them): the shield and the baseline never produce one. An
agent then also refuses a cell whose chain of moving occupants leads back to its own cell.

Priorities grow by one each step an agent is off its goal and fall back to its keyed, distinct
fraction (``priority_fractions``) when it is on it, so an agent that has waited long enough gets
through. Cells are the compact free-cell ids of ``DistanceCache.graph``; randomness is keyed by
``(seed, Stream.PIBT, agent id, step)``, so separate processes settle the same proposals alike.
"""

from __future__ import annotations

import hashlib
import sys
from contextlib import contextmanager

import numpy as np

from ..world.distance import UNREACHABLE, DistanceCache
from ..world.keyed_random import Stream, keyed_uniform, keyed_uniforms
from ..world.rules import ACTION_DELTAS, NUM_ACTIONS, STAY
from .guidance import CongestionGuidance
from .tie_breaking import LOST_ALTERNATIVE, LOST_STAYED, NO_CONFLICT, PUSHED

try:
    from . import _pibt
except ImportError:  # built without a C compiler: the Python form
    _pibt = None
COMPILED_MAX_AGENTS = 4096  # the compiled shield recurses once per agent on the C stack; larger teams take the Python form

SHIELD_PRIORITIES = ("distance", "value", "pibt")
CANDIDATE_ORDERS = ("policy", "closer", "guided")  # how the policy ranks an agent's candidates (shield_preference, closer_first)
DEFAULT_CANDIDATE_ORDER = "policy"
DEFAULT_SHIELD_PRIORITY = "distance"  # chosen by measurement (the model card)
STUCK_SWAP_AFTER = 4  # in lifelong runs, an agent denied its first choice this many steps in a row may start a swap (SwapRule)
STUCK_FIRST_AFTER = 32  # in lifelong runs, an agent denied its first choice this many steps in a row may be put first (StuckFirst)
STUCK_FIRST_TRIES = 4  # how many such agents a step are tried first, the longest denied first
# the shield alone (tie_break="pibt"): PIBT's priorities, the candidates by guide cost (the congestion-aware order of the
# lifelong settling; the policy among equally costly ones), and in one-shot runs LaCAM*'s swap for every agent
# (Planner.swappers): chosen by measurement (the model card). A fleet's agents have no guide costs (no agent knows the
# team's planned traffic): "guided" without costs is "closer", candidates by BFS distance
SHIELD_PRIORITY, SHIELD_ORDER = "pibt", "guided"
REVISIT_TRIES = 8  # other orders of deciding the shield tries when its joint move returns the team to a configuration (Revisits)
REVISIT_MEMORY = 1 << 16  # configurations a team's memory holds at most (about 7 MiB); then it starts again from empty

_ACTION_OF_DELTA = np.zeros((3, 3), dtype=np.int64)  # [d_row + 1, d_col + 1] -> the action of that move
_ACTION_OF_DELTA[ACTION_DELTAS[:, 0] + 1, ACTION_DELTAS[:, 1] + 1] = np.arange(NUM_ACTIONS)
# [first choice, action taken] -> the shield's outcome code: its first choice, pushed aside from staying,
# or denied a move and then staying or moving elsewhere
_OUTCOME_OF = np.full((NUM_ACTIONS, NUM_ACTIONS), LOST_ALTERNATIVE, dtype=np.int64)
_OUTCOME_OF[:, STAY] = LOST_STAYED
_OUTCOME_OF[STAY, :] = PUSHED
_OUTCOME_OF[np.arange(NUM_ACTIONS), np.arange(NUM_ACTIONS)] = NO_CONFLICT


class CandidateOrder:
    """Each agent's next cells (stay and its free moves) in order of preference, for all agents at once.

    By ``preference (N, 5)`` over the actions when given (higher first; the policy, for the shield), then
    by BFS distance to the goal, then a cell that no agent stands on now (staying counts as free), then
    a keyed draw of ``(seed, agent id, step, action)``; vectorized with numpy over agents. Moves into an
    obstacle or off the map are never candidates (they keep the agent in place, as staying does), nor
    is an action whose preference is zero or less (an agent whose preference is all on "stay" cannot be
    pushed: a missing peer, a blocked cell).
    """

    def __init__(self, distances: DistanceCache, goals: np.ndarray, seed: int, agent_ids: np.ndarray | None = None) -> None:
        graph = distances.graph
        k = graph.num_cells
        self.num_cells = k
        self.distances = distances
        self.slots = distances.slots(np.asarray(goals, dtype=np.int64))[:, None]  # (N, 1): read right away in rank()
        self.index = graph.bordered_index  # compact id of each cell, K off the map
        self.cells = graph.cells
        self.seed = seed
        self.agents = np.arange(len(goals))
        self.ids = self.agents if agent_ids is None else np.asarray(agent_ids, dtype=np.int64)
        self._occupant_table = None  # rank's (K + 1,) occupant table, made on first use (the compiled shield needs none)

    @property
    def _occupant(self) -> np.ndarray:
        if self._occupant_table is None:
            self._occupant_table = np.full(self.num_cells + 1, -1, dtype=np.int64)
        return self._occupant_table

    def keys(self, position: np.ndarray, step: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(cells, distance, draws)``, each ``(N, 5)`` in action order: the agents' next cells (compact
        ids, K where blocked or off the map), their BFS distances to the goal (int64) and keyed draws."""
        here = self.cells[position]  # (N, 2)
        wanted = here[:, None, :] + ACTION_DELTAS[None, :, :]  # (N, 5, 2), at most one cell off the map
        distance = self.distances.at(self.slots, wanted[..., 0], wanted[..., 1]).astype(np.int64)
        ids = self.index[wanted[..., 0] + 1, wanted[..., 1] + 1]  # (N, 5), K where blocked or off the map
        draws = keyed_uniforms(NUM_ACTIONS, self.seed, int(Stream.PIBT), self.ids, step)  # (N, 5)
        return ids, distance, draws

    def rank(self, position: np.ndarray, step: int, preference: np.ndarray | None = None) -> tuple[list[list[int]], list[int]]:
        """``(candidates, occupant)``: per agent its ranked next cells; per cell (and the sentinel) its agent or -1."""
        ids, distance, draws = self.keys(position, step)
        occupant = self._occupant
        occupant[position] = self.agents
        occupied = occupant[ids] >= 0
        occupied[:, STAY] = False
        usable = distance < int(UNREACHABLE)
        if preference is None:
            order = np.lexsort((draws, occupied, distance), axis=-1)
        else:
            preference = np.asarray(preference, dtype=np.float64)
            usable &= preference > 0
            usable[:, STAY] = True
            order = np.lexsort((draws, occupied, distance, -preference), axis=-1)
        rows = self.agents[:, None]  # (take_along_axis's index building costs more than the gather on small teams)
        ranked = np.where(usable[rows, order], ids[rows, order], -1).tolist()
        occupant_list = occupant.tolist()
        occupant[position] = -1
        return [[cell for cell in row if cell >= 0] for row in ranked], occupant_list


@contextmanager
def deep_recursion(num_agents: int):
    """Priority inheritance recurses up to once per agent: make room for it, then put the limit back."""
    limit = sys.getrecursionlimit()
    sys.setrecursionlimit(max(limit, 4 * num_agents + 200))
    try:
        yield
    finally:
        sys.setrecursionlimit(limit)


def priority_fractions(seed: int, agent_ids: np.ndarray) -> np.ndarray:
    """Each agent's keyed fraction in [0, 1): its priority on its goal, and the tie-break of equal ones.

    The fractions of the last few teams are remembered (a team's are the same every step; the array
    returned is read-only)."""
    ids = np.asarray(agent_ids, dtype=np.int64)
    key = (int(seed), ids.tobytes())
    fractions = _recent_fractions.get(key)
    if fractions is None:
        fractions = keyed_uniform(seed, int(Stream.PIBT), ids, -1)
        fractions.setflags(write=False)
        if len(_recent_fractions) >= _RECENT_TEAMS:
            _recent_fractions.clear()
        _recent_fractions[key] = fractions
    return fractions


_RECENT_TEAMS = 8
_recent_fractions: dict[tuple[int, bytes], np.ndarray] = {}


def next_priorities(previous: np.ndarray, on_goal: np.ndarray, fractions: np.ndarray) -> np.ndarray:
    """PIBT's rule: one more than before while off the goal, the agent's fraction on it."""
    return np.where(on_goal, fractions, np.asarray(previous, dtype=np.float64) + 1.0)


def decision_order(priorities: np.ndarray, agent_ids: np.ndarray | None = None) -> list[int]:
    """Agents by decreasing priority, equal priorities by increasing id (a total, shared order)."""
    return _decision_indices(priorities, agent_ids).tolist()


def _decision_indices(priorities: np.ndarray, agent_ids: np.ndarray | None = None) -> np.ndarray:
    """``decision_order`` as an int64 array (what the compiled shield reads)."""
    ids = np.arange(len(priorities)) if agent_ids is None else np.asarray(agent_ids)
    return np.lexsort((ids, -np.asarray(priorities, dtype=np.float64))).astype(np.int64, copy=False)


def joint_move(here: list[int], order: list[int], candidates: list[list[int]], occupant: list[int], target: list[int], rotations: bool = True,
               swap: SwapRule | None = None) -> list[int]:
    """One PIBT step: fill every ``target[agent] == -1`` (in ``order``), around the targets already set.

    ``target`` may come with some agents' next cells fixed (LaCAM's constraints); PIBT never moves
    them and never swaps with them. Without fixed targets the result is always conflict-free; with
    them the caller must check it (a fixed agent may enter the cell of an agent that cannot leave).
    ``swap`` adds LaCAM*'s swap operation (``SwapRule``): two agents that must trade places along a
    corridor back off together to where they can.
    """
    reserved = {cell: agent for agent, cell in enumerate(target) if cell >= 0}
    closes = _swaps if rotations else _closes_cycle
    for agent in order:
        if target[agent] < 0:
            _decide(agent, here, target, occupant, reserved, candidates, closes, swap)
    return target


def apply_constraints(low, target: list[int]) -> list[int] | None:
    """LaCAM's low-level constraints into ``target``: ``low`` is a chain of ``(parent, agent, cell, depth)``
    (None: no constraint), each fixing ``target[agent] = cell``, for ``joint_move``; None when two fixed
    targets share a cell."""
    while low is not None:
        parent, agent, cell, _ = low
        target[agent] = cell
        low = parent
    fixed = [cell for cell in target if cell >= 0]
    return target if len(set(fixed)) == len(fixed) else None


class SwapRule:
    """LaCAM*'s swap operation for PIBT (Okumura, "Improving LaCAM for scalable eventually optimal
    multi-agent pathfinding", IJCAI 2023): when agent i's best next cell holds agent j and the two must
    trade places (j stands between i and i's goal in a corridor, with no room to pass), i takes its
    candidates in reverse, moving away, and j follows into i's cell; they go on so until they reach a
    cell with room to pass. The same when a neighbour k of i must pass i in the other direction (i
    "clears" the way). Cells are compact ids; ``distance(agent)`` is the agent's BFS field over them.
    ``eligible`` (optional, one flag per agent): only those agents start a swap (the shield's stuck ones);
    ``candidates`` (optional, the ranked cells of each agent): a partner must have the cell it would follow
    into among its own (an agent whose only candidate is staying, a missing peer's row, is never moved)."""

    def __init__(self, adjacency: list[list[int]], goals: list[int], distance, eligible: list[bool] | None = None,
                 candidates: list[list[int]] | None = None) -> None:
        self.adjacency, self.goals, self._field, self._fields, self.eligible = adjacency, goals, distance, {}, eligible
        self.candidates = candidates

    def d(self, agent: int, cell: int) -> int:
        field = self._fields.get(agent)
        if field is None:
            field = self._fields[agent] = self._field(agent)
        return field[cell]

    def partner(self, agent: int, best: int, here: list[int], target: list[int], occupant: list[int]) -> int | None:
        """The agent ``agent`` must back off with (it then follows ``agent`` into its cell), or None."""
        if self.eligible is not None and not self.eligible[agent]:
            return None
        mine = here[agent]
        other = occupant[best]
        if other >= 0 and other != agent and target[other] < 0 and self._follows(other, mine) and self._required(agent, other, mine, here[other], occupant) \
                and self._possible(here[other], mine, occupant):
            return other
        for cell in self.adjacency[mine]:  # a neighbour that must pass the other way: clear the way
            other = occupant[cell]
            if other < 0 or other == agent or best == cell or not self._follows(other, mine):
                continue
            if self._required(other, agent, mine, best, occupant) and self._possible(best, mine, occupant):
                return other
        return None

    def _follows(self, other: int, cell: int) -> bool:
        return self.candidates is None or cell in self.candidates[other]

    def _passable(self, cell: int, pusher: int, occupant: list[int]) -> bool:
        """A way on: not back to ``pusher``, and not a dead end held by an agent resting on its goal there."""
        holder = occupant[cell]
        return cell != pusher and not (len(self.adjacency[cell]) == 1 and holder >= 0 and self.goals[holder] == cell)

    def _room(self, puller: int, pusher: int, occupant: list[int]) -> int:
        return sum(1 for cell in self.adjacency[puller] if self._passable(cell, pusher, occupant))

    def _next(self, puller: int, pusher: int, occupant: list[int]) -> int:
        return next(cell for cell in self.adjacency[puller] if self._passable(cell, pusher, occupant))

    def _required(self, pusher_agent: int, puller_agent: int, pusher: int, puller: int, occupant: list[int]) -> bool:
        """Must ``pusher_agent`` (on ``pusher``) and ``puller_agent`` (on ``puller``) trade places: no room to pass
        on the way from the puller onwards while the pusher still gets closer, and both gain by it?"""
        d = self.d
        for _ in range(len(occupant)):
            if not d(pusher_agent, puller) < d(pusher_agent, pusher):
                break
            room = self._room(puller, pusher, occupant)
            if room >= 2:
                return False  # there is room to pass
            if room <= 0:
                break
            pusher, puller = puller, self._next(puller, pusher, occupant)
        return d(puller_agent, pusher) < d(puller_agent, puller) and (d(pusher_agent, pusher) == 0 or d(pusher_agent, puller) < d(pusher_agent, pusher))

    def _possible(self, pusher: int, puller: int, occupant: list[int]) -> bool:
        """Is there room to pass somewhere on from ``puller``, away from ``pusher`` (not round a loop)?"""
        origin = pusher
        for _ in range(len(occupant)):
            if puller == origin:
                return False
            room = self._room(puller, pusher, occupant)
            if room >= 2:
                return True
            if room <= 0:
                return False
            pusher, puller = puller, self._next(puller, pusher, occupant)
        return False


def _swaps(agent: int, other: int, here: list[int], target: list[int], occupant: list[int]) -> bool:
    return target[other] == here[agent]  # that agent moves into our cell


def _closes_cycle(agent: int, other: int, here: list[int], target: list[int], occupant: list[int]) -> bool:
    """Would following ``other`` close a cycle: its chain of decided moves leads into ``agent``'s cell?"""
    current = other
    for _ in range(len(here)):
        cell = target[current]
        if cell < 0 or cell == here[current]:
            return False  # undecided or staying: the chain ends
        current = occupant[cell]
        if current == agent:
            return True
        if current < 0:
            return False  # into a free cell
    return False


def _decide(agent: int, here: list[int], target: list[int], occupant: list[int], reserved: dict[int, int], candidates: list[list[int]], closes,
            swap: SwapRule | None = None) -> bool:
    """Choose ``agent``'s next cell; ``False`` (and it stays) when every candidate is taken or blocked."""
    mine = here[agent]
    ranked = candidates[agent]
    partner = swap.partner(agent, ranked[0], here, target, occupant) if swap is not None and ranked else None
    if partner is not None:
        ranked = ranked[::-1]  # back off, the partner following
    for cell in ranked:
        if cell in reserved:
            continue
        other = occupant[cell]
        if other >= 0 and other != agent and closes(agent, other, here, target, occupant):  # a swap (or a rotation)
            continue
        reserved[cell] = agent
        target[agent] = cell
        if other >= 0 and other != agent and target[other] < 0 and not _decide(other, here, target, occupant, reserved, candidates, closes, swap):
            continue  # it could not leave: it stays on ``cell`` (and holds it), try the next
        if partner is not None and target[partner] < 0 and mine not in reserved and cell != mine:
            reserved[mine] = partner  # it follows into the cell we leave
            target[partner] = mine
        return True
    target[agent] = mine
    reserved[mine] = agent
    return False


def shield(
    distances: DistanceCache,
    positions: np.ndarray,
    goals: np.ndarray,
    preference: np.ndarray | None,
    priorities: np.ndarray,
    *,
    seed: int,
    step: int,
    agent_ids: np.ndarray | None = None,
    swappers: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """One PIBT step on grid cells: ``(actions (N,), first (N,))``, a conflict-free joint move.

    ``preference (N, 5)`` orders each agent's candidates (``None``: distance alone); ``priorities (N,)``
    the order of deciding. ``first`` is each agent's most preferred action (what it got when nothing
    was in its way). ``swappers (N,)`` (bool, optional): agents that may start LaCAM*'s swap (``SwapRule``:
    back off together with the agent they must trade places with): the compiled step reads the rule's
    distances from the whole fields (``_pibt.shield_on_fields``); without whole fields it is PIBT's Python
    form with the swap rule.
    """
    positions = np.asarray(positions, dtype=np.int64).reshape(-1, 2)
    n = len(positions)
    if n == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    ids = np.arange(n, dtype=np.int64) if agent_ids is None else np.asarray(agent_ids, dtype=np.int64)
    graph = distances.graph
    swapping = swappers is not None and bool(np.any(swappers))
    compiled = _pibt is not None and preference is not None and n <= COMPILED_MAX_AGENTS
    if compiled:
        fields = distances.whole_fields(distances.slots(goals))
        if fields is not None:  # the step, the reading of next cells and distances included, in one call
            pool, offsets, (_, width), border = fields
            actions, firsts = np.empty(n, dtype=np.int64), np.empty(n, dtype=np.int64)
            index = graph.bordered_index
            swap = ()
            if swapping:  # the swap rule reads the same fields at compact cells
                goals = np.asarray(goals, dtype=np.int64).reshape(-1, 2)
                swap = (graph.neighbours, np.ascontiguousarray(graph.index[goals[:, 0], goals[:, 1]], dtype=np.int64),
                        np.ascontiguousarray(graph.cells, dtype=np.int64), np.ascontiguousarray(swappers, dtype=np.uint8))
            _pibt.shield_on_fields(np.ascontiguousarray(positions), pool, offsets, width, border, index, index.shape[1],
                                   keyed_uniforms(NUM_ACTIONS, seed, int(Stream.PIBT), ids, step), np.ascontiguousarray(preference, dtype=np.float64),
                                   _decision_indices(priorities, ids), graph.num_cells, int(UNREACHABLE), actions, firsts, *swap)
            return actions, firsts
        compiled = not swapping  # (the step of precomputed next cells has no swap rule)
    here = graph.index[positions[:, 0], positions[:, 1]]
    ranking = CandidateOrder(distances, goals, seed, ids)
    if compiled:  # the same step in one call of the extension
        cells, distance, draws = ranking.keys(here, step)
        target, firsts = np.empty(n, dtype=np.int64), np.empty(n, dtype=np.int64)
        _pibt.shield(np.ascontiguousarray(here, dtype=np.int64), np.ascontiguousarray(cells, dtype=np.int64), np.ascontiguousarray(distance),
                     np.ascontiguousarray(draws), np.ascontiguousarray(preference, dtype=np.float64),
                     _decision_indices(priorities, ids), ranking.num_cells, int(UNREACHABLE), target, firsts)
    else:
        candidates, occupant = ranking.rank(here, step, preference)
        swap = _swap_rule(distances, goals, swappers, candidates) if swapping else None
        with deep_recursion(n):
            target = joint_move(here.tolist(), decision_order(priorities, ids), candidates, occupant, [-1] * n, rotations=False, swap=swap)
        firsts = np.array([row[0] for row in candidates], dtype=np.int64)
    return _actions_into(graph.cells[np.asarray(target)], positions), _actions_into(graph.cells[firsts], positions)


def may_swap(tie_break: str, lifelong: bool, waits: np.ndarray) -> np.ndarray | None:
    """``(N,)`` bool: the agents that may start LaCAM*'s swap under the shield this step (``None``: none): in a
    lifelong run those denied their first choice ``STUCK_SWAP_AFTER`` steps in a row (``waits``), and with
    ``tie_break="pibt"`` in a one-shot run every agent (the shield fallback of ``"auto"`` for large teams never)."""
    waits = np.asarray(waits, dtype=np.float64)
    if lifelong:
        return waits >= STUCK_SWAP_AFTER
    return np.ones(len(waits), dtype=bool) if tie_break == "pibt" else None


class StuckFirst:
    """A lifelong team's way out of a gridlock, by PIBT's own rule: one agent at a time decides first.

    PIBT's priority, the steps since the agent's last arrival, is the same for agents that never arrived,
    and the keyed fractions then decide in the same order every step. In a one-lane dead end packed
    with agents going both ways, the agent deciding first can be one whose every push fails, and nobody
    moves again. So when the settled joint move leaves an agent in place that has been denied its first
    choice ``after`` steps in a row, the step is settled again with that agent first (above every other
    priority; the longest denied first, at most ``tries`` of them); the first that moves then keeps the
    first place until it arrives (its goal changes), leaves the team, or is denied ``after`` steps in a row
    again. As the highest priority, it pushes the agents in its way ahead of it out of the corridor.

    Measured (guided PIBT, 21x21 mazes, 16 instances a seed): on seeds 5-7, which no setting was chosen on,
    1.88, 1.62 and 0.81 agents a run without an arrival with 64 agents became 0.06, 0.12 and 0, and the
    throughput rose (1.220, 1.148 and 1.113 arrivals a step to 1.266, 1.176 and 1.153); the 32 agents starved
    none either way. Over seeds 10-49 (640 runs a set) the starved agents were 34 and 315 without it, 12 and
    207 with it (32 and 64 agents): fewer, not none (the model card has every seed).
    """

    def __init__(self, after: int = STUCK_FIRST_AFTER, tries: int = STUCK_FIRST_TRIES) -> None:
        self.after, self.tries = int(after), int(tries)
        self.agent: int | None = None  # the agent id put first, and its goal then
        self.goal: tuple[int, int] | None = None

    def clear(self) -> None:
        self.agent, self.goal = None, None

    def settle(self, settle, ids: np.ndarray, cells: np.ndarray, goals: np.ndarray, priorities: np.ndarray, waits: np.ndarray) -> tuple:
        """``settle(priorities) -> (actions (N,), *rows)``, with the agent put first ranked above every other
        priority; ``waits``: each agent's steps in a row denied its first choice, before this step."""
        ids = np.asarray(ids, dtype=np.int64)
        goals = np.asarray(goals, dtype=np.int64).reshape(-1, 2)
        waits = np.asarray(waits, dtype=np.float64)
        priorities = np.asarray(priorities, dtype=np.float64)
        rows = np.flatnonzero(ids == self.agent) if self.agent is not None else np.zeros(0, dtype=np.int64)
        if len(rows) != 1 or tuple(goals[rows[0]].tolist()) != self.goal or waits[rows[0]] >= self.after:
            self.clear()  # arrived, gone, or stuck even when first
            rows = np.zeros(0, dtype=np.int64)

        def first(row: int) -> np.ndarray:
            ranked = priorities.copy()
            ranked[row] = priorities.max() + 1.0
            return ranked

        result = settle(first(int(rows[0])) if len(rows) else priorities)
        if self.agent is not None:
            return result
        off = np.any(np.asarray(cells, dtype=np.int64).reshape(-1, 2) != goals, axis=1)
        stuck = np.flatnonzero((waits >= self.after) & (np.asarray(result[0]) == STAY) & off)
        for row in sorted(stuck.tolist(), key=lambda r: (-waits[r], int(ids[r])))[: self.tries]:
            tried = settle(first(row))
            if tried[0][row] != STAY:
                self.agent, self.goal = int(ids[row]), tuple(goals[row].tolist())
                return tried
        return result


class Revisits:
    """The configurations each team has stood on since its goals last changed, for ``avoid_revisits``.

    A one-step rule has no memory, and in corridors that is how it fails: a few agents step back and forth
    between the same configurations for ever (two following each other a cell forth and a cell back; four
    round a junction), the rest of the team waiting on its goals. LaCAM never enters a configuration
    twice; the shield keeps as much of that as one step can: a joint move that returns a team to a
    configuration it stood on is settled again in other orders. ``groups`` teams of equal size side by
    side in one batch (the trainer's worlds) each have their own memory; a configuration is its cells'
    bytes' 16-byte BLAKE2b digest, the same in every process."""

    def __init__(self, groups: int = 1) -> None:
        self.groups = int(groups)
        self.seen: list[set[bytes]] = [set() for _ in range(self.groups)]
        self._team: bytes | None = None

    def clear(self, groups=None) -> None:
        """Forget every configuration of ``groups`` (all when None)."""
        for group in range(self.groups) if groups is None else np.unique(np.asarray(groups, dtype=np.int64)).tolist():
            self.seen[group].clear()

    def _keys(self, cells: np.ndarray) -> list[bytes]:
        blocks = np.ascontiguousarray(cells, dtype=np.int64).reshape(self.groups, -1)
        return [hashlib.blake2b(block.tobytes(), digest_size=16).digest() for block in blocks]

    def note(self, cells: np.ndarray, team: bytes | None = None) -> None:
        """Remember the configuration the teams stand on; ``team`` (optional): the bytes of who they are and
        where they go, and a change of it forgets everything first (a new goal: a new instance)."""
        if team is not None and team != self._team:
            self.clear()
            self._team = team
        for seen, key in zip(self.seen, self._keys(cells)):
            if len(seen) >= REVISIT_MEMORY:
                seen.clear()
            seen.add(key)

    def returns(self, cells: np.ndarray) -> np.ndarray:
        """``(groups,)`` bool: would standing on ``cells`` return each team to a configuration it stood on?"""
        return np.array([key in seen for seen, key in zip(self.seen, self._keys(cells))], dtype=bool)


def avoid_revisits(settle, revisits: Revisits | None, on_goal: np.ndarray, priorities: np.ndarray, swappers: np.ndarray | None, *,
                   seed: int, step: int, agent_ids: np.ndarray) -> tuple:
    """The shield's joint move, not back to a configuration a team stood on (``Revisits``) where another order finds one.

    ``settle(priorities, swappers)`` settles every team: ``(next cells (N, ...), *other per-agent rows)``. For
    each team whose next cells ``revisits`` has seen, it settles again up to ``REVISIT_TRIES`` times, the
    team's agents off their goals (``on_goal``) deciding first in an order keyed by ``(seed,
    Stream.REVISIT, agent id, step, try)``, every other try without swaps; the first try that leads the team
    somewhere new gives its rows, and a team that every try returns keeps the first move."""
    result = settle(priorities, swappers)
    if revisits is None:
        return result
    again = revisits.returns(result[0])
    if not again.any():
        return result
    result = tuple(np.array(rows, copy=True) for rows in result)
    ids = np.asarray(agent_ids, dtype=np.int64)
    size = len(ids) // revisits.groups
    priorities = np.asarray(priorities, dtype=np.float64)
    off = ~np.asarray(on_goal, dtype=bool)
    top = float(priorities.max()) + 1.0
    for attempt in range(REVISIT_TRIES):
        draws = keyed_uniform(seed, int(Stream.REVISIT), ids, step, attempt)
        ranks = np.argsort(np.argsort(draws, kind="stable"), kind="stable")  # distinct whole numbers: the fractions added later break no tie
        tried = settle(np.where(np.repeat(again, size) & off, top + ranks, priorities), swappers if attempt % 2 == 0 else None)
        fresh = again & ~revisits.returns(tried[0])
        if fresh.any():
            rows = np.repeat(fresh, size)
            for kept, new in zip(result, tried):
                kept[rows] = np.asarray(new)[rows]
            again &= ~fresh
            if not again.any():
                break
    return result


def by_guide_cost(costs: np.ndarray) -> np.ndarray:
    """``(N, 5)``: a shield preference from guide costs (``guidance.CongestionGuidance.costs``): the lower the
    cost, the higher; zero (never a candidate) where the cost is ``UNREACHABLE``."""
    return np.where(costs < UNREACHABLE, float(UNREACHABLE) - costs, 0.0)


def guided_preference(guidance: CongestionGuidance, ids: np.ndarray, cells: np.ndarray, goals: np.ndarray) -> np.ndarray:
    """The guided floors' preference this step (no policy: ``pibt-guided``, one-shot and lifelong): the guides
    brought to the team's cells, then ``by_guide_cost``."""
    return by_guide_cost(guidance.step_costs(ids, cells, goals))


def _swap_rule(distances: DistanceCache, goals: np.ndarray, swappers: np.ndarray | None, candidates: list[list[int]] | None) -> SwapRule:
    """The swap rule of a team on grid ``goals`` whose ranked cells are ``candidates`` (None: no such check;
    ``swappers``: who may start a swap, None: every agent), each agent's distances read a cell at a time from
    ``distances``."""
    graph = distances.graph
    goals = np.asarray(goals, dtype=np.int64).reshape(-1, 2)
    slots = distances.slots(goals)
    return SwapRule(graph.adjacency(), graph.index[goals[:, 0], goals[:, 1]].tolist(), lambda agent: _FieldReader(distances, int(slots[agent])),
                    eligible=None if swappers is None else np.asarray(swappers, dtype=bool).tolist(), candidates=candidates)


class _FieldReader:
    """One goal's BFS distances over compact cell ids, read a cell at a time (the swap rule reads a few cells
    per check: no whole field is copied or kept)."""

    __slots__ = ("distances", "slot", "cells")

    def __init__(self, distances: DistanceCache, slot: int) -> None:
        self.distances, self.slot, self.cells = distances, slot, distances.graph.cells

    def __getitem__(self, cell: int) -> int:
        row, col = self.cells[cell]
        return int(self.distances.at(self.slot, np.array([row]), np.array([col]))[0])


def _actions_into(targets: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """The action that takes each agent from ``positions`` to the neighbouring (or same) cell ``targets``."""
    delta = targets - positions + 1
    return _ACTION_OF_DELTA[delta[:, 0], delta[:, 1]]


def own_priorities(rule: str, distances: DistanceCache, cells: np.ndarray, goals: np.ndarray, values: np.ndarray,
                   counters: np.ndarray, waits: np.ndarray) -> np.ndarray:
    """Each agent's priority for the shield, from what the agent itself knows (``rule``):

    - ``"distance"`` (the default): the BFS distance to the goal plus the steps in a row the agent did
      not get its first choice (``waits``), so that a blocked agent eventually outranks whoever blocks it;
    - ``"value"``: the negated value (the critic knows who is in trouble) plus the same waits;
    - ``"pibt"``: PIBT's own, the steps since the agent was last on its goal (``counters``).
    The shield adds each agent's keyed fraction, so that no two priorities are equal.
    """
    if rule == "pibt":
        return np.asarray(counters, dtype=np.float64)
    if rule == "distance":
        base = distances.distances(np.asarray(goals, dtype=np.int64), np.asarray(cells, dtype=np.int64)).astype(np.float64)
    else:
        base = -np.asarray(values, dtype=np.float64)
    return base + np.asarray(waits, dtype=np.float64)


def next_counters(counters: np.ndarray, on_goal: np.ndarray) -> np.ndarray:
    """Steps since last on the goal: zero on it, one more off it."""
    return np.where(on_goal, 0.0, np.asarray(counters, dtype=np.float64) + 1.0)


def next_waits(waits: np.ndarray, outcome: np.ndarray) -> np.ndarray:
    """One more for each agent that did not get its first choice this step, zero for the others."""
    return np.where(np.asarray(outcome) != NO_CONFLICT, np.asarray(waits, dtype=np.float64) + 1.0, 0.0)


def settle_with_shield(distances: DistanceCache, cells: np.ndarray, goals: np.ndarray, policies: np.ndarray, proposed: np.ndarray,
                       priorities: np.ndarray, *, seed: int, step: int, agent_ids: np.ndarray, sampled: bool = True,
                       order: str = "policy", costs: np.ndarray | None = None, swappers: np.ndarray | None = None,
                       revisits: Revisits | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The collision shield of a team: ``(actions, outcome)`` (``tie_breaking``'s outcome codes).

    Each agent's candidates: its drawn proposal first, then its other actions in a keyed order sampled
    from its policy without replacement (Gumbel top-k keyed by ``(seed, agent id, step)``), or, with
    ``sampled=False`` (greedy), in order of probability; ``order="closer"`` reorders them by distance
    first (``closer_first``). ``priorities`` are the agents' own (``own_priorities``), to which each
    agent's keyed fraction is added. ``revisits`` (optional, the teams' memory, ``Revisits``): a joint move
    that would return a team to a configuration it stood on is settled again in other orders
    (``avoid_revisits``; the candidates stay as ranked).
    """
    ids = np.asarray(agent_ids, dtype=np.int64)
    cells = np.asarray(cells, dtype=np.int64).reshape(-1, 2)
    preference = shield_preference(policies, proposed, seed=seed, step=step, agent_ids=ids, sampled=sampled)
    preference = ordered(preference, order, proposed, distances, cells, goals, costs)
    fractions = priority_fractions(seed, ids)

    def settle(own: np.ndarray, may_swap: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        actions, first = shield(distances, cells, goals, preference, np.asarray(own, dtype=np.float64) + fractions, seed=seed, step=step,
                                agent_ids=ids, swappers=may_swap)
        return cells + ACTION_DELTAS[actions], actions, _OUTCOME_OF[first, actions]

    _, actions, outcome = avoid_revisits(settle, revisits, np.all(cells == np.asarray(goals).reshape(-1, 2), axis=1), priorities, swappers,
                                         seed=seed, step=step, agent_ids=ids)
    return actions, outcome


def shield_preference(policies: np.ndarray, proposed: np.ndarray, *, seed: int, step: int, agent_ids: np.ndarray, sampled: bool = True) -> np.ndarray:
    """``(N, 5)``: how the shield ranks each agent's actions: its proposal first (+inf), then the others by a
    keyed sample from its policy without replacement (``sampled``) or by probability; zero stays zero."""
    ids = np.asarray(agent_ids, dtype=np.int64)
    preference = np.array(policies, dtype=np.float64, copy=True)
    if sampled:  # p * exp(Gumbel noise): sorting by it samples without replacement (zeros stay zero)
        u = np.minimum(np.maximum(keyed_uniforms(NUM_ACTIONS, seed, int(Stream.PIBT), ids, step, 1), 1e-300), 1.0 - 1e-16)  # clip
        preference = preference * np.exp(-np.log(-np.log(u)))
    preference[np.arange(len(preference)), np.asarray(proposed, dtype=np.int64)] = np.inf  # the proposal first
    return preference


def ordered(preference: np.ndarray, order: str, proposed: np.ndarray, distances: DistanceCache, cells: np.ndarray, goals: np.ndarray,
            costs: np.ndarray | None = None) -> np.ndarray:
    """``preference`` (``shield_preference``'s) in the candidate order ``order`` (``CANDIDATE_ORDERS``): as it is
    for "policy", ``closer_first`` for "closer", and ``closer_first`` on the guide ``costs`` for "guided"."""
    if order == "policy":
        return preference
    return closer_first(preference, proposed, distances, cells, goals, costs if order == "guided" else None)


def closer_first(preference: np.ndarray, proposed: np.ndarray, distances: DistanceCache, cells: np.ndarray, goals: np.ndarray,
                 costs: np.ndarray | None = None) -> np.ndarray:
    """``(N, 5)``: the candidate order ``"closer"``: an agent's proposal first when it does not take the agent
    farther from its goal, then its moves by distance to the goal (nearest first), the policy's order
    (``preference``) among equally near ones; moves off the map or into obstacles, and those ``preference``
    leaves out (0: a row whose policy is all on stay never moves), are left out (0).

    Measured in lifelong runs (``benchmarks``: the warehouse, mazes, random worlds, rooms) it keeps the
    learned order where it cannot cost a step and the distance order where traffic is dense, so the
    policy breaks the ties plain PIBT breaks by a keyed draw.

    With ``costs (N, 5)`` (the guide costs of ``guidance.CongestionGuidance``), the candidate order
    ``"guided"``: the moves by guide cost (lowest first), the policy's order among equal costs, and no
    proposal first: keeping the proposal first, as ``"closer"`` does, measured lower on the lifelong warehouse
    with 128 agents, the 21x21 mazes with 64 and random 20x20 worlds with 64 (8 instances each, seed 0:
    3.196, 1.252 and 3.440 arrivals a step against 3.247, 1.311 and 3.738)."""
    cells = np.asarray(cells, dtype=np.int64).reshape(-1, 2)
    rank = np.argsort(np.argsort(-np.asarray(preference, dtype=np.float64), axis=1, kind="stable"), axis=1, kind="stable")  # 0: the policy's first
    if costs is not None:
        distance = np.asarray(costs, dtype=np.float64)
        order = np.lexsort((rank, distance), axis=-1)  # per row: by cost, then the policy
        score = np.empty_like(distance)
        np.put_along_axis(score, order, np.broadcast_to(np.arange(NUM_ACTIONS, 0, -1, dtype=np.float64), distance.shape), axis=1)
        return np.where((distance < UNREACHABLE) & (np.asarray(preference) > 0), score, 0.0)
    slots = distances.slots(np.asarray(goals, dtype=np.int64).reshape(-1, 2))
    around = cells[:, None, :] + ACTION_DELTAS[None]
    distance = distances.at(slots[:, None], around[..., 0], around[..., 1]).astype(np.float64)  # (UNREACHABLE off the map)
    score = (float(UNREACHABLE) - distance) * 8.0 + (NUM_ACTIONS - rank)
    rows = np.arange(len(cells))
    proposed = np.asarray(proposed, dtype=np.int64)
    keep = distance[rows, proposed] <= distance[:, STAY]
    score[rows[keep], proposed[keep]] = np.inf
    return np.where((distance < UNREACHABLE) & (np.asarray(preference) > 0), score, 0.0)


def outcome_codes(first: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """The shield's outcome of each agent: its first choice, pushed aside, or denied (``tie_breaking``'s codes)."""
    return _OUTCOME_OF[np.asarray(first, dtype=np.int64), np.asarray(actions, dtype=np.int64)]


def run_pibt(distances: DistanceCache, starts: np.ndarray, goals: np.ndarray, max_steps: int, seed: int, rotations: bool = True,
             swap: bool = False, revisits: bool = False, guided: bool = False) -> tuple[np.ndarray, bool]:
    """Plain PIBT (candidates by distance) from ``starts``: ``(T + 1, N)`` compact ids and whether all ended on goal.

    Stops at the first step where every agent is on its goal, or after ``max_steps`` steps. ``swap``: every
    agent may start LaCAM*'s swap (``SwapRule``), and ``revisits``: no joint move back to a configuration the
    team stood on where another order finds one (``avoid_revisits``), as under the shield alone
    (``Planner(tie_break="pibt")``). ``guided``: candidates by guide cost (``guidance.CongestionGuidance``,
    the candidate order ``"guided"`` without a policy), BFS distance among equal ones.
    """
    graph = distances.graph
    starts = np.asarray(starts, dtype=np.int64).reshape(-1, 2)
    goals = np.asarray(goals, dtype=np.int64).reshape(-1, 2)
    n = len(starts)
    goal_ids = graph.index[goals[:, 0], goals[:, 1]]
    ranking = CandidateOrder(distances, goals, seed)
    # (no candidate check: by distance alone every free neighbour of an agent is among its candidates)
    rule = _swap_rule(distances, goals, None, None) if swap else None
    everyone = np.ones(n, dtype=bool) if swap else None
    memory = Revisits() if revisits else None
    guidance = CongestionGuidance(distances) if guided else None
    ids = np.arange(n)
    fraction = priority_fractions(seed, ids)
    priority = fraction.copy()
    position = graph.index[starts[:, 0], starts[:, 1]]
    history = [position]
    with deep_recursion(n):
        solved = bool((position == goal_ids).all())
        step = 0
        while not solved and step < max_steps:
            on_goal = position == goal_ids
            priority = next_priorities(priority, on_goal, fraction)
            preference = None if guidance is None else guided_preference(guidance, ids, graph.cells[position], goals)
            candidates, occupant = ranking.rank(position, step, preference)

            def settle(priorities, swappers):
                order = decision_order(priorities)
                return (np.array(joint_move(position.tolist(), order, candidates, occupant, [-1] * n, rotations, swap=rule if swappers is not None else None),
                                 dtype=np.int64),)

            if memory is not None:
                memory.note(position)
            position, = avoid_revisits(settle, memory, on_goal, priority, everyone, seed=seed, step=step, agent_ids=ids)
            history.append(position)
            step += 1
            solved = bool((position == goal_ids).all())
    return np.stack(history), solved


def solve_reference(instance, max_steps: int) -> tuple[np.ndarray, bool]:
    """The PIBT baseline as a reference planner of ``scrimp-eval``: ``(paths (T + 1, N, 2), solved)``.

    The same rules as the shield (no rotations), candidates by distance to the goal alone.
    """
    distances = DistanceCache(instance.grid)
    ids, solved = run_pibt(distances, instance.starts, instance.goals, max_steps, seed=0, rotations=False)
    return distances.graph.cells[ids], solved


def solve_reference_guided(instance, max_steps: int) -> tuple[np.ndarray, bool]:
    """The floor of the shield alone with the candidate order ``"guided"`` as a reference planner (``pibt-guided``):
    PIBT by guide cost (``guidance.CongestionGuidance``) with LaCAM*'s swap for every agent and no return to a
    configuration, the rules of ``Planner(tie_break="pibt", candidate_order="guided")`` without the policy
    (``scrimp-eval --lifelong``'s ``pibt-guided`` is its lifelong form, ``lifelong.GuidedPIBTStepper``)."""
    distances = DistanceCache(instance.grid)
    ids, solved = run_pibt(distances, instance.starts, instance.goals, max_steps, seed=0, rotations=False, swap=True, revisits=True, guided=True)
    return distances.graph.cells[ids], solved


def solve_reference_swap(instance, max_steps: int) -> tuple[np.ndarray, bool]:
    """The floor of the shield alone as a reference planner (``pibt-swap``): the PIBT baseline with LaCAM*'s swap
    for every agent and no return to a configuration the team stood on (``avoid_revisits``), candidates by
    distance alone (the shield's rules without the policy)."""
    distances = DistanceCache(instance.grid)
    ids, solved = run_pibt(distances, instance.starts, instance.goals, max_steps, seed=0, rotations=False, swap=True, revisits=True)
    return distances.graph.cells[ids], solved
