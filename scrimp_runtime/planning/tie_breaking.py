"""Value-based tie-breaking (SCRIMP section IV-C), written once for training and execution.

Given the actions the agents drew from their policies, ``resolve_conflicts`` returns a joint move with
no vertex or swap conflict. Rounds repeat until none is left; each round settles the vertex conflicts
cell by cell, or, when there are none, the swap conflicts:

- an agent that stays (or bumps into an obstacle) keeps its cell: everyone who wanted it loses;
- otherwise every agent ``k`` of the conflict set ``S`` draws an alternative from its policy with the
  contested action masked (and "stay" too in a swap, where staying would still block the other; moves
  into an obstacle or off the map are never alternatives, since they stay in place too);
  for each candidate winner ``i`` the hypothetical next state (``i`` keeps its action, the others take
  their alternatives) is valued by the network, ``diff_i = sum_k (V_k(t+1 | i) - V_k(t))``, and the
  winner is drawn from ``softmax(diff_i + mu * d_i / sum_S d)`` (``d`` = distance to goal);
- losers take their alternative (a loser with none left stays) and remember what they may not retry.

``mode="random"`` draws the winner uniformly, ``mode="stop"`` keeps every moving agent of a conflict in
place (the paper's ablations).

Only the agents whose observation a hypothesis can change are valued: the agents of ``S`` and those
whose next cell lies within the field of view of a cell an agent of ``S`` occupies now or may occupy
next. Every other agent's value is the same under every hypothesis of ``S`` and cancels in the softmax.
All hypotheses of a round go to the value callback in one batch, each distinct (agent, observation)
row once. ``naive=True`` values the whole team separately per hypothesis instead (the test oracle and
the benchmark's reference), checks that the skipped agents really did not change, and must decide
exactly the same.

Randomness is keyed (``keyed_random``): a loser's alternative by ``(seed, agent id, step, attempt)``,
a conflict's winner by ``(seed, step, the conflict's agent ids and cells)``, so separate processes that
see the same conflict decide it the same way.

The hypothetical next observation comes from ``scrimp_runtime.world.hypothesis`` (the world's own
observation after that joint move, the blocking term of the reward left out).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum

import numpy as np

from ..errors import ScrimpError
from ..world.hypothesis import DecisionState, hypothetical_observations, hypothetical_observations_of
from ..world.keyed_random import Stream, keyed_uniform, sample_categorical, sequence_key
from ..world.rules import ACTION_DELTAS, NUM_ACTIONS, STAY, JointMoveReport, check_joint_move, move_targets

ValueFn = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]
"""``value_fn(agents (B,), obs (B, 8, F, F), vec (B, 7)) -> (B,)`` team-value terms ``V_ex + w V_in``
of those agents at t+1: the encoder on the hypothetical observation with each agent's updated
recurrent state, and the heads with this step's fused messages."""

TIE_BREAK_MODES = ("value", "random", "stop")

# How a conflict went for an agent (``TieBreakResult.outcome``); PUSHED only under the PIBT shield
# (an agent that wanted to stay and was moved aside for a higher-priority one).
NO_CONFLICT, WON, LOST_ALTERNATIVE, LOST_STAYED, STOPPED, PUSHED = range(6)


class Conflict(str, Enum):
    """How this step's conflicts went for an agent (``Decision.conflict``).

    A ``str`` (it compares equal to its text and prints and serializes as it), and false only for
    ``NONE``: ``if decision.conflict:`` reads "if the agent was in a conflict"."""

    NONE = "none"  # the agent got its first choice (in no conflict, or the shield let it through)
    WON = "won"  # it was in a conflict and keeps the move it proposed
    LOST_ALTERNATIVE = "lost: took an alternative"  # it lost and moves somewhere else
    LOST_STAYED = "lost: stayed"  # it lost and stays where it is
    STOPPED = "stopped"  # the "stop" tie-breaking: everyone in the conflict stays
    PUSHED = "pushed aside"  # the shield: it wanted to stay and moved out of a higher-priority agent's way

    def __bool__(self) -> bool:
        return self is not Conflict.NONE

    def __str__(self) -> str:
        return self.value


OUTCOME_NAMES = tuple(Conflict)  # indexed by the outcome codes above


@dataclass
class TieBreakResult:
    actions: np.ndarray  # (N,) the conflict-free joint move
    outcome: np.ndarray  # (N,) NO_CONFLICT, WON, LOST_ALTERNATIVE, LOST_STAYED, STOPPED or PUSHED
    rounds: int
    evaluations: int  # (hypothesis, agent) values asked of the callback
    callback_calls: int
    report: JointMoveReport | None = None  # check_joint_move of ``actions`` where the settling made it (its last round)


def holds_goals(mode: str, requested: bool | None = None) -> bool:
    """Whether agents on their goals hold them (see ``draw_actions``): ``requested`` when given, else
    the default of settling ``mode``.

    On by default under the collision shield ("pibt"), off in the paper's modes. Measured with the bundled model
    (20 instances per case): under the shield, holding raised the summed SR of 256/40/15%, 128/40/30%
    and 64/40/30% from 250 to 295 (seed 7) and, with 32/30/30% added, from 355 to 375 (seed 11), and
    shortened solved episodes; with value tie-breaking it lowered 8/10/30%, 32/30/30%, 64/40/15% and
    64/40/30% from 280 to 225 (seed 7). The shield moves an agent off its goal whenever another needs
    the cell, so the policy's own rare draws off a goal only add traffic there; the paper's modes have
    no such rule, and those draws are their way of letting others through.
    """
    return mode in ("pibt", "lacam", "auto") if requested is None else bool(requested)  # (the lookahead settles through PIBT too)


def draw_actions(policies: np.ndarray, seed: int, agent_ids: np.ndarray, step: int | np.ndarray, greedy: bool = False,
                 hold: np.ndarray | None = None) -> np.ndarray:
    """Each agent's preferred action: keyed draw from its policy by ``(seed, agent id, step)``, or argmax.

    ``hold`` (``(N,)`` bool, optional) marks agents on their goals: such an agent whose most likely
    action is "stay" proposes "stay" instead of its draw. It still leaves when its policy prefers a
    move, and the shield may push it aside.
    """
    if greedy:
        return np.argmax(policies, axis=1).astype(np.int64)
    actions = sample_categorical(policies, keyed_uniform(seed, int(Stream.ACTION), agent_ids, step))
    if hold is not None:
        actions = np.where(np.asarray(hold, dtype=bool) & (np.argmax(policies, axis=1) == STAY), STAY, actions)
    return actions


def resolve_conflicts(
    state: DecisionState,
    actions: np.ndarray,
    policies: np.ndarray,
    base_values: np.ndarray,
    value_fn: ValueFn | None,
    *,
    seed: int,
    step: int,
    agent_ids: np.ndarray | None = None,
    mode: str = "value",
    mu: float = 0.1,
    naive: bool = False,
) -> TieBreakResult:
    """Turn the drawn ``actions (N,)`` into a conflict-free joint move (see the module docstring).

    ``policies (N, 5)`` are the action probabilities, ``base_values (N,)`` the agents' values at t
    (``V_ex + w V_in`` from this step's forward pass), ``agent_ids (N,)`` the ids that key the random
    draws (default ``0..N-1``).
    """
    if mode not in TIE_BREAK_MODES:
        raise ScrimpError(f"tie_break must be one of {', '.join(TIE_BREAK_MODES)}, got {mode!r}")
    if mode == "value" and value_fn is None:
        raise ScrimpError("value-based tie-breaking needs a value callback")
    positions = np.asarray(state.positions, dtype=np.int64)
    num = len(positions)
    ids = np.arange(num, dtype=np.int64) if agent_ids is None else np.asarray(agent_ids, dtype=np.int64)
    actions = np.array(actions, dtype=np.int64, copy=True)
    policies = np.asarray(policies, dtype=np.float64)
    base_values = np.asarray(base_values, dtype=np.float64)
    forbidden = np.zeros((num, NUM_ACTIONS), dtype=bool)  # actions a loser may not retry
    attempts = np.zeros(num, dtype=np.int64)
    outcome = np.zeros(num, dtype=np.int64)
    distance_to_goal = np.hypot(*(state.goals - positions).T.astype(np.float64))
    radius = state.fov // 2
    bumps = state.grid.blocked_near(positions[:, None, :] + ACTION_DELTAS[None, :, :])  # (N, 5)
    evaluations = calls = rounds = 0
    valued: dict[bytes, float] = {}  # (agent, observation, vector) row -> its value, over this step's rounds

    for rounds in range(1, 5 * num + 3):  # every round retires at least one action of one agent
        report = check_joint_move(state.grid, positions, actions)
        if report.conflict_free:
            return TieBreakResult(actions, outcome, rounds - 1, evaluations, calls, report)
        conflicts = _conflicts_of_round(report, positions)
        decisions: list[tuple[np.ndarray, int | None, np.ndarray, bool]] = []  # (S, winner, alternatives, swap)
        pending = []  # value-mode conflicts waiting for the batched callback
        staying = np.all(report.targets == positions, axis=1)  # (N,): the agent keeps its cell (it stays or bumps)
        stays = [members[staying[members]] for members, _, _ in conflicts]
        # The round's keyed draws at once (an agent is in one conflict of a round, so they are those of one
        # call per conflict): the alternatives of every conflict a stayer decides or a winner is drawn for,
        # and the uniform of each conflict whose winner is drawn.
        drawing = [k for k, staying in enumerate(stays) if len(staying) or mode != "stop"]
        swap_round = conflicts[0][2]  # a round settles vertex conflicts or, when there are none, swaps
        alternatives_of = dict(zip(drawing, _alternatives_by_conflict([conflicts[k][0] for k in drawing], actions, policies, forbidden, attempts,
                                                                      ids, seed, step, swap_round, bumps)))
        contested = [k for k in drawing if not len(stays[k])]
        keys = np.array([sequence_key(np.concatenate([np.sort(ids[conflicts[k][0]]), conflicts[k][1]])) for k in contested], dtype=np.uint64)
        draws = dict(zip(contested, keyed_uniform(seed, int(Stream.CONFLICT), step, keys).tolist() if contested else []))
        for k, (members, _, swap) in enumerate(conflicts):
            if len(stays[k]):  # a stayer keeps its cell; the others lose without a draw
                decisions.append((members, int(stays[k][0]), alternatives_of[k], swap))
            elif mode == "stop":
                decisions.append((members, None, np.full(len(members), STAY), swap))
            elif mode == "random":
                decisions.append((members, int(members[min(int(draws[k] * len(members)), len(members) - 1)]), alternatives_of[k], swap))
            else:
                pending.append((members, alternatives_of[k], swap, draws[k]))

        if pending:
            requests = _hypotheses(state, actions, report.targets, pending, radius)
            values, used_calls, used = _evaluate(state, requests, value_fn, naive, base_values.shape[0], valued)
            calls += used_calls
            evaluations += used
            probabilities = np.zeros((len(pending), max(len(members) for members, *_ in pending)))  # a row per conflict, 0-padded
            for k, ((members, _, _, _), (_, affected), hypothesis_values) in enumerate(zip(pending, requests, values)):
                diff = hypothesis_values.sum(axis=1) - base_values[affected].sum()  # (|S|,)
                d = distance_to_goal[members]
                total = d.sum()
                priority = diff + (mu * d / total if total > 0 else 0.0)
                probabilities[k, : len(members)] = np.exp(priority - priority.max())
            # one draw per conflict at once: the zeros after a row's own entries leave its cumulative sums
            # and total as they are, so each pick is the row's own draw (clipped to its members)
            picks = sample_categorical(probabilities, np.array([draw for *_, draw in pending]))
            for (members, alternatives, swap, _), pick in zip(pending, picks.tolist()):
                decisions.append((members, int(members[min(pick, len(members) - 1)]), alternatives, swap))

        for members, winner, alternatives, swap in decisions:
            for agent, alternative in zip(members, alternatives):
                if agent == winner:
                    outcome[agent] = WON if outcome[agent] in (NO_CONFLICT, WON) else outcome[agent]
                    continue
                if staying[agent]:
                    continue  # it already stays in its cell: nothing to give up
                forbidden[agent, actions[agent]] = True
                if swap:
                    forbidden[agent, STAY] = True  # staying would not free the other's way
                if mode == "stop":
                    outcome[agent] = STOPPED
                    actions[agent] = STAY
                else:
                    actions[agent] = alternative
                    outcome[agent] = LOST_STAYED if alternative == STAY else LOST_ALTERNATIVE
    raise AssertionError("tie-breaking did not converge; this is a bug")  # pragma: no cover


def _conflicts_of_round(report, positions: np.ndarray) -> list[tuple[np.ndarray, np.ndarray, bool]]:
    """This round's conflicts as ``(members, key cells, is_swap)``: vertex ones by cell, else swaps."""
    groups = report.vertex_groups  # by group id: the contested cell's rank in row-major order (check_joint_move)
    if groups:
        return [(group, report.targets[group[0]], False) for group in groups]
    return [(pair, np.concatenate([positions[pair[0]], positions[pair[1]]]), True) for pair in report.swap_pairs]


def _alternatives_by_conflict(groups, actions, policies, forbidden, attempts, ids, seed, step, swap, bumps) -> list[np.ndarray]:
    """``_alternatives`` of several conflicts of one round (disjoint member sets) in one call, split per conflict."""
    if not groups:
        return []
    chosen = _alternatives(np.concatenate(groups), actions, policies, forbidden, attempts, ids, seed, step, swap, bumps)
    return np.split(chosen, np.cumsum([len(g) for g in groups])[:-1])


def _alternatives(members, actions, policies, forbidden, attempts, ids, seed, step, swap, bumps) -> np.ndarray:
    """For each member, an action drawn from its policy without the contested one (and stay in a swap).

    Moves into an obstacle or off the map are never alternatives: they keep the agent in place like
    staying does, at the cost of a collision.
    """
    members = np.asarray(members, dtype=np.int64)
    rows = np.arange(len(members))
    excluded = forbidden[members] | bumps[members]
    excluded[rows, actions[members]] = True
    if swap:
        excluded[:, STAY] = True
    weights = np.where(excluded, 0.0, policies[members])
    massless = weights.sum(axis=1) <= 0
    weights[massless] = (~excluded[massless]).astype(np.float64)  # the policy gives the rest no mass: uniform
    drawing = weights.sum(axis=1) > 0  # the others have no alternative left: they stay
    u = keyed_uniform(seed, int(Stream.ALTERNATIVE), ids[members], step, attempts[members])
    attempts[members[drawing]] += 1
    return np.where(drawing, sample_categorical(weights, u), STAY)


def _hypotheses(state, actions, targets, pending, radius) -> list[tuple[np.ndarray, np.ndarray]]:
    """The joint moves of the hypotheses of each conflict of ``pending`` (``(members, alternatives, ...)``,
    disjoint member sets), and the agents whose values decide it, for all the round's conflicts at once.

    Hypothesis ``h`` of a conflict: ``members[h]`` keeps its action, the other members take their
    alternatives. The agents that decide it: the members, and every agent whose next cell (the same in
    every hypothesis, for a non-member) lies within ``radius`` of a cell a member occupies now, would
    occupy with its action, or with its alternative (the cells any hypothesis can change)."""
    members = np.concatenate([m for m, *_ in pending])
    alternatives = np.concatenate([np.asarray(a, dtype=np.int64) for _, a, *_ in pending])
    sizes = np.array([len(m) for m, *_ in pending])
    starts = np.cumsum(sizes) - sizes
    positions = state.positions[members]
    cells = np.stack([positions, targets[members], move_targets(state.grid, positions, alternatives)[0]], axis=1).reshape(-1, 2)
    # (N, 3M), each member's three cells in turn (two comparisons: a max over an axis of two is slower)
    near = (np.abs(targets[:, 0, None] - cells[None, :, 0]) <= radius) & (np.abs(targets[:, 1, None] - cells[None, :, 1]) <= radius)
    near = np.logical_or.reduceat(near, 3 * starts, axis=1)  # (N, conflicts)
    conflict = np.repeat(np.arange(len(sizes)), sizes)  # of each member
    near[members, conflict] = True
    # row i of the round is the hypothesis that member i keeps its action: the other members of its conflict
    # take their alternatives, everyone else (members of other conflicts too) their drawn action
    chosen = np.where(conflict[:, None] == conflict[None, :], alternatives[None, :], actions[members][None, :])  # (M, M)
    np.fill_diagonal(chosen, actions[members])
    joints = np.repeat(actions[None, :], len(members), axis=0)
    joints[:, members] = chosen
    return [(joints[start : start + n], np.flatnonzero(near[:, k])) for k, (start, n) in enumerate(zip(starts.tolist(), sizes.tolist()))]


def _evaluate(state, requests, value_fn, naive, num_agents, valued: dict):
    """Values ``(|S|, |A|)`` per request: one batched call, or (naive) a whole-team call per hypothesis.

    The batched call values each distinct row once (``_distinct_rows``) and only the rows no earlier
    round of the step valued (``valued``, row -> value, updated here): an agent next to two conflicts
    settled in turn often sees the same hypothetical next state in both rounds (at 128 agents under
    guided traffic 11-14% of a step's distinct rows of a round had been valued in an earlier one).
    """
    if not naive:
        joints = np.concatenate([joint for joint, _ in requests])
        viewers = [affected for joint, affected in requests for _ in range(len(joint))]
        obs, vec = hypothetical_observations_of(state, joints, viewers)
        agents = np.concatenate(viewers)
        unique, back, keys = _distinct_rows(agents, obs, vec)
        fresh = [k for k, key in enumerate(keys) if key not in valued]
        if fresh:
            rows = unique[fresh]
            valued.update(zip((keys[k] for k in fresh), np.asarray(value_fn(agents[rows], obs[rows], vec[rows]), dtype=np.float64).tolist()))
        flat = np.array([valued[key] for key in keys], dtype=np.float64)[back]
        out, offset = [], 0
        for joint, affected in requests:
            size = len(joint) * len(affected)
            out.append(flat[offset : offset + size].reshape(len(joint), len(affected)))
            offset += size
        return out, int(bool(fresh)), len(fresh)
    everyone = np.arange(num_agents)
    out, calls, used = [], 0, 0
    for joint, affected in requests:
        team = []
        for h in range(len(joint)):
            obs, vec = hypothetical_observations(state, joint[h], everyone)
            team.append(np.asarray(value_fn(everyone, obs, vec), dtype=np.float64))
            calls += 1
            used += num_agents
        team = np.stack(team)  # (|S|, N)
        others = np.setdiff1d(everyone, affected)
        if not np.all(team[:, others] == team[:1, others]):
            raise AssertionError("an agent outside the affected set changed its value between hypotheses")
        out.append(team[:, affected])
    return out, calls, used


def _distinct_rows(agents: np.ndarray, obs: np.ndarray, vec: np.ndarray) -> tuple[np.ndarray, np.ndarray, list]:
    """The first of each set of equal ``(agent, observation, vector)`` rows, each row's set, and each
    set's row as bytes (the key ``_evaluate`` remembers its value by).

    An agent's value is a function of these alone (``ValueFn``), and one agent often sees the same
    hypothetical next state under several hypotheses (of one conflict, or of two conflicts of a round):
    at 128 agents under guided traffic 12% of the rows repeat. Each distinct row is valued once and the
    value copied, bit for bit the value a separate row would get (the graphs value rows independently).
    """
    keys = row_keys(agents.astype(np.int64), obs, vec)
    _, first, group = np.unique(keys, return_index=True, return_inverse=True)
    order = np.argsort(first)  # the distinct rows in their first order
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    firsts = first[order]
    return firsts, rank[group.ravel()], keys[firsts].tolist()


def row_keys(*parts: np.ndarray) -> np.ndarray:
    """Each row of the arrays ``parts`` (the same number of rows) as one key: its bytes in every part,
    one after the other, as a numpy void item (sortable; ``.tolist()`` gives them as ``bytes``)."""
    rows = np.concatenate([np.ascontiguousarray(part).reshape(len(part), -1).view(np.uint8) for part in parts], axis=1)
    return rows.view(np.dtype((np.void, rows.shape[1]))).ravel()
