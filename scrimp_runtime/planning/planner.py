"""``Planner``: the fleet manager's API to SCRIMP (numpy + onnxruntime, no torch).

>>> from scrimp_runtime import GridMap, Planner, AgentObservation
>>> planner = Planner(GridMap.builtin("warehouse"), seed=0)      # model=None: the bundled model
>>> decisions = planner.step({7: ((1, 4), (10, 2)), 9: AgentObservation(cell=(0, 0), goal=(4, 5))})
>>> sorted(decisions)
[7, 9]
>>> decisions[7].next_cell in [(1, 4), (0, 4), (2, 4), (1, 3), (1, 5)]   # one move (or none) from (1, 4)
True

Cells are ``(row, col)``, row 0 at the top. Each call takes every agent's reported cell and goal,
builds all observations in one batch, runs the encoder, comm and heads graphs once for the team, draws
actions, and settles them into one joint move: by default with a real-time LaCAM lookahead over the
policy (``scrimp_runtime.planning.lookahead``), or with the PIBT collision shield
(``scrimp_runtime.planning.pibt``), or with the paper's value-based tie-breaking
(``scrimp_runtime.planning.tie_breaking``), whose value callback runs the encoder and heads only for
the agents a hypothesis affects. The returned joint move never has a vertex, swap or rotation
conflict and never enters an obstacle.

Per agent id the planner keeps the recurrent state (LSTM ``h, c``, last message), the episodic buffer
and the last action and rewards. An agent reported somewhere other than where its last decision led
(its executor held it back) is taken to have stayed: its last-action input becomes "stay". A new id starts fresh; an id that is not reported is forgotten; a
changed goal starts that agent's episode anew (recurrent state, buffer and history reset), as a new
episode does in training. Randomness is keyed by ``(seed, agent id, step)`` and by the conflict, so a
process that runs one agent can reproduce these decisions.

Bad input raises ``PlannerInputError`` (a ``ScrimpError``) naming the agent and field; nothing of
the planner's state changes then.
"""
from __future__ import annotations

import dataclasses
import time
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from ..world.distance import DistanceCache
from ..world.episodic_buffer import EpisodicBuffer
from ..errors import ScrimpError, integer_array
from ..world.grid import GridMap
from ..world.keyed_random import Stream, keyed_uniforms
from ..world.metrics import EpisodeMetrics, EpisodeRecorder
from .model import Model, load_model
from ..world.observation import build_observations
from ..world.rewards import RewardConfig, blocking_counts, extrinsic_rewards
from ..world.rules import STAY, check_joint_move, move_targets
from ..world.scenario import validate_agents
from ..world.hypothesis import DecisionState
from .guidance import CongestionGuidance
from .lookahead import COMPILED_MAX_FIELD_ENTRIES, DEFAULT_NODE_BUDGET, RealTimeLaCAM
from .pibt import (CANDIDATE_ORDERS, DEFAULT_CANDIDATE_ORDER, DEFAULT_SHIELD_PRIORITY, SHIELD_ORDER, SHIELD_PRIORITIES, SHIELD_PRIORITY, Revisits, StuckFirst,
                   _actions_into, may_swap, next_counters, next_waits, ordered, outcome_codes, own_priorities, priority_fractions, settle_with_shield, shield_preference)
from .tie_breaking import (NO_CONFLICT, OUTCOME_NAMES, Conflict, TIE_BREAK_MODES, TieBreakResult, draw_actions, holds_goals, resolve_conflicts,
                           row_keys)

try:
    from . import _inputs
except ImportError:  # built without a C compiler: _plain_arrays reads the inputs in Python
    _inputs = None

SETTLE_MODES = ("pibt",) + TIE_BREAK_MODES + ("lacam", "auto")  # the PIBT collision shield, the paper's modes, the real-time LaCAM, the job's
DEFAULT_TIE_BREAK = "auto"  # of Planner and every CLI (chosen by measurement: the model card); the Zenoh agents settle "auto" as "lacam"
# "auto": what measured best for the job: the lookahead while every agent keeps its goal (one-shot), the shield with PIBT's
# priorities and the congestion-aware candidate order once agents get new goals (lifelong) -- (mode, shield priority, order)
AUTO_ONE_SHOT = ("lacam", "distance", "policy")  # (the shield for teams whose agents x free cells pass lookahead.COMPILED_MAX_FIELD_ENTRIES)
AUTO_LIFELONG = ("pibt", "pibt", "guided")
SHIELD = ("pibt", SHIELD_PRIORITY, SHIELD_ORDER)  # tie_break="pibt", the shield alone (pibt.SHIELD_PRIORITY's note)


MAX_AGENT_ID = 2**63 - 1  # ids are int64 inside
TILED_COMM_AGENTS = 2048  # from this many agents with a comm_radius, the comm block runs tile by tile (Planner._tiled_comm)
_PLAIN_INTS = frozenset({int, np.int64, np.int32, np.int16, np.int8, np.uint32, np.uint16, np.uint8})  # fit int64 exactly
_PAIRS = frozenset({tuple, list})


class PlannerInputError(ScrimpError):
    """An observation the planner refuses (the message names the agent and the field)."""


@dataclass(frozen=True)
class AgentObservation:
    """What a fleet manager reports of one agent: its current cell and its goal, both ``(row, col)``."""

    cell: tuple[int, int]
    goal: tuple[int, int]


@dataclass(frozen=True)
class Decision:
    """What ``Planner.step`` decided for one agent this step.

    - ``action``: 0 stay, 1 up (row - 1), 2 down (row + 1), 3 left (col - 1), 4 right (col + 1);
    - ``next_cell``: the ``(row, col)`` the agent is to enter (its cell when it stays);
    - ``probabilities``: the policy over the five actions, ``value`` = ``value_ex`` + w ``value_in``
      (the extrinsic and intrinsic value heads; w is 0 until the intrinsic reward was trained);
    - ``blocking``: the network's estimate that this agent blocks another;
    - ``conflict``: a ``Conflict``, how this step's conflicts went for the agent. It is a ``str`` that
      is false only for ``Conflict.NONE``: ``"none"`` (it got its first choice), ``"won"`` (it was in
      a conflict and keeps its proposal), ``"lost: took an alternative"``, ``"lost: stayed"``,
      ``"stopped"`` (the ``"stop"`` ablation) and ``"pushed aside"`` (the shield moved it off its
      cell, or off its goal, for a higher-priority agent).
    """

    action: int  # 0 stay, 1 up, 2 down, 3 left, 4 right
    next_cell: tuple[int, int]
    probabilities: np.ndarray  # (5,) the policy
    value: float  # V_ex + w V_in
    value_ex: float
    value_in: float
    blocking: float  # the network's estimate that this agent blocks another
    conflict: Conflict  # a str: "none" (false), "won", "lost: took an alternative", "lost: stayed", "stopped", "pushed aside"

    def __eq__(self, other: object) -> bool:
        """Field by field, the policy's five numbers included (the generated ``==`` raised on the array)."""
        if type(other) is not Decision:
            return NotImplemented
        return all(np.array_equal(getattr(self, f.name), getattr(other, f.name)) if f.name == "probabilities"
                   else getattr(self, f.name) == getattr(other, f.name) for f in dataclasses.fields(Decision))

    __hash__ = None  # a policy array has no hash (as before: hashing a Decision raised TypeError)


@dataclass
class Forward:
    """The network's outputs for some agents of a team, and the action each proposes."""

    proposed: np.ndarray  # (R,) keyed draw (or argmax) from the policy
    policies: np.ndarray  # (R, 5)
    values: np.ndarray  # (R,) V_ex + w V_in
    value_ex: np.ndarray
    value_in: np.ndarray
    blocking: np.ndarray
    message: np.ndarray  # (R, M) sent at the next step
    h_next: np.ndarray  # (R, H)
    c_next: np.ndarray
    fused: np.ndarray  # (R, M)
    encoded_rows: int = 0  # rows whose encoder outputs came from ``EncodedRows``


@dataclass
class Team:
    """What settling a step needs of every agent of the team (sorted by id)."""

    proposed: np.ndarray  # (N,)
    policies: np.ndarray  # (N, 5)
    values: np.ndarray  # (N,)
    h_next: np.ndarray  # (N, H)
    c_next: np.ndarray  # (N, H)
    fused: np.ndarray  # (N, M)
    buffer: EpisodicBuffer  # the N agents' episodic buffers (stepped by settle)
    priorities: np.ndarray | None = None  # (N,) each agent's own priority this step (the shield's order; see own_priorities)
    costs: np.ndarray | None = None  # (N, 5) each agent's guide cost at each action's cell (candidate order "guided")
    swappers: np.ndarray | None = None  # (N,) bool: the agents that may start a swap under the shield (Planner.swappers)
    waits: np.ndarray | None = None  # (N,) steps in a row each agent was denied its first choice: in lifelong runs the shield's
    # way out of a gridlock reads them (pibt.StuckFirst; None: not used, as in a Zenoh fleet, which lacks the team's history)


class EncodedRows:
    """Encoder outputs of the hypothetical rows the tie-breaking valued in a step, found by their inputs.

    An agent whose hypothetical next state came true (its conflict went the way of that hypothesis and
    its neighbours moved as assumed) meets, at the next step, the very observation, vector and
    recurrent state the tie-breaking already encoded. ``Planner.step`` then takes that row's encoder
    outputs from here instead of encoding it again. A row is taken only when all four inputs are the
    same bytes, so its outputs are the encoder's own for it, bit for bit (the graphs encode rows
    independently of the batch). Under guided traffic on 30% obstacles about a third of the rows of a
    128-agent step are found, an eighth at 16 agents (paper-size network, ``docs/performance.md``).
    """

    def __init__(self) -> None:
        self._rows: dict[bytes, int] = {}  # observation and vector bytes -> row of the arrays below
        self._chunks: list[tuple[np.ndarray, ...]] = []  # (h, c, feat, h_next, c_next) of each encoder call
        self._stored = 0  # rows in the chunks
        self._arrays: tuple[np.ndarray, ...] | None = None

    def __len__(self) -> int:
        return len(self._rows)

    def add(self, obs: np.ndarray, vec: np.ndarray, h: np.ndarray, c: np.ndarray, feat: np.ndarray, h_next: np.ndarray, c_next: np.ndarray) -> None:
        """Remember one encoder call's rows: its inputs ``obs, vec, h, c`` and outputs ``feat, h_next, c_next``."""
        for k, key in enumerate(row_keys(obs, vec).tolist(), start=self._stored):
            self._rows.setdefault(key, k)
        self._chunks.append((h, c, feat, h_next, c_next))
        self._stored += len(h)
        self._arrays = None

    def find(self, obs: np.ndarray, vec: np.ndarray, h: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, tuple[np.ndarray, ...]] | None:
        """``(found, (feat, h_next, c_next))``: which rows of the batch were encoded with these very
        inputs, and their outputs (rows of the found ones, in order); ``None`` when none was."""
        get = self._rows.get
        at = [get(key, -1) for key in row_keys(obs, vec).tolist()]
        if max(at, default=-1) < 0:
            return None
        if self._arrays is None:
            self._arrays = tuple(np.concatenate(part) for part in zip(*self._chunks))
        known_h, known_c, *outputs = self._arrays
        at = np.array(at, dtype=np.int64)
        found = at >= 0
        rows = at[found]
        same = lambda known, given: np.all(known[rows].view(np.uint32) == given[found].view(np.uint32), axis=1)  # bytes: -0.0 is not 0.0
        found[found] = same(known_h, h) & same(known_c, c)
        rows = at[found]
        return found, tuple(output[rows] for output in outputs)


@dataclass
class Settled:
    tie_break: object  # TieBreakResult
    actions: np.ndarray  # (N,) the conflict-free joint move
    executed: np.ndarray  # (N,) what each agent did (a bump into an obstacle is "stay")
    targets: np.ndarray  # (N, 2) where each agent ends
    reward_ex: np.ndarray  # (R,) the step's rewards of settle's rows (default all N), inputs of the next observation
    reward_in: np.ndarray  # (R,)
    buffer_distance: np.ndarray  # (R,)


@dataclass
class SolveResult:
    """What ``Planner.solve`` returns: every agent's cells ``(T + 1, N, 2)`` and actions ``(T, N)``, the
    episode's metrics and the mean planning time per step."""

    paths: np.ndarray  # (T + 1, N, 2)
    actions: np.ndarray  # (T, N)
    metrics: EpisodeMetrics
    seconds_per_step: float


class Planner:
    """SCRIMP's decentralized policy, run for a whole team in one process: one call per time step.

    ``Planner(grid, model=None, *, seed=None, ...)``:

    - ``grid``: the ``GridMap`` the agents move on (``GridMap.builtin``, ``from_movingai``, ``from_text``);
    - ``model``: a model package folder (written by ``scrimp-export``), a loaded ``Model``, or ``None``
      for the bundled model;
    - ``seed``: keys every random draw (policy samples, tie-breaking, episodic buffer); the same seed,
      ids and observations give the same decisions in any process;
    - ``greedy``: take each policy's most likely action instead of sampling it;
    - ``hold_goals``: an agent on its goal whose most likely action is "stay" stays rather than sampling
      (``tie_breaking.draw_actions``); ``None`` (default): on under the shield, off in the paper's modes
      (``tie_breaking.holds_goals``, which gives the measurements);
    - ``tie_break``: how proposals become one joint move: ``"auto"`` (the default: ``"lacam"`` while every
      agent keeps its goal, and from the first step a known agent reports a new goal, a lifelong run, the
      shield with ``"pibt"`` priorities, the ``"guided"`` order and swaps for agents stuck
      ``pibt.STUCK_SWAP_AFTER`` steps; the shield too for teams past ``lookahead.COMPILED_MAX_FIELD_ENTRIES``
      agents x free cells), ``"lacam"`` (a real-time LaCAM over the shield's PIBT, candidates at the team's
      configuration by the policy, kept across steps; ``lookahead_nodes`` configurations a step, 64, and
      ``lookahead_ms``, none: a time budget makes the moves depend on the CPU), ``"pibt"`` (the collision
      shield alone: PIBT's priorities, the candidate order ``"guided"``, and in one-shot runs every agent may
      start LaCAM*'s swap, in lifelong runs those stuck ``pibt.STUCK_SWAP_AFTER`` steps; a Zenoh fleet's agents,
      which have no guide costs, settle it by ``"closer"``), ``"value"`` (the paper's value-based tie-breaking), ``"random"`` or ``"stop"`` (its
      ablations); ``mode`` is the one settling now, ``lifelong`` whether the team is in a lifelong run;
    - ``lifelong``: ``None`` (found out, as above), ``True`` or ``False`` (fixed);
    - ``shield_priority``: the shield's and the lookahead's priority rule (``pibt.SHIELD_PRIORITIES``; None:
      the mode's);
    - ``candidate_order``: how the policy ranks an agent's cells under the shield and the lookahead:
      ``"policy"`` (the proposal, then the policy's sampled order) or ``"closer"`` (``pibt.closer_first``:
      the proposal when it does not move away from the goal, then by distance, the policy among ties) or
      ``"guided"`` (by the guide costs of ``guidance.CongestionGuidance``, which prices each move by the
      traffic planned against it, the policy among equal costs; kept by id across steps); None: the mode's;
    - ``comm_radius``: agents hear only those within this many cells (``None``: everyone);
    - ``threads``: onnxruntime threads (for the graphs they do not slow down, as ``Model`` measures at
      load: with the compact model, the encoder only) and distance searches at once;
      ``distance_cache_bytes``: the bound of the distance fields' memory (default 1 GiB).

    ``step(observations)`` takes ``{id: (cell, goal)}`` (or ``{id: AgentObservation}``) for every agent
    of the team and returns ``{id: Decision}``. Ids are integers in 0..2**63-1 and may change between
    calls: an id seen for the first time joins with a fresh state, an id left out has left and is
    forgotten, and an id reported with a new goal starts a new episode. Two agents may not report the
    same cell, and each goal must be reachable from its agent's cell; otherwise ``PlannerInputError``
    is raised and nothing changes. Two agents may share a goal (one pick station for several robots; the
    lifelong task streams of ``world.tasks`` give such goals): the joint moves stay conflict-free, so at
    most one of them stands on it at a time, and in a lifelong run the one that arrives gets its next goal
    and leaves the cell to the other. A team with a shared goal can never stand on all its goals at
    once, so ``solve(starts, goals)``, which runs a whole instance and reports the paper's metrics,
    refuses one; ``reset()`` forgets every agent.
    """

    def __init__(
        self,
        grid: GridMap,
        model: Model | str | None = None,
        *,
        seed: int | None = None,
        greedy: bool = False,
        hold_goals: bool | None = None,
        tie_break: str = DEFAULT_TIE_BREAK,
        shield_priority: str | None = None,
        candidate_order: str | None = None,
        lifelong: bool | None = None,
        comm_radius: float | None = None,
        naive_tie_break: bool = False,
        rewards: RewardConfig | None = None,
        threads: int = 1,
        distance_cache_bytes: int | None = None,
        lookahead_nodes: int = DEFAULT_NODE_BUDGET,
        lookahead_ms: float | None = None,
    ) -> None:
        if not isinstance(grid, GridMap):
            raise ScrimpError(f"grid must be a GridMap, got {type(grid).__name__}")
        if tie_break not in SETTLE_MODES:
            raise ScrimpError(f"tie_break must be one of {', '.join(SETTLE_MODES)}, got {tie_break!r}")
        if hold_goals is not None and not isinstance(hold_goals, (bool, np.bool_)):
            raise ScrimpError(f"hold_goals must be True, False or None (the mode's default), got {hold_goals!r}")
        if shield_priority is not None and shield_priority not in SHIELD_PRIORITIES:
            raise ScrimpError(f"shield_priority must be None (the mode's) or one of {', '.join(SHIELD_PRIORITIES)}, got {shield_priority!r}")
        if candidate_order is not None and candidate_order not in CANDIDATE_ORDERS:
            raise ScrimpError(f"candidate_order must be None (the mode's) or one of {', '.join(CANDIDATE_ORDERS)}, got {candidate_order!r}")
        if lifelong is not None and not isinstance(lifelong, (bool, np.bool_)):
            raise ScrimpError(f"lifelong must be True, False or None (found out: from the first new goal of a known agent), got {lifelong!r}")
        if comm_radius is not None and not (isinstance(comm_radius, (int, float)) and comm_radius > 0):
            raise ScrimpError(f"comm_radius must be None (global) or a positive number of cells, got {comm_radius!r}")
        if isinstance(lookahead_nodes, (bool, np.bool_)) or not isinstance(lookahead_nodes, (int, np.integer)) or lookahead_nodes < 1:
            raise ScrimpError(f"lookahead_nodes must be an integer >= 1, got {lookahead_nodes!r}")
        if lookahead_ms is not None and not (isinstance(lookahead_ms, (int, float)) and lookahead_ms > 0):
            raise ScrimpError(f"lookahead_ms must be None or a positive number of milliseconds, got {lookahead_ms!r}")
        if seed is not None and (not isinstance(seed, (int, np.integer)) or isinstance(seed, (bool, np.bool_)) or not 0 <= int(seed) < 2**64):
            raise ScrimpError(f"seed must be an integer in 0..2**64-1 or None, got {seed!r} (keyed draws use it as one 64-bit word)")
        self.grid = grid
        self.model = model if isinstance(model, Model) else load_model(model, threads)
        self.fov = self.model.info.fov
        self.seed = 0 if seed is None else int(seed)
        self.greedy = greedy
        self.tie_break = tie_break
        self.hold_goals = holds_goals(tie_break, hold_goals)
        self._asked = (shield_priority, candidate_order, None if lifelong is None else bool(lifelong))
        self.comm_radius = comm_radius
        self.naive_tie_break = naive_tie_break
        self.lookahead_nodes, self.lookahead_ms = int(lookahead_nodes), lookahead_ms
        self.rewards = rewards or RewardConfig()
        self.distances = DistanceCache(grid, padding=self.fov // 2 + 1, max_bytes=distance_cache_bytes, threads=threads)
        self.guidance: CongestionGuidance | None = None  # made when the candidate order is "guided"
        self._components = grid.components()
        self.intrinsic_weight = self.model.info.intrinsic_weight  # 0 until the intrinsic reward was trained (checked at load)
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Forget every agent (recurrent state, buffers, histories) and restart the step count."""
        info = self.model.info
        self.step_count = 0
        self._set_mode(bool(self._asked[2]))
        if self.guidance is not None:
            self.guidance.reset()
        self._search, self._search_key = None, None  # the lookahead's search ("lacam"), kept across steps
        self.ids = np.zeros(0, dtype=np.int64)
        self.goals = np.zeros((0, 2), dtype=np.int64)
        self.h = np.zeros((0, info.lstm_size), dtype=np.float32)
        self.c = np.zeros((0, info.lstm_size), dtype=np.float32)
        self.messages = np.zeros((0, info.message_size), dtype=np.float32)
        self.buffer = EpisodicBuffer(0)
        self.reward_ex = np.zeros(0, dtype=np.float32)
        self.reward_in = np.zeros(0, dtype=np.float32)
        self.buffer_distance = np.zeros(0, dtype=np.float32)
        self.last_actions = np.zeros(0, dtype=np.int64)
        self.expected_cells = np.zeros((0, 2), dtype=np.int64)
        self.counters = np.zeros(0, dtype=np.float64)  # per agent: steps since it was last on its goal
        self.waits = np.zeros(0, dtype=np.float64)  # per agent: steps in a row it did not get its first choice
        self.revisits = Revisits()  # the configurations the team stood on since its goals last changed (the shield's)
        self.stuck_first = StuckFirst()  # the agent a lifelong team's shield puts first to leave a gridlock (the shield's)
        self.encoded = EncodedRows()  # the encoder rows the last step's tie-breaking computed (EncodedRows)
        self.last_encoded_rows = 0  # rows the last step's forward pass took from them

    def _set_mode(self, lifelong: bool) -> None:
        """The settling of this step: ``mode`` (what settles: "auto" resolved), ``shield_priority`` and
        ``candidate_order`` (those asked for, else the mode's), and ``lifelong`` (whether the team is in it)."""
        priority, order, _ = self._asked
        if self.tie_break == "auto":
            mode, default_priority, default_order = AUTO_LIFELONG if lifelong else AUTO_ONE_SHOT
        elif self.tie_break == "pibt":
            mode, default_priority, default_order = SHIELD
        else:
            mode, default_priority, default_order = self.tie_break, DEFAULT_SHIELD_PRIORITY, DEFAULT_CANDIDATE_ORDER
        self.lifelong, self.mode = lifelong, mode
        self.shield_priority, self.candidate_order = priority or default_priority, order or default_order
        if self.candidate_order == "guided" and self.guidance is None:
            self.guidance = CongestionGuidance(self.distances)

    def _carry_state(self, ids: np.ndarray, cells: np.ndarray, goals: np.ndarray):
        """The per-agent state for this step's agents: kept for known ids with the same goal, fresh otherwise."""
        if self._same_team(ids, goals):
            return self._carry_everyone(cells, goals)  # the common step
        info = self.model.info
        n = len(ids)
        old = np.full(n, -1, dtype=np.int64)  # each agent's row in the last step's state (ids are sorted), -1: new
        if len(self.ids):
            found = np.minimum(np.searchsorted(self.ids, ids), len(self.ids) - 1)
            old = np.where(self.ids[found] == ids, found, -1)
        same_goal = old >= 0
        same_goal[same_goal] = np.all(self.goals[old[same_goal]] == goals[same_goal], axis=1)
        if not self.lifelong and self._asked[2] is None and bool(np.any((old >= 0) & ~same_goal)):
            self._set_mode(True)  # a known agent got a new goal: the team is in a lifelong run from now on
        keep, fresh = np.flatnonzero(same_goal), np.flatnonzero(~same_goal)
        h = np.zeros((n, info.lstm_size), dtype=np.float32)
        c = np.zeros_like(h)
        messages = np.zeros((n, info.message_size), dtype=np.float32)
        buffer = EpisodicBuffer(n, self.buffer.config)
        histories = [np.zeros(n, dtype=np.float32) for _ in range(3)] + [np.zeros(n, dtype=np.int64)]
        counters, waits = np.zeros(n), np.zeros(n)  # a fresh agent has waited for nothing
        h[keep], c[keep], messages[keep] = self.h[old[keep]], self.c[old[keep]], self.messages[old[keep]]
        buffer.positions[keep] = self.buffer.positions[old[keep]]
        buffer.sizes[keep] = self.buffer.sizes[old[keep]]
        if len(fresh):
            buffer.reset(cells[fresh], fresh)
        for target, source in zip(histories, (self.reward_ex, self.reward_in, self.buffer_distance, self.last_actions)):
            target[keep] = source[old[keep]]
        counters[keep], waits[keep] = self.counters[old[keep]], self.waits[old[keep]]
        counters = next_counters(counters, np.all(cells == goals, axis=1))
        # an agent that is not where its last decision led (held back by its executor) did not move
        held = keep[np.any(cells[keep] != self.expected_cells[old[keep]], axis=1)]
        histories[3][held] = STAY
        return h, c, messages, buffer, histories, (counters, waits)

    def _same_team(self, ids: np.ndarray, goals: np.ndarray) -> bool:
        """The team and its goals are the last step's."""
        # (both are the validated int64 arrays: equal bytes of equal length are equal arrays, at a tenth of np.array_equal's cost)
        return len(ids) == len(self.ids) and ids.tobytes() == self.ids.tobytes() and goals.tobytes() == self.goals.tobytes()

    def _carry_everyone(self, cells: np.ndarray, goals: np.ndarray):
        """``_carry_state`` when the team and its goals are the last step's: every agent keeps its state.
        The step commits nothing until it has decided: what it changes in place (the episodic buffer,
        the last actions) is a copy, the rest is read only and replaced at the commit."""
        last_actions = self.last_actions
        if cells.tobytes() != self.expected_cells.tobytes():  # (the common step: everyone is where its last decision led)
            last_actions = np.where(np.any(cells != self.expected_cells, axis=1), STAY, last_actions)  # held back by its executor: it did not move
        counters = next_counters(self.counters, np.all(cells == goals, axis=1))
        histories = [self.reward_ex, self.reward_in, self.buffer_distance, last_actions]
        return self.h, self.c, self.messages, self.buffer.copy(), histories, (counters, self.waits)

    # ------------------------------------------------------------------ the step
    def step(self, observations: Mapping, held=()) -> dict:
        """Decide one joint move for the reported agents: ``{id: Decision}`` (see the module docstring).

        ``held`` (optional, agent ids): agents that cannot move this step (paused for a person, stopped by a
        fault). They stay, and the others' moves are settled around them, as around a peer whose policy is
        all on "stay": none is planned into a held agent's cell. (Their network outputs are still computed
        and reported: they keep their recurrent state.)"""
        ids, cells, goals = self._validate(observations)
        hold = self._held_rows(ids, held)
        n = len(ids)
        if n == 0:
            self.reset()
            return {}
        step = self.step_count
        h, c, messages, buffer, histories, (counters, waits) = self._carry_state(ids, cells, goals)
        known, encoded = self.encoded, EncodedRows()
        out = self.forward(ids, cells, goals, messages, h, c, histories, np.arange(n), step, encoded=known)
        proposed, policies = out.proposed, out.policies
        if hold.any():  # (copies: the decisions report the network's own outputs)
            proposed, policies = proposed.copy(), policies.copy()
            proposed[hold], policies[hold] = STAY, np.eye(len(policies[0]))[STAY]
        priorities = self.own_priorities(cells, goals, out.values, counters, waits)
        costs = None
        if self.candidate_order == "guided":  # (its one reader; kept by id across steps, updated before the settling, as the step's inputs are valid)
            costs = self.guidance.step_costs(ids, cells, goals)
        swappers = self.swappers(waits)
        if self._settling_mode(n) == "pibt":  # (only the shield reads it: the team's configuration, whatever this step decides)
            self.revisits.note(cells, team=ids.tobytes() + goals.tobytes())
        team = Team(proposed, policies, out.values, out.h_next, out.c_next, out.fused, buffer, priorities, costs, swappers,
                    waits if self.lifelong else None)
        settled = self.settle(ids, cells, goals, team, step, encoded=None if self.naive_tie_break else encoded)

        # commit: nothing above changed the planner's state
        self.ids, self.goals = ids, goals
        self.h, self.c, self.messages, self.buffer = out.h_next, out.c_next, out.message, buffer
        self.reward_ex = settled.reward_ex
        self.reward_in = settled.reward_in
        self.buffer_distance = settled.buffer_distance
        self.last_actions = settled.executed
        self.expected_cells = settled.targets
        self.counters = counters
        self.waits = next_waits(waits, settled.tie_break.outcome)
        self.step_count = step + 1
        self.last_tie_break = settled.tie_break
        self.encoded, self.last_encoded_rows = encoded, out.encoded_rows
        columns = zip(ids.tolist(), settled.actions.tolist(), settled.targets.tolist(), out.policies.copy(), out.values.tolist(),
                      out.value_ex.reshape(-1).tolist(), out.value_in.reshape(-1).tolist(), out.blocking.reshape(-1).tolist(),
                      settled.tie_break.outcome.tolist())
        return _decisions(columns)

    def forward(self, ids, cells, goals, messages, h, c, histories, rows: np.ndarray, step: int, comm_mask=None,
                encoded: EncodedRows | None = None) -> Forward:
        """Observation, encoder, comm and heads for the agents ``rows`` of a team, and their proposals.

        ``ids, cells, goals, messages`` describe the whole team (sorted by id); ``h, c`` and the four
        ``histories`` (reward_ex, reward_in, buffer distance, last action) are those of ``rows``. A Zenoh
        agent calls this for its own row with the team it heard from; ``step`` calls it for everyone,
        with the rows the last step's tie-breaking encoded (``encoded``: rows found there are not
        encoded again; the outputs are the same).
        """
        model = self.model
        reward_ex, reward_in, buffer_distance, last_actions = histories
        obs, vec = build_observations(
            self.grid, self.distances, cells, goals, self.fov, viewers=rows,
            reward_ex_prev=reward_ex, reward_in_prev=reward_in, buffer_distance_prev=buffer_distance, last_actions=last_actions,
        )
        rank = np.arange(len(ids), dtype=np.int64) % model.info.agent_index_table
        tiled = comm_mask is None and self.comm_radius is not None and len(ids) >= TILED_COMM_AGENTS
        mask = None if tiled else self._comm_mask(cells) if comm_mask is None else comm_mask
        hit = encoded.find(obs, vec, h, c) if encoded else None
        if tiled:  # no team-wide mask: the comm block tile by tile (_tiled_comm)
            if hit is not None and hit[0].any():
                hit = None  # (the rows a tie-breaking encoded are not looked up on this path)
            feat, h_next, c_next = model.encoder(obs, vec, h, c)
            fused, reused = self._tiled_comm(cells, messages, rank), 0
        elif hit is None or not hit[0].any():
            (feat, h_next, c_next), fused = model.encoder_and_comm(obs, vec, h, c, messages, rank, mask)
            reused = 0
        else:  # the rows found are not encoded again
            found, known = hit
            feat, h_next, c_next = (np.empty((len(obs),) + part.shape[1:], dtype=part.dtype) for part in known)
            for whole, part in zip((feat, h_next, c_next), known):
                whole[found] = part
            miss = np.flatnonzero(~found)
            if len(miss):
                fresh, fused = model.encoder_and_comm(obs[miss], vec[miss], h[miss], c[miss], messages, rank, mask)
                for whole, part in zip((feat, h_next, c_next), fresh):
                    whole[miss] = part
            else:
                fused = model.comm(messages, rank, mask)
            reused = len(obs) - len(miss)
        fused = fused[rows]
        logits, value_ex, value_in, blocking, message = model.heads(feat, h_next, fused)
        policies = _softmax(logits.astype(np.float64))
        values = value_ex.astype(np.float64) + self.intrinsic_weight * value_in.astype(np.float64)
        hold = np.all(cells[rows] == goals[rows], axis=1) if self.hold_goals else None
        proposed = draw_actions(policies, self.seed, ids[rows], step, self.greedy, hold)
        return Forward(proposed, policies, values, value_ex, value_in, blocking, message, h_next, c_next, fused, reused)

    def settle(self, ids, cells, goals, team: Team, step: int, rows: np.ndarray | None = None, encoded: EncodedRows | None = None) -> Settled:
        """Resolve the team's proposals into a conflict-free joint move and what it earns each agent.

        Every input is the team's (sorted by id): the proposals and, for the value callback of the
        tie-breaking, each agent's recurrent state after this step's encoder and its fused message.
        A deterministic function of its inputs: agents that hear the same proposals settle alike.
        ``team.buffer`` is stepped in place. ``rows`` (indices, default all): the agents whose rewards
        and episodic buffers are wanted; ``Settled``'s rewards and buffer distances are theirs (a Zenoh
        agent asks for its own row: the joint move is the team's either way). ``encoded`` (optional)
        receives the encoder rows of the hypotheses valued (``EncodedRows``).
        """
        model, weight = self.model, self.intrinsic_weight
        draws = keyed_uniforms(2, self.seed, int(Stream.EPISODIC_BUFFER), ids, step)
        thresholds = team.buffer.draw_thresholds(draws[:, 0])

        def value_fn(agents: np.ndarray, hyp_obs: np.ndarray, hyp_vec: np.ndarray) -> np.ndarray:
            h, c = team.h_next[agents], team.c_next[agents]
            hyp_feat, hyp_h, hyp_c = model.encoder(hyp_obs, hyp_vec, h, c)
            if encoded is not None:
                encoded.add(hyp_obs, hyp_vec, h, c, hyp_feat, hyp_h, hyp_c)
            _, v_ex, v_in, _, _ = model.heads(hyp_feat, hyp_h, team.fused[agents])
            return v_ex.astype(np.float64) + weight * v_in.astype(np.float64)

        mode = self._settling_mode(len(ids))
        if mode == "pibt":
            result = self._shield(ids, cells, goals, team, step)
        elif mode == "lacam":
            result = self._lookahead(ids, cells, goals, team, step)
        else:
            state = DecisionState(self.grid, self.distances, cells, goals, self.fov, self.rewards, team.buffer, thresholds, weight > 0)
            result = resolve_conflicts(
                state, team.proposed, team.policies, team.values, value_fn,
                seed=self.seed, step=step, agent_ids=ids, mode=self.mode, naive=self.naive_tie_break,
            )
        actions = result.actions
        report = result.report if result.report is not None else check_joint_move(self.grid, cells, actions)  # (the last round's check)
        if not report.conflict_free:  # the tie-breaking guarantees this
            raise AssertionError("tie-breaking returned a joint move with a conflict")
        targets, hit = report.targets, report.hit_obstacle  # move_targets' (the check computes them)
        on_goal = np.all(targets == goals, axis=1)
        rows = None if rows is None else np.asarray(rows, dtype=np.int64)
        pick = slice(None) if rows is None else rows  # the whole team without copies (Planner.step)
        blocked = blocking_counts(self.distances, targets, goals, on_goal, self.rewards.blocking_threshold, of=rows)
        reward_ex = extrinsic_rewards(self.rewards, actions[pick], hit[pick], on_goal[pick], blocked[pick])
        reward_in, nearest = team.buffer.step(targets[pick], on_goal[pick], thresholds[pick], draws[pick, 1], agents=rows)
        reward_in = (reward_in if weight > 0 else np.zeros(len(reward_ex))).astype(np.float32)
        return Settled(result, actions, np.where(hit, STAY, actions), targets, reward_ex, reward_in, nearest.astype(np.float32))

    def _settling_mode(self, n: int) -> str:
        """What settles a team of ``n`` this step: ``mode``, except that ``"auto"`` past the lookahead's compiled
        bound settles by the shield (the search's distance tables would not fit)."""
        if self.mode == "lacam" and self.tie_break == "auto" and n * self.distances.graph.num_cells > COMPILED_MAX_FIELD_ENTRIES:
            return "pibt"
        return self.mode

    def swappers(self, waits: np.ndarray) -> np.ndarray | None:
        """The agents that may start LaCAM*'s swap under the shield this step (``pibt.may_swap``)."""
        return may_swap(self.tie_break, self.lifelong, waits)

    def own_priorities(self, cells: np.ndarray, goals: np.ndarray, values: np.ndarray, counters: np.ndarray, waits: np.ndarray) -> np.ndarray:
        """Each agent's priority for the shield by this planner's ``shield_priority`` rule (``pibt.own_priorities``)."""
        return own_priorities(self.shield_priority, self.distances, cells, goals, values, counters, waits)

    def _shield(self, ids, cells, goals, team: Team, step: int) -> TieBreakResult:
        """The PIBT collision shield (``pibt.settle_with_shield``) with the team's own priorities, settled again in
        other orders where it would return the team to a configuration it stood on (``pibt.avoid_revisits``), and
        with ``team.waits`` (lifelong runs) an agent gridlocked in place put first (``pibt.StuckFirst``)."""
        own = team.priorities if team.priorities is not None else np.zeros(len(ids))

        def settle(priorities: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            return settle_with_shield(self.distances, cells, goals, team.policies, team.proposed, priorities, seed=self.seed, step=step,
                                      agent_ids=ids, sampled=not self.greedy, order=self.candidate_order, costs=team.costs,
                                      swappers=team.swappers, revisits=self.revisits)

        actions, outcome = settle(own) if team.waits is None else self.stuck_first.settle(settle, ids, cells, goals, own, team.waits)
        return TieBreakResult(actions, outcome, rounds=int((outcome != NO_CONFLICT).any()), evaluations=0, callback_calls=0)

    def _lookahead(self, ids, cells, goals, team: Team, step: int) -> TieBreakResult:
        """One step of the real-time LaCAM (``lookahead.RealTimeLaCAM``) kept for this team: a new search
        when the team, its goals, or its cells are not what the last step left (the robots did not follow).
        The configuration the team stands on ranks its candidates as the shield does (the proposals first,
        then the policies); deeper ones by distance. Rows whose policy is all on "stay" (a Zenoh agent's
        blocked cells and missing members) never move."""
        graph = self.distances.graph
        immovable = team.policies[:, STAY] >= 1.0
        key = (ids.tobytes(), np.asarray(goals, dtype=np.int64).tobytes(), immovable.tobytes())  # (a new hold: a new search)
        search = self._search if self._search is not None and self._search_key == key else None
        if search is None:
            search = RealTimeLaCAM(self.distances, goals, seed=self.seed, agent_ids=ids, node_budget=self.lookahead_nodes,
                                   ms_budget=self.lookahead_ms, fixed=immovable)
            self._search, self._search_key = search, key
        preference = shield_preference(team.policies, team.proposed, seed=self.seed, step=step, agent_ids=ids, sampled=not self.greedy)
        preference = ordered(preference, self.candidate_order, team.proposed, self.distances, cells, goals, team.costs)
        own = team.priorities if team.priorities is not None else np.zeros(len(ids))
        position = graph.index[cells[:, 0], cells[:, 1]]
        following = search.step(position, np.asarray(own, dtype=np.float64) + priority_fractions(self.seed, ids), step=step, preference=preference)
        actions = _actions_into(graph.cells[following], cells)
        return TieBreakResult(actions, outcome_codes(team.proposed, actions), rounds=0, evaluations=0, callback_calls=0)

    def solve(self, starts: np.ndarray, goals: np.ndarray, max_steps: int = 256) -> SolveResult:
        """Run a whole instance from a fresh state: agent ``k`` has id ``k``. Stops when all are on goal.

        The instance must be one (``world.scenario.validate_agents``): every start and goal a free cell, no
        two starts and no two goals in one cell (a team with a shared goal can never stand on all its goals
        at once), each goal reachable; otherwise ``PlannerInputError`` names the agents, before any step."""
        if isinstance(max_steps, (bool, np.bool_)) or not isinstance(max_steps, (int, np.integer)) or max_steps < 0:
            raise PlannerInputError(f"max_steps must be a non-negative integer, got {max_steps!r}")
        starts = integer_array(starts, "starts", PlannerInputError)
        goals = integer_array(goals, "goals", PlannerInputError)
        if starts.ndim != 2 or starts.shape[1:] != (2,) or goals.shape != starts.shape:
            raise PlannerInputError(f"starts and goals must be (N, 2) arrays of the same shape, got {starts.shape} and {goals.shape}")
        validate_agents(self.grid, starts, goals, error=PlannerInputError)
        self.reset()
        positions = starts.astype(np.int64).copy()
        goals = goals.astype(np.int64)
        recorder = EpisodeRecorder(np.all(positions == goals, axis=1))
        paths, taken = [positions.copy()], []
        began = time.perf_counter()
        for _ in range(max_steps):
            if np.all(positions == goals):
                break
            decisions = self.step({k: (tuple(positions[k]), tuple(goals[k])) for k in range(len(positions))})
            actions = np.array([decisions[k].action for k in range(len(positions))], dtype=np.int64)
            targets, hit = move_targets(self.grid, positions, actions)
            positions = targets
            recorder.record(hit, np.all(positions == goals, axis=1))
            paths.append(positions.copy())
            taken.append(actions)
        steps = max(1, len(taken))
        return SolveResult(
            paths=np.stack(paths),
            actions=np.stack(taken) if taken else np.zeros((0, len(positions)), dtype=np.int64),
            metrics=recorder.finish(),
            seconds_per_step=(time.perf_counter() - began) / steps,
        )

    # ------------------------------------------------------------------ helpers
    def _tiled_comm(self, cells: np.ndarray, messages: np.ndarray, rank: np.ndarray) -> np.ndarray:
        """The comm block under ``comm_radius`` without the team-wide ``(N, N)`` mask: the map cut into square
        tiles, each tile's agents fused with the agents within the radius of the tile (its halo) as the
        block's whole input. One transformer block whose queries see only keys within the radius: each row
        is the masked whole-team block's, up to float rounding (the sums run over fewer masked-out keys)."""
        radius = float(self.comm_radius)
        side = max(16, int(np.ceil(4 * radius)))
        halo = int(np.ceil(radius))
        tile = cells // side
        keys = tile[:, 0] * (self.grid.width // side + 2) + tile[:, 1]
        order = np.argsort(keys, kind="stable")
        starts = np.flatnonzero(np.r_[True, keys[order][1:] != keys[order][:-1]])
        fused = np.empty_like(messages)
        for first, last in zip(starts, np.r_[starts[1:], len(order)]):
            members = order[first:last]
            low = tile[members[0]] * side - halo
            high = (tile[members[0]] + 1) * side + halo
            near = np.flatnonzero(np.all((cells >= low) & (cells < high), axis=1))  # the tile and its halo
            out = self.model.comm(messages[near], rank[near], self._comm_mask(cells[near]))
            fused[members] = out[np.searchsorted(near, members)]
        return fused

    def _comm_mask(self, cells: np.ndarray) -> np.ndarray:
        n = len(cells)
        if self.comm_radius is None:
            return np.ones((n, n), dtype=bool)
        delta = cells[:, None, :] - cells[None, :, :]
        return np.hypot(delta[..., 0], delta[..., 1]) <= self.comm_radius

    def _validate(self, observations: Mapping) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if not isinstance(observations, Mapping):
            raise PlannerInputError(f"observations must map agent id -> (cell, goal), got {type(observations).__name__}")
        table = self._plain_arrays(observations)
        if table is not None and _inputs is not None and _inputs.ordered_team(table, self._components, self.grid.width):
            return table[:, 0].copy(), table[:, 1:3].copy(), table[:, 3:5].copy()  # in order, no shared cell, every goal reachable
        ids, cells, goals = (table[:, 0], table[:, 1:3], table[:, 3:5]) if table is not None else self._items(observations)
        order = np.argsort(ids, kind="stable")
        ids, cells, goals = ids[order], cells[order], goals[order]
        if np.any(ids[1:] == ids[:-1]):
            raise PlannerInputError("duplicate agent ids")  # possible with numpy and Python ints mixed
        if len(ids):
            flat = cells[:, 0] * self.grid.width + cells[:, 1]
            ordered = np.sort(flat)  # (np.unique with counts: 11.9 us for 16 agents, this 2.2 us)
            shared_flat = ordered[1:][ordered[1:] == ordered[:-1]]
            if len(shared_flat):
                cell = shared_flat[0]  # the first shared cell in row-major order
                pair = ids[flat == cell][:2]
                shared = tuple(cells[flat == cell][0].tolist())
                raise PlannerInputError(f"agents {int(pair[0])} and {int(pair[1])}: both report cell {shared}")
            labels = self._components
            reach = labels[cells[:, 0], cells[:, 1]] == labels[goals[:, 0], goals[:, 1]]
            if not reach.all():
                k = int(np.argmin(reach))
                goal, cell = tuple(goals[k].tolist()), tuple(cells[k].tolist())
                raise PlannerInputError(f"agent {int(ids[k])}: goal {goal} is unreachable from cell {cell}")
        return ids, cells, goals

    def _held_rows(self, ids: np.ndarray, held) -> np.ndarray:
        """``(N,)`` bool: the team's rows (sorted ``ids``) of the ``held`` agent ids; each must be a reported agent."""
        hold = np.zeros(len(ids), dtype=bool)
        try:
            wanted = [] if held is None else list(held)
        except TypeError:
            raise PlannerInputError(f"held must be a collection of agent ids, got {type(held).__name__}") from None
        for agent in wanted:
            if not isinstance(agent, (int, np.integer)) or isinstance(agent, (bool, np.bool_)):
                raise PlannerInputError(f"held: {agent!r} is not an agent id")
            row = int(np.searchsorted(ids, int(agent)))
            if row == len(ids) or ids[row] != int(agent):
                raise PlannerInputError(f"held: agent {int(agent)} is not among the reported agents")
            hold[row] = True
        return hold

    def _items(self, observations: Mapping) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Each agent's id, cell and goal, checked item by item (the error names the agent and what is wrong)."""
        ids, cells, goals = [], [], []
        for agent, item in observations.items():
            if not isinstance(agent, (int, np.integer)) or isinstance(agent, (bool, np.bool_)) or not 0 <= int(agent) <= MAX_AGENT_ID:
                raise PlannerInputError(f"agent {agent!r}: ids must be integers in 0..2**63-1")
            if isinstance(item, AgentObservation):
                cell, goal = item.cell, item.goal
            elif isinstance(item, (tuple, list)) and len(item) == 2:
                cell, goal = item
            else:
                raise PlannerInputError(f"agent {agent}: expected AgentObservation or (cell, goal), got {item!r}")
            ids.append(int(agent))
            cells.append(self._cell(agent, "cell", cell))
            goals.append(self._cell(agent, "goal", goal))
        return (np.asarray(ids, dtype=np.int64), np.asarray(cells, dtype=np.int64).reshape(-1, 2),
                np.asarray(goals, dtype=np.int64).reshape(-1, 2))

    def _plain_arrays(self, observations: Mapping) -> np.ndarray | None:
        """``_items`` at numpy speed for the common case: integer ids (Python or numpy, not bool) mapped to
        ``(cell, goal)`` pairs of ``(row, col)`` tuples or lists of such integers (or ``AgentObservation``s
        of them), every cell and goal a free cell of the map: the ``(N, 5)`` int64 table of ``(id, cell
        row, cell col, goal row, goal col)`` in the mapping's order. ``None`` when anything is off:
        ``_items`` then names what is wrong. The team's checks (order, shared cells, reachability) are
        ``_validate``'s; with the extension one call (``_inputs.ordered_team``) passes a team that is in
        id order and meets them (the whole ``_validate`` took 8 against 33 us for 16 agents, 31 against 57 us for 128)."""
        if _inputs is not None and type(observations) is dict:  # the same reading, compiled
            table = np.empty((len(observations), 5), dtype=np.int64)
            if not len(table) or not _inputs.plain_table(observations, _PLAIN_INTS, _PAIRS, AgentObservation, table):
                return None
            return self._plain_table(table)
        flat: list[int] = []
        for agent, item in observations.items():
            if type(item) is AgentObservation:
                cell, goal = item.cell, item.goal
            elif type(item) in _PAIRS and len(item) == 2:
                cell, goal = item
            else:
                return None
            if type(agent) not in _PLAIN_INTS or type(cell) not in _PAIRS or type(goal) not in _PAIRS or len(cell) != 2 or len(goal) != 2:
                return None
            if not (type(cell[0]) in _PLAIN_INTS and type(cell[1]) in _PLAIN_INTS and type(goal[0]) in _PLAIN_INTS and type(goal[1]) in _PLAIN_INTS):
                return None
            flat += (agent, cell[0], cell[1], goal[0], goal[1])
        if not flat:
            return None
        try:
            table = np.array(flat, dtype=np.int64).reshape(-1, 5)
        except OverflowError:  # an id or a cell beyond int64
            return None
        return self._plain_table(table)

    def _plain_table(self, table: np.ndarray) -> np.ndarray | None:
        """``_plain_arrays``' ranges: the ``(N, 5)`` table, or ``None`` unless every id is non-negative and
        every cell and goal a free cell of the map."""
        grid = self.grid
        if _inputs is not None:  # the same checks in one call
            return table if _inputs.on_free_cells(table, grid.obstacles.view(np.uint8), grid.height, grid.width) else None
        cells, goals = table[:, 1:3], table[:, 3:5]
        if table[:, 0].min() < 0 or not (np.all((table[:, 1:] >= 0) & (table[:, 1:] < (grid.height, grid.width, grid.height, grid.width)))):
            return None
        if grid.obstacles[cells[:, 0], cells[:, 1]].any() or grid.obstacles[goals[:, 0], goals[:, 1]].any():
            return None
        return table

    def _cell(self, agent, field: str, value) -> tuple[int, int]:
        try:
            array = integer_array(value, "cell", PlannerInputError)
        except (PlannerInputError, TypeError, ValueError, OverflowError):  # strings, booleans, fractions, NaN, ragged
            raise PlannerInputError(f"agent {agent}: {field} must be a (row, col) pair of integers, got {value!r}") from None
        if array.shape != (2,):
            raise PlannerInputError(f"agent {agent}: {field} must be a (row, col) pair of integers, got {value!r}")
        row, col = int(array[0]), int(array[1])
        if not (0 <= row < self.grid.height and 0 <= col < self.grid.width):
            raise PlannerInputError(f"agent {agent}: {field} {(row, col)} is outside the {self.grid.height}x{self.grid.width} map")
        if self.grid.obstacles[row, col]:
            raise PlannerInputError(f"agent {agent}: {field} {(row, col)} is on an obstacle")
        return row, col


def _decisions(columns) -> dict:
    """``{id: Decision}`` from the rows ``(id, action, target, policy, value, value_ex, value_in, blocking,
    outcome)``, without the frozen dataclass's ``__init__``, which sets each field through
    ``object.__setattr__``: each object gets its fields' dict at once, the same object (no field is
    checked or derived there). For the 64 decisions of a step 69 us, against 121 us with a keyword
    call per decision filling its dict, itself under half the cost of the ``__init__``."""
    new, assign, decisions = object.__new__, object.__setattr__, {}
    for agent, action, target, policy, value, value_ex, value_in, blocking, outcome in columns:
        decision = new(Decision)
        assign(decision, "__dict__", {"action": action, "next_cell": (target[0], target[1]), "probabilities": policy, "value": value,
                                      "value_ex": value_ex, "value_in": value_in, "blocking": blocking, "conflict": OUTCOME_NAMES[outcome]})
        decisions[agent] = decision
    return decisions


def _softmax(logits: np.ndarray) -> np.ndarray:
    z = np.exp(logits - logits.max(axis=1, keepdims=True))
    return z / z.sum(axis=1, keepdims=True)


__all__ = ["AgentObservation", "Decision", "Planner", "PlannerInputError", "SolveResult"]
