"""Value-based tie-breaking: conflict-free results, priority rules, batched == naive, keyed draws."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from scrimp_runtime import DistanceCache, EnvConfig, EpisodicBuffer, GridMap, ScrimpEnv, random_instance
from scrimp_runtime.errors import ScrimpError
from scrimp_runtime.world.rules import DOWN, LEFT, RIGHT, STAY, UP, check_joint_move
from scrimp_runtime.world.scenario import Instance
from scrimp_runtime.planning import tie_breaking
from scrimp_runtime.planning.tie_breaking import (
    LOST_ALTERNATIVE,
    LOST_STAYED,
    NO_CONFLICT,
    STOPPED,
    WON,
    draw_actions,
    holds_goals,
    resolve_conflicts,
)
from scrimp_runtime.world.hypothesis import DecisionState, hypothetical_observations, hypothetical_observations_of

WEIGHTS = np.random.default_rng(0).normal(size=(8 * 9 + 7))


def rowwise_value(agents, obs, vec):
    """A value callback that is a fixed function of each row (so batching cannot change it)."""
    return np.concatenate([obs.reshape(len(obs), -1), vec], axis=1) @ WEIGHTS + 0.01 * agents


def state_for(instance, fov=3):
    buffer = EpisodicBuffer(instance.num_agents)
    buffer.reset(instance.starts)
    return DecisionState(
        instance.grid, DistanceCache(instance.grid), instance.starts, instance.goals, fov, buffer=buffer, buffer_thresholds=np.full(instance.num_agents, 2.0)
    )


def run(instance, actions, values=rowwise_value, mode="value", seed=0, naive=False, policies=None, base=None):
    n = instance.num_agents
    policies = np.full((n, 5), 0.2) if policies is None else policies
    base = np.zeros(n) if base is None else base
    return resolve_conflicts(state_for(instance), np.asarray(actions), policies, base, values, seed=seed, step=3, mode=mode, naive=naive)


def test_stayer_keeps_its_cell():
    instance = Instance(GridMap.from_text("...\n..."), np.array([[0, 0], [0, 1]]), np.array([[1, 2], [0, 1]]))
    result = run(instance, [RIGHT, STAY])
    assert result.actions[1] == STAY and result.outcome[1] == WON
    assert result.actions[0] != RIGHT and result.outcome[0] in (LOST_ALTERNATIVE, LOST_STAYED)
    assert result.evaluations == 0  # no value needed: the stay rule decides


def test_value_decides_a_vertex_conflict():
    # agents 0 and 1 both want (0, 1); the callback values any state with agent 0 in (0, 1) much higher
    instance = Instance(GridMap.from_text("...\n..."), np.array([[0, 0], [0, 2]]), np.array([[1, 1], [1, 0]]))
    state = state_for(instance)

    def prefers_zero(agents, obs, vec):
        # vec[:, 6] is the last executed action: agent 0 moving right earns 100
        return np.where((agents == 0) & (vec[:, 6] == RIGHT), 100.0, 0.0)

    policies = np.full((2, 5), 0.2)
    for seed in range(20):
        result = resolve_conflicts(state, np.array([RIGHT, LEFT]), policies, np.zeros(2), prefers_zero, seed=seed, step=0)
        assert result.actions[0] == RIGHT and result.outcome.tolist()[0] == WON
        assert result.actions[1] != LEFT
        assert check_joint_move(instance.grid, instance.starts, result.actions).conflict_free


def test_swap_loser_does_not_stay():
    instance = Instance(GridMap.from_text("...\n..."), np.array([[0, 0], [0, 1]]), np.array([[0, 1], [0, 0]]))
    for seed in range(10):
        result = run(instance, [RIGHT, LEFT], seed=seed)
        winner = int(np.flatnonzero(result.outcome == WON)[0])
        loser = 1 - winner
        assert result.actions[winner] == (RIGHT, LEFT)[winner]
        assert result.actions[loser] not in (STAY, (RIGHT, LEFT)[loser])  # staying would still block the winner
        assert result.outcome[loser] == LOST_ALTERNATIVE
        assert check_joint_move(instance.grid, instance.starts, result.actions).conflict_free


def test_stop_mode_keeps_every_conflicting_mover_in_place():
    instance = Instance(GridMap.from_text("...\n..."), np.array([[0, 0], [0, 2], [1, 0]]), np.array([[1, 1], [1, 0], [1, 2]]))
    result = run(instance, [RIGHT, LEFT, RIGHT], mode="stop")
    assert result.actions.tolist() == [STAY, STAY, RIGHT]
    assert result.outcome.tolist() == [STOPPED, STOPPED, NO_CONFLICT]


def test_random_mode_needs_no_callback_and_is_keyed():
    instance = random_instance(5, 24, 8, 0.1)
    actions = draw_actions(np.full((24, 5), 0.2), 1, np.arange(24), 0)
    a = run(instance, actions, values=None, mode="random", seed=4)
    b = run(instance, actions, values=None, mode="random", seed=4)
    assert np.array_equal(a.actions, b.actions) and a.evaluations == 0
    assert check_joint_move(instance.grid, instance.starts, a.actions).conflict_free


def test_bad_mode_and_missing_callback():
    instance = random_instance(1, 4, 6, 0.0)
    with pytest.raises(ScrimpError, match="tie_break"):
        run(instance, [0, 0, 0, 0], mode="greedy")
    with pytest.raises(ScrimpError, match="callback"):
        run(instance, [0, 0, 0, 0], values=None)


def test_keyed_draws_reproduce_and_depend_on_the_seed():
    policies = np.random.default_rng(1).dirichlet(np.ones(5), 50)
    a = draw_actions(policies, 7, np.arange(50), 3)
    assert np.array_equal(a, draw_actions(policies, 7, np.arange(50), 3))
    assert not np.array_equal(a, draw_actions(policies, 8, np.arange(50), 3))
    assert np.array_equal(draw_actions(policies, 0, np.arange(50), 0, greedy=True), policies.argmax(1))
    # an agent's draw depends on its id, not on its position in the batch
    assert draw_actions(policies[10:11], 7, np.array([10]), 3)[0] == a[10]


def test_held_agents_stay_only_where_stay_is_their_most_likely_action():
    rng = np.random.default_rng(2)
    policies = rng.dirichlet(np.full(5, 0.3), 400)
    policies[:100] = [0.9, 0.025, 0.025, 0.025, 0.025]  # stay most likely, a move sometimes drawn
    hold = rng.random(400) < 0.5
    hold[:50] = True
    free = draw_actions(policies, 7, np.arange(400), 3)
    held = draw_actions(policies, 7, np.arange(400), 3, hold=hold)
    keeps = hold & (policies.argmax(1) == STAY)
    assert np.all(held[keeps] == STAY)
    assert np.array_equal(held[~keeps], free[~keeps])  # every other agent draws as before
    assert np.any(free[:50] != STAY)  # so holding changed something here
    assert np.array_equal(draw_actions(policies, 7, np.arange(400), 3, greedy=True, hold=hold), policies.argmax(1))
    assert holds_goals("pibt") and not any(holds_goals(m) for m in ("value", "random", "stop"))


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 10_000), agents=st.integers(2, 30), size=st.integers(5, 10), density=st.sampled_from([0.0, 0.15, 0.3]))
def test_result_is_conflict_free_and_batched_equals_naive(seed, agents, size, density):
    try:
        instance = random_instance(seed, agents, size, density)
    except ScrimpError:
        return  # too crowded to place
    rng = np.random.default_rng(seed)
    policies = rng.dirichlet(np.ones(5) * 0.5, agents)
    actions = draw_actions(policies, seed, np.arange(agents), 0)
    base = rng.normal(size=agents)
    batched = run(instance, actions, policies=policies, base=base, seed=seed)
    naive = run(instance, actions, policies=policies, base=base, seed=seed, naive=True)
    report = check_joint_move(instance.grid, instance.starts, batched.actions)
    assert report.conflict_free
    for field in ("targets", "hit_obstacle", "vertex_group", "swap_pairs"):  # the report it hands to Planner.settle is that check
        assert np.array_equal(getattr(batched.report, field), getattr(report, field))
    moved = np.any(report.targets != instance.starts, axis=1)
    assert not np.any(moved & report.hit_obstacle)  # nobody moves into an obstacle
    assert np.array_equal(batched.actions, naive.actions)
    assert np.array_equal(batched.outcome, naive.outcome)
    assert batched.evaluations <= naive.evaluations
    assert batched.callback_calls <= 5 * agents + 2


# Pinned decisions of a crowded round (40 agents on 9x9, several conflicts per round, 2-7 rounds):
# refactoring the tie-breaking must not change what it decides (the code of 8ea305a decides these, and
# batching a round's draws kept its decisions on 1,062 random cases in the three modes).
PINNED = {
    "value": ([1, 0, 2, 0, 2, 0, 3, 2, 1, 1, 2, 0, 3, 1, 2, 0, 1, 0, 2, 3, 0, 3, 0, 1, 4, 2, 2, 0, 0, 4, 2, 4, 4, 3, 4, 1, 3, 0, 3, 3],
              [1, 3, 1, 3, 2, 0, 1, 0, 0, 1, 0, 3, 0, 2, 2, 0, 2, 1, 2, 2, 0, 0, 1, 2, 0, 0, 0, 0, 1, 2, 2, 2, 0, 2, 0, 0, 0, 3, 0, 1], 7),
    "random": ([1, 4, 4, 2, 2, 0, 3, 2, 1, 4, 2, 4, 3, 4, 2, 0, 3, 0, 1, 3, 0, 3, 0, 2, 4, 2, 2, 0, 0, 3, 2, 4, 4, 1, 4, 1, 3, 0, 3, 3],
               [1, 1, 2, 2, 2, 0, 1, 0, 0, 2, 0, 1, 0, 1, 2, 0, 0, 1, 2, 2, 0, 0, 1, 0, 0, 0, 0, 0, 1, 1, 2, 2, 0, 2, 0, 0, 0, 3, 0, 1], 5),
    "stop": ([0, 4, 0, 0, 0, 0, 0, 2, 0, 0, 2, 0, 3, 0, 0, 0, 0, 0, 0, 0, 0, 3, 0, 0, 4, 2, 2, 0, 0, 0, 0, 0, 4, 4, 4, 1, 3, 0, 3, 3],
             [4, 0, 4, 4, 4, 0, 4, 0, 4, 4, 0, 4, 0, 4, 4, 0, 4, 1, 4, 4, 0, 0, 1, 4, 0, 0, 0, 0, 1, 4, 4, 4, 0, 0, 0, 0, 0, 4, 0, 0], 2),
}


@pytest.mark.parametrize("mode", sorted(PINNED))
def test_decisions_of_a_crowded_round_are_pinned(mode):
    instance = random_instance(5, 40, 9, 0.15)
    rng = np.random.default_rng(5)
    policies = rng.dirichlet(np.ones(5) * 0.5, 40)
    actions = draw_actions(policies, 5, np.arange(40), 0)
    base = rng.normal(size=40)
    result = resolve_conflicts(state_for(instance), actions, policies, base, rowwise_value, seed=5, step=3, mode=mode)
    assert (result.actions.tolist(), result.outcome.tolist(), result.rounds) == PINNED[mode]


def test_each_distinct_hypothetical_row_is_valued_once(monkeypatch):
    """Rows that repeat (one agent seeing the same next state under several hypotheses, of one round or
    of two) go to the callback once a step; the decisions are those of the naive run, and
    ``evaluations`` counts what was asked."""
    repeated = across_rounds = 0
    for seed in range(12):
        instance = random_instance(seed, 40, 9, 0.15)
        n = instance.num_agents
        policies = np.random.default_rng(seed).dirichlet(np.ones(5) * 0.5, n)
        actions = draw_actions(policies, seed, np.arange(n), 0)
        asked, hypotheses = [], []

        def recording(agents, obs, vec):
            asked.append(np.concatenate([agents[:, None], obs.reshape(len(obs), -1), vec], axis=1))
            return rowwise_value(agents, obs, vec)

        batched = run(instance, actions, values=recording, policies=policies, seed=seed)
        naive = run(instance, actions, policies=policies, seed=seed, naive=True)
        assert np.array_equal(batched.actions, naive.actions) and np.array_equal(batched.outcome, naive.outcome)
        assert batched.evaluations == sum(len(rows) for rows in asked) and batched.callback_calls == len(asked)

        # without merging (every row its own key): one row per (hypothesis, affected agent), the same decisions
        monkeypatch.setattr(tie_breaking, "_distinct_rows", lambda agents, obs, vec: (np.arange(len(agents)), np.arange(len(agents)),
                                                                                     [object() for _ in agents]))
        every = run(instance, actions, values=lambda a, o, v: hypotheses.append(np.concatenate([a[:, None], o.reshape(len(o), -1), v], axis=1))
                    or rowwise_value(a, o, v), policies=policies, seed=seed)
        monkeypatch.undo()
        assert np.array_equal(every.actions, batched.actions) and np.array_equal(every.outcome, batched.outcome)
        if hypotheses:  # the merged run valued each distinct row of the step once, whichever round asked for it
            assert np.array_equal(np.unique(np.concatenate(asked), axis=0), np.unique(np.concatenate(hypotheses), axis=0))
            repeated += sum(len(rows) for rows in hypotheses) - batched.evaluations
            across_rounds += sum(len(np.unique(rows, axis=0)) for rows in hypotheses) - batched.evaluations
    assert repeated > 0 and across_rounds > 0  # crowded enough that rows repeated, within a round and from one round to the next


def test_batched_equals_naive_with_the_torch_network():
    torch = pytest.importorskip("torch")
    from training.network import SCRIMPNet, network_config

    torch.manual_seed(0)
    net = SCRIMPNet(network_config("compact")).eval()
    for seed in range(6):
        instance = random_instance(seed, 32, 10, 0.2)
        n = instance.num_agents
        h, c, m = net.initial_state(n)
        state = state_for(instance)

        @torch.no_grad()
        def value_fn(agents, obs, vec):
            index = torch.as_tensor(agents)
            feat, h2, _ = net.encoder(torch.as_tensor(obs), torch.as_tensor(vec), h[index], c[index])
            _, v_ex, v_in, _, _ = net.heads(feat, h2, m[index])
            return (v_ex + 0.2 * v_in).double().numpy()

        policies = np.random.default_rng(seed).dirichlet(np.ones(5), n)
        actions = draw_actions(policies, seed, np.arange(n), 0)
        a = resolve_conflicts(state, actions, policies, np.zeros(n), value_fn, seed=seed, step=0)
        b = resolve_conflicts(state, actions, policies, np.zeros(n), value_fn, seed=seed, step=0, naive=True)
        assert np.array_equal(a.actions, b.actions), seed


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), agents=st.integers(2, 40), size=st.integers(5, 14), radius=st.integers(0, 3))
def test_a_rounds_hypotheses_at_once_equal_their_definition_conflict_by_conflict(seed, agents, size, radius):
    """``_hypotheses`` builds every conflict of a round at once: per conflict, hypothesis ``h`` keeps
    member ``h``'s action and gives the other members their alternatives (everyone else keeps the drawn
    action), and the deciding agents are the members and those whose next cell is within ``radius``
    (Chebyshev) of a cell some hypothesis gives a member, or of a member's cell now."""
    rng = np.random.default_rng(seed)
    instance = random_instance(seed, min(agents, size * size // 3), size, 0.15)
    state = state_for(instance)
    n = instance.num_agents
    actions = rng.integers(0, 5, n)
    targets = check_joint_move(instance.grid, instance.starts, actions).targets
    groups = np.array_split(rng.permutation(n), rng.integers(1, n + 1))
    pending = [(np.sort(g), rng.integers(0, 5, len(g)), False, 0.5) for g in groups if len(g) >= 2]
    if not pending:
        return
    got = tie_breaking._hypotheses(state, actions, targets, pending, radius)
    assert len(got) == len(pending)
    for (members, alternatives, _, _), (joint, affected) in zip(pending, got):
        expected_joint = np.tile(actions, (len(members), 1))
        cells = [tuple(c) for c in instance.starts[members]]
        for h in range(len(members)):
            for j, agent in enumerate(members):
                expected_joint[h, agent] = actions[agent] if h == j else alternatives[j]
            cells += [tuple(c) for c in check_joint_move(instance.grid, instance.starts, expected_joint[h]).targets[members]]
        expected = [k for k in range(n) if k in members or any(max(abs(targets[k][0] - r), abs(targets[k][1] - c)) <= radius for r, c in cells)]
        np.testing.assert_array_equal(joint, expected_joint)
        np.testing.assert_array_equal(affected, expected)


def test_hypotheses_in_one_batch_equal_one_call_each():
    """``hypothetical_observations_of`` (every hypothesis of a round at once) gives the rows of one
    ``hypothetical_observations`` call per joint move, buffers and rewards included."""
    config = EnvConfig(num_agents=10, size=10, density=0.2, blocking=False)
    env = ScrimpEnv(config)
    env.reset(seed=6)
    rng = np.random.default_rng(2)
    for _ in range(5):
        state = env._vector.decision_state()
        joints = np.stack([resolve_conflicts(state, rng.integers(0, 5, 10), np.full((10, 5), 0.2), np.zeros(10), None, seed=k, step=0,
                                             mode="random").actions for k in range(4)])
        viewers = [rng.choice(10, size=int(rng.integers(1, 11)), replace=False) for _ in range(4)]
        obs, vec = hypothetical_observations_of(state, joints, viewers)
        start = 0
        for joint, seen in zip(joints, viewers):
            one_obs, one_vec = hypothetical_observations(state, joint, seen)
            np.testing.assert_array_equal(obs[start : start + len(seen)], one_obs)
            np.testing.assert_array_equal(vec[start : start + len(seen)], one_vec)
            start += len(seen)
        env.step(joints[0])


def test_hypothetical_observation_is_the_next_observation_of_the_world():
    """What tie-breaking values is what the environment will show after that joint move."""
    config = EnvConfig(num_agents=6, size=8, density=0.1, blocking=False)
    env = ScrimpEnv(config)
    env.reset(seed=3)
    vector = env._vector
    rng = np.random.default_rng(0)
    for _ in range(15):
        state = vector.decision_state()
        actions = resolve_conflicts(state, rng.integers(0, 5, 6), np.full((6, 5), 0.2), np.zeros(6), None, seed=0, step=0, mode="random").actions
        predicted_obs, predicted_vec = hypothetical_observations(state, actions, np.arange(6))
        observation, _, terminated, truncated, _ = env.step(actions)
        np.testing.assert_array_equal(predicted_obs, observation["obs"])
        np.testing.assert_allclose(predicted_vec, observation["vec"], rtol=1e-6)
        if terminated[0] or truncated[0]:
            break
