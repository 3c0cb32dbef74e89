"""World (bad instances, refused joint moves) and the training environments ScrimpEnv / VectorScrimpEnv."""

from __future__ import annotations

import numpy as np
import pytest

from scrimp_runtime import (
    ConflictError,
    DistanceCache,
    EnvConfig,
    EpisodeMetrics,
    GridMap,
    Instance,
    InstanceError,
    ScrimpEnv,
    ScrimpError,
    VectorScrimpEnv,
    World,
)

S, U, D, L, R = 0, 1, 2, 3, 4
KEPT_VEC_COLUMNS = [0, 1, 2, 3, 6]  # vec columns 4 and 5 depend on the episode's keyed buffer draws


def cells(*pairs):
    return np.array(pairs, dtype=np.int64).reshape(-1, 2)


def instance(text: str, starts, goals) -> Instance:
    return Instance(GridMap.from_text(text), cells(*starts), cells(*goals))


def assert_info_equal(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for key in a:
        if isinstance(a[key], np.ndarray):
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)
        else:
            assert a[key] == b[key], key


# ====================================================================================== World
class TestWorldRefusesBadInstances:
    GRID = GridMap.from_text("...\n.@.\n...\n@@@\n...")  # row 4 is cut off from rows 0-2

    @pytest.mark.parametrize(
        "starts, goals, message",
        [
            ([(0, 0), (1, 1)], [(0, 2), (2, 2)], r"agent 1: start \(1, 1\) is on an obstacle"),
            ([(0, 0), (0, 1)], [(0, 2), (1, 1)], r"agent 1: goal \(1, 1\) is on an obstacle"),
            ([(0, 0), (5, 0)], [(0, 2), (2, 2)], r"agent 1: start \(5, 0\) is outside the 5x3 map"),
            ([(0, 0), (0, 1)], [(0, -1), (2, 2)], r"agent 0: goal \(0, -1\) is outside the 5x3 map"),
            ([(0, 0), (0, 0)], [(0, 2), (2, 2)], r"agents 0 and 1: two starts in cell \(0, 0\)"),
            ([(0, 0), (0, 1)], [(2, 2), (2, 2)], r"agents 0 and 1: two goals in cell \(2, 2\)"),
            ([(0, 0), (0, 1)], [(4, 1), (2, 2)], r"agent 0: goal \(4, 1\) is unreachable from start \(0, 0\)"),
            ([(0, 0), (0, 1)], [(0, 2)], r"2 starts but 1 goals"),
            ([(0, 0, 0)], [(0, 2, 0)], r"starts must be an \(N, 2\) array"),
            ([(0.5, 0.0)], [(0.0, 2.0)], r"starts cells must be integers"),
        ],
    )
    def test_bad_instance(self, starts, goals, message):
        with pytest.raises(InstanceError, match=message) as error:
            World(self.GRID, np.array(starts), np.array(goals))
        assert isinstance(error.value, ScrimpError)
        assert isinstance(error.value, ValueError)

    def test_good_instance_is_copied(self):
        starts, goals = cells((0, 0), (4, 0)), cells((2, 2), (4, 2))
        w = World(self.GRID, starts, goals)
        starts[0] = (0, 1)
        assert w.positions.tolist() == [[0, 0], [4, 0]]
        assert w.goals.tolist() == [[2, 2], [4, 2]]
        assert w.time == 0
        assert w.num_agents == 2
        np.testing.assert_array_equal(w.distance_to_goal(), [4, 2])

    def test_distance_cache_of_another_map_is_a_scrimp_error(self):
        other = DistanceCache(GridMap.from_text("...\n..."))
        with pytest.raises(ScrimpError, match="another map"):
            World(self.GRID, cells((0, 0)), cells((2, 2)), distances=other)

    def test_distance_cache_of_another_map_is_refused(self):
        other = DistanceCache(GridMap.from_text("...\n..."))
        with pytest.raises(ValueError, match="another map"):
            World(self.GRID, cells((0, 0)), cells((2, 2)), distances=other)


def test_world_step_conflict_leaves_positions_and_time_unchanged():
    grid = GridMap.from_text("....\n....")
    w = World(grid, cells((0, 0), (0, 2), (1, 3)), cells((0, 3), (1, 0), (1, 1)))
    w.step([R, S, L])  # legal: (0, 1), (0, 2), (1, 2)
    assert w.time == 1
    before = w.positions.copy()
    np.testing.assert_array_equal(before, [[0, 1], [0, 2], [1, 2]])
    report = w.check([R, S, U])  # check executes nothing
    assert not report.conflict_free
    with pytest.raises(ConflictError, match=r"vertex conflict of agents \[0, 1, 2\] in cell \(0, 2\)"):
        w.step([R, S, U])
    np.testing.assert_array_equal(w.positions, before)
    assert w.time == 1
    with pytest.raises(ConflictError, match="swap conflict of agents 0 and 1"):
        w.step([R, L, S])
    np.testing.assert_array_equal(w.positions, before)
    assert w.time == 1


# ====================================================================================== ScrimpEnv
def test_reset_shapes_and_dtypes():
    env = ScrimpEnv(EnvConfig(num_agents=8, size=10, density=0.2))
    observation, info = env.reset(seed=3)
    assert set(observation) == {"obs", "vec"}
    assert observation["obs"].shape == (8, 8, 3, 3)
    assert observation["obs"].dtype == np.float32
    assert observation["vec"].shape == (8, 7)
    assert observation["vec"].dtype == np.float32
    assert set(info) == {"positions", "goals", "on_goal", "valid_actions", "blocking", "collided"}
    np.testing.assert_array_equal(info["positions"], env.instance.starts)
    np.testing.assert_array_equal(info["goals"], env.instance.goals)
    assert info["valid_actions"].shape == (8, 5)
    # histories are zero at the start of an episode
    np.testing.assert_array_equal(observation["vec"][:, 3:], np.zeros((8, 4), np.float32))
    assert env.time == 0


def test_fov_5_shapes():
    env = ScrimpEnv(EnvConfig(num_agents=3, size=10, density=0.1, fov=5))
    observation, _ = env.reset(seed=1)
    assert observation["obs"].shape == (3, 8, 5, 5)


def test_same_seed_same_episode():
    config = EnvConfig(num_agents=8)
    first, second = ScrimpEnv(config), ScrimpEnv(config)
    obs_a, info_a = first.reset(seed=2024)
    obs_b, info_b = second.reset(seed=2024)
    assert first.instance == second.instance
    for key in obs_a:
        np.testing.assert_array_equal(obs_a[key], obs_b[key])
    assert_info_equal(info_a, info_b)
    rng = np.random.default_rng(0)
    steps = 0
    for _ in range(50):
        actions = rng.integers(0, 5, size=8)
        out_a = first.step(actions)
        out_b = second.step(actions)
        for key in out_a[0]:
            np.testing.assert_array_equal(out_a[0][key], out_b[0][key])
        for a, b in zip(out_a[1:4], out_b[1:4]):
            np.testing.assert_array_equal(a, b)
        assert_info_equal(out_a[4], out_b[4])
        steps += 1
        if out_a[2].any() or out_a[3].any():
            break
    assert steps >= 10
    # a second reset with the seed reproduces the first observation
    again, _ = first.reset(seed=2024)
    for key in again:
        np.testing.assert_array_equal(again[key], obs_a[key])


def test_different_seeds_give_different_instances():
    env = ScrimpEnv(EnvConfig(num_agents=4, size=10, density=0.2))
    env.reset(seed=1)
    a = env.instance
    env.reset(seed=2)
    assert env.instance != a


def test_options_instance_is_used():
    inst = instance("...\n.@.\n...", [(0, 0), (2, 2)], [(2, 0), (0, 2)])
    env = ScrimpEnv(EnvConfig(num_agents=2))
    observation, info = env.reset(seed=0, options={"instance": inst})
    assert env.instance is inst
    np.testing.assert_array_equal(info["positions"], [[0, 0], [2, 2]])
    np.testing.assert_array_equal(info["goals"], [[2, 0], [0, 2]])
    np.testing.assert_array_equal(info["on_goal"], [False, False])
    # agent 0 at the top-left corner: outside the map and the centre obstacle read as obstacles
    np.testing.assert_array_equal(observation["obs"][0, 4], [[1, 1, 1], [1, 0, 0], [1, 0, 1]])
    # agent 1 sees agent 0? no: (0, 0) is two cells away; its goal (0, 2) is also two cells up
    np.testing.assert_array_equal(observation["obs"][1, 5], np.zeros((3, 3)))
    np.testing.assert_array_equal(observation["obs"][1, 4], [[1, 0, 1], [0, 0, 1], [1, 1, 1]])
    # direction to the goal: agent 0 goal is 2 rows down (dy/d = 1, dx/d = 0)
    np.testing.assert_array_equal(observation["vec"][0, :2], [0.0, 1.0])
    np.testing.assert_array_equal(observation["vec"][1, :2], [0.0, -1.0])
    # agent 0 closer-map "down" is 1 at the centre (moving down from (0, 0) gets closer to (2, 0))
    assert observation["obs"][0, 1, 1, 1] == 1.0
    assert observation["obs"][0, 3, 1, 1] == 0.0
    with pytest.raises(ScrimpError, match="Instance"):
        env.reset(seed=0, options={"instance": "not an instance"})


def test_instance_with_wrong_agent_count_is_refused():
    inst = instance("...", [(0, 0)], [(0, 2)])
    with pytest.raises(ScrimpError, match="1 agents, the environment 2"):
        ScrimpEnv(EnvConfig(num_agents=2)).reset(options={"instance": inst})


def test_step_before_reset_is_refused():
    with pytest.raises(ScrimpError, match="reset"):
        ScrimpEnv(EnvConfig(num_agents=2, size=5)).step([0, 0])


# ----------------------------------------------------------------------------- reward table
REWARD_MAP = ".....\n.@...\n.....\n.....\n....."
REWARD_STARTS = [(0, 0), (2, 2), (1, 0), (3, 0), (4, 0), (3, 3), (2, 4), (0, 3), (1, 3)]
REWARD_GOALS = [(4, 4), (2, 2), (0, 4), (4, 2), (4, 3), (0, 2), (2, 0), (2, 1), (3, 1)]
REWARD_ACTIONS = [
    U,  # 0: bumps into the top edge                 -> -2
    S,  # 1: stays on its goal                        -> 0
    R,  # 2: bumps into the obstacle (1, 1)           -> -2
    S,  # 3: stays off its goal                       -> -0.3
    R,  # 4: moves (4, 0) -> (4, 1)                   -> -0.3
    R,  # 5: into (3, 4) ...                          -> -2 (stopped)
    D,  # 6: ... together with agent 6                -> -2 (stopped)
    D,  # 7: into (1, 3) where agent 8 stays          -> -2 (stopped)
    S,  # 8: stays off its goal, not stopped          -> -0.3
]


def test_reward_table():
    inst = instance(REWARD_MAP, REWARD_STARTS, REWARD_GOALS)
    env = ScrimpEnv(EnvConfig(num_agents=9))
    env.reset(seed=0, options={"instance": inst})
    observation, rewards, terminations, truncations, info = env.step(REWARD_ACTIONS)
    expected = np.array([-2.0, 0.0, -2.0, -0.3, -0.3, -2.0, -2.0, -2.0, -0.3], dtype=np.float32)
    assert rewards.dtype == np.float32
    np.testing.assert_array_equal(rewards, expected)
    np.testing.assert_array_equal(info["collided"], [True, False, True, False, False, True, True, True, False])
    np.testing.assert_array_equal(info["blocking"], np.zeros(9, bool))
    moved = [list(c) for c in REWARD_STARTS]
    moved[4] = [4, 1]
    np.testing.assert_array_equal(info["positions"], moved)
    np.testing.assert_array_equal(info["on_goal"], [False, True] + [False] * 7)
    assert not terminations.any() and not truncations.any()
    # vec[:, 3] is the extrinsic reward of the step just taken
    np.testing.assert_array_equal(observation["vec"][:, 3], expected)
    # vec[:, 6] is the executed action: the stop rule turned agents 5, 6, 7 into "stay", and the
    # agents that bumped into the edge or an obstacle (0, 2) did not move either
    np.testing.assert_array_equal(observation["vec"][:, 6], [S, S, S, S, R, S, S, S, S])
    # so "going straight back" is judged from where they are: agent 0 may go down again
    assert info["valid_actions"][0].tolist() == [True, False, True, False, True]


def test_vec_history_columns_follow_the_previous_step():
    inst = instance("....\n....", [(0, 0), (1, 3)], [(0, 3), (1, 0)])
    env = ScrimpEnv(EnvConfig(num_agents=2))
    observation, _ = env.reset(seed=0, options={"instance": inst})
    np.testing.assert_array_equal(observation["vec"][:, [3, 6]], [[0, 0], [0, 0]])
    for actions in ([R, L], [R, S], [D, L], [S, U]):
        observation, rewards, *_ = env.step(actions)
        np.testing.assert_array_equal(observation["vec"][:, 3], rewards)
        np.testing.assert_array_equal(observation["vec"][:, 6], actions)
    np.testing.assert_array_equal(env.positions, [[1, 2], [0, 1]])


def test_blocking_on_a_corridor_cut_off():
    # agent 0 sits on its goal in the middle of a corridor, cutting agents 1 and 2 off from theirs
    inst = instance(".......", [(0, 3), (0, 0), (0, 1)], [(0, 3), (0, 6), (0, 5)])
    env = ScrimpEnv(EnvConfig(num_agents=3))
    env.reset(seed=0, options={"instance": inst})
    observation, rewards, _, _, info = env.step([S, S, R])
    np.testing.assert_array_equal(rewards, np.array([0.0 - 2.0, -0.3, -0.3], dtype=np.float32))
    np.testing.assert_array_equal(info["blocking"], [True, False, False])
    np.testing.assert_array_equal(observation["vec"][:, 3], rewards)
    # an agent on its goal blocking one agent gets -1; when it leaves its goal, no blocking term
    observation, rewards, _, _, info = env.step([R, S, S])
    np.testing.assert_array_equal(rewards, np.array([-0.3, -0.3, -0.3], dtype=np.float32))
    np.testing.assert_array_equal(info["blocking"], [False, False, False])


def test_blocking_one_agent():
    inst = instance(".....", [(0, 2), (0, 0)], [(0, 2), (0, 4)])
    env = ScrimpEnv(EnvConfig(num_agents=2))
    env.reset(seed=0, options={"instance": inst})
    _, rewards, _, _, info = env.step([S, S])
    np.testing.assert_array_equal(rewards, np.array([-1.0, -0.3], dtype=np.float32))
    np.testing.assert_array_equal(info["blocking"], [True, False])


def bypass_map(rows: int) -> str:
    """A 5-wide corridor (row 0) with a bypass ``rows`` rows down: detour = 2 * rows extra moves."""
    middle = [".@@@."] * (rows - 1)
    return "\n".join([".....", *middle, "....."])


@pytest.mark.parametrize("rows, blocks", [(5, False), (6, True)])
def test_blocking_threshold_is_more_than_ten_extra_moves(rows, blocks):
    inst = instance(bypass_map(rows), [(0, 2), (0, 0)], [(0, 2), (0, 4)])
    env = ScrimpEnv(EnvConfig(num_agents=2))
    env.reset(seed=0, options={"instance": inst})
    _, rewards, _, _, info = env.step([S, S])
    np.testing.assert_array_equal(rewards, np.array([-1.0 if blocks else 0.0, -0.3], dtype=np.float32))
    np.testing.assert_array_equal(info["blocking"], [blocks, False])


def test_blocking_off_when_disabled():
    inst = instance(".....", [(0, 2), (0, 0)], [(0, 2), (0, 4)])
    env = ScrimpEnv(EnvConfig(num_agents=2, blocking=False))
    env.reset(seed=0, options={"instance": inst})
    _, rewards, _, _, info = env.step([S, S])
    np.testing.assert_array_equal(rewards, np.array([0.0, -0.3], dtype=np.float32))
    np.testing.assert_array_equal(info["blocking"], [False, False])


# ----------------------------------------------------------------------------- episode ends
def test_termination_when_all_agents_are_on_goal_at_once():
    inst = instance("....", [(0, 0), (0, 3)], [(0, 1), (0, 2)])
    env = ScrimpEnv(EnvConfig(num_agents=2, max_steps=10))
    env.reset(seed=0, options={"instance": inst})
    _, rewards, terminations, truncations, info = env.step([R, S])
    np.testing.assert_array_equal(rewards, np.array([-0.3, -0.3], dtype=np.float32))
    np.testing.assert_array_equal(terminations, [False, False])
    np.testing.assert_array_equal(truncations, [False, False])
    assert "episode" not in info
    _, rewards, terminations, truncations, info = env.step([S, L])
    np.testing.assert_array_equal(rewards, np.array([0.0, -0.3], dtype=np.float32))
    np.testing.assert_array_equal(terminations, [True, True])
    np.testing.assert_array_equal(truncations, [False, False])
    metrics = info["episode"]
    assert isinstance(metrics, EpisodeMetrics)
    assert metrics.solved is True
    assert metrics.episode_length == 2 == env.time
    assert metrics.max_reached == 2
    assert metrics.collision_rate == 0.0
    assert metrics.individual_success_rate == 1.0
    assert metrics.sum_of_costs == 1 + 2
    assert metrics.makespan == 2
    with pytest.raises(ScrimpError, match="ended"):
        env.step([S, S])
    # reset starts a new episode
    env.reset(seed=0, options={"instance": inst})
    assert env.time == 0
    env.step([S, S])


def test_collision_rate_in_episode_metrics():
    inst = instance("...", [(0, 0), (0, 2)], [(0, 1), (0, 2)])
    env = ScrimpEnv(EnvConfig(num_agents=2))
    env.reset(seed=0, options={"instance": inst})
    env.step([U, S])  # agent 0 bumps the top edge
    env.step([L, R])  # both bump an edge
    *_, info = env.step([R, S])  # agent 0 arrives: solved at step 3
    metrics = info["episode"]
    assert metrics.episode_length == 3
    assert metrics.collision_rate == pytest.approx(100.0 * 3 / (3 * 2))
    assert metrics.sum_of_costs == 3 + 0  # agent 1 was on its goal from the start
    assert metrics.makespan == 3


def test_truncation_at_max_steps():
    inst = instance("...\n...\n...", [(0, 0), (2, 2)], [(2, 0), (0, 2)])
    env = ScrimpEnv(EnvConfig(num_agents=2, max_steps=3))
    env.reset(seed=0, options={"instance": inst})
    for step in (1, 2):
        _, _, terminations, truncations, info = env.step([S, S])
        assert not terminations.any() and not truncations.any()
        assert "episode" not in info
        assert env.time == step
    _, _, terminations, truncations, info = env.step([D, S])
    np.testing.assert_array_equal(terminations, [False, False])
    np.testing.assert_array_equal(truncations, [True, True])
    metrics = info["episode"]
    assert metrics.solved is False
    assert metrics.episode_length == 3
    assert metrics.individual_success_rate == 0.0
    assert metrics.max_reached == 0
    assert metrics.sum_of_costs == 6 and metrics.makespan == 3
    with pytest.raises(ScrimpError):
        env.step([S, S])


def test_solved_at_the_last_allowed_step_is_a_termination_not_a_truncation():
    inst = instance("...", [(0, 0), (0, 2)], [(0, 1), (0, 2)])
    env = ScrimpEnv(EnvConfig(num_agents=2, max_steps=2))
    env.reset(seed=0, options={"instance": inst})
    env.step([S, S])
    _, _, terminations, truncations, info = env.step([R, S])
    np.testing.assert_array_equal(terminations, [True, True])
    np.testing.assert_array_equal(truncations, [False, False])
    assert info["episode"].solved is True
    assert info["episode"].episode_length == 2


# ----------------------------------------------------------------------------- EnvConfig
@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"fov": 4}, "fov"),
        ({"fov": 1}, "fov"),
        ({"num_agents": 0}, "num_agents"),
        ({"max_steps": 0}, "max_steps"),
        ({"density": 1.5}, "density"),
        ({"density": -0.1}, "density"),
        ({"size": 1}, "size"),
        ({"map": "empty-10", "size": 10}, "map"),
    ],
)
def test_env_config_bad_values(kwargs, field):
    with pytest.raises(ScrimpError, match=field):
        EnvConfig(**kwargs)


# ====================================================================================== VectorScrimpEnv
def compare_world(v_obs, v_rewards, v_info, e, n, s_obs, s_rewards=None, s_info=None):
    agents = slice(e * n, (e + 1) * n)
    np.testing.assert_array_equal(v_obs["obs"][agents], s_obs["obs"])
    np.testing.assert_array_equal(v_obs["vec"][agents][:, KEPT_VEC_COLUMNS], s_obs["vec"][:, KEPT_VEC_COLUMNS])
    if s_rewards is not None:
        np.testing.assert_array_equal(v_rewards[agents], s_rewards)
    if s_info is not None:
        for key in ("positions", "goals", "on_goal", "valid_actions", "blocking", "collided"):
            np.testing.assert_array_equal(v_info[key][agents], s_info[key], err_msg=key)


@pytest.mark.parametrize("matched_seeds", [False, True])
def test_vector_env_worlds_equal_single_envs(matched_seeds):
    n, num_worlds = 6, 4
    config = EnvConfig(num_agents=n, size=10, density=0.25)
    venv = VectorScrimpEnv(num_worlds, config)
    v_obs, v_info = venv.reset(seed=11)
    assert v_obs["obs"].shape == (n * num_worlds, 8, 3, 3)
    np.testing.assert_array_equal(v_info["world"], np.repeat(np.arange(num_worlds), n))
    singles, s_obs = [], []
    for e in range(num_worlds):
        env = ScrimpEnv(config)
        seed = int(venv.episode_seed[e]) if matched_seeds else 0
        obs, info = env.reset(seed=seed, options={"instance": venv.instances[e]})
        compare_world(v_obs, None, v_info, e, n, obs, None, info)
        singles.append(env)
        s_obs.append(obs)
    rng = np.random.default_rng(5)
    steps = 0
    for _ in range(30):
        actions = rng.integers(0, 5, size=n * num_worlds)
        v_obs, v_rewards, v_term, v_trunc, v_info = venv.step(actions)
        if v_term.any() or v_trunc.any():
            break
        assert v_info["episodes"] == []
        for e, env in enumerate(singles):
            obs, rewards, term, trunc, info = env.step(actions[e * n : (e + 1) * n])
            compare_world(v_obs, v_rewards, v_info, e, n, obs, rewards, info)
            if matched_seeds:  # the same episode seed: the buffer draws agree too
                np.testing.assert_array_equal(v_obs["vec"][e * n : (e + 1) * n], obs["vec"])
                np.testing.assert_array_equal(v_info["reward_in"][e * n : (e + 1) * n], info["reward_in"])
        steps += 1
    assert steps >= 20
    np.testing.assert_array_equal(venv.time, [steps] * num_worlds)


def test_vector_env_same_seed_reproduces():
    config = EnvConfig(num_agents=4, size=10, density=0.2)
    a, b = VectorScrimpEnv(3, config), VectorScrimpEnv(3, config)
    obs_a, _ = a.reset(seed=9)
    obs_b, _ = b.reset(seed=9)
    for key in obs_a:
        np.testing.assert_array_equal(obs_a[key], obs_b[key])
    rng = np.random.default_rng(1)
    for _ in range(10):
        actions = rng.integers(0, 5, size=12)
        out_a, out_b = a.step(actions), b.step(actions)
        for key in out_a[0]:
            np.testing.assert_array_equal(out_a[0][key], out_b[0][key])
        np.testing.assert_array_equal(out_a[1], out_b[1])


OPEN_5X5 = "\n".join(["....."] * 5)


def autoreset_setup(max_steps: int = 3, autoreset: bool = True):
    # world 0 is one step from solved; worlds 1 and 2 are far from their goals
    near = instance(OPEN_5X5, [(0, 0), (4, 4)], [(0, 1), (4, 3)])
    far1 = instance(OPEN_5X5, [(0, 0), (4, 4)], [(2, 2), (0, 4)])
    far2 = instance(OPEN_5X5, [(1, 1), (3, 3)], [(4, 0), (0, 3)])
    config = EnvConfig(num_agents=2, size=5, density=0.0, max_steps=max_steps)
    venv = VectorScrimpEnv(3, config, autoreset=autoreset)
    venv.reset(seed=7, instances=[near, far1, far2])
    return venv, config, (near, far1, far2)


def test_vector_env_autoreset():
    venv, config, (near, far1, far2) = autoreset_setup()
    twin = ScrimpEnv(config)  # world 1, run on its own
    twin.reset(seed=0, options={"instance": far1})

    actions = np.array([R, L, S, S, S, S])
    v_obs, v_rewards, v_term, v_trunc, v_info = venv.step(actions)
    np.testing.assert_array_equal(v_term, [True, True, False, False, False, False])
    np.testing.assert_array_equal(v_trunc, [False] * 6)
    np.testing.assert_array_equal(v_rewards, np.full(6, -0.3, np.float32))
    assert len(v_info["episodes"]) == 1
    world, metrics = v_info["episodes"][0]
    assert world == 0
    assert metrics == EpisodeMetrics(
        episode_length=1,
        solved=True,
        max_reached=2,
        collision_rate=0.0,
        num_agents=2,
        individual_success_rate=1.0,
        sum_of_costs=2,
        makespan=1,
        pogema_sum_of_costs=2,  # (POGEMA's definitions: each agent's first arrival, here the same)
        pogema_makespan=1,
    )
    # the final observation of world 0: both agents on their goals
    np.testing.assert_array_equal(v_info["final_agents"], [0, 1])
    final = v_info["final_observation"]
    assert final["obs"].shape == (2, 8, 3, 3) and final["vec"].shape == (2, 7)
    np.testing.assert_array_equal(final["vec"][:, :3], np.zeros((2, 3), np.float32))
    np.testing.assert_array_equal(final["vec"][:, 3], np.full(2, -0.3, np.float32))
    np.testing.assert_array_equal(final["obs"][:, 6, 1, 1], [1.0, 1.0])  # own goal at the centre
    # world 0 got a fresh episode; the others go on
    np.testing.assert_array_equal(venv.time, [0, 1, 1])
    fresh = venv.instances[0]
    assert fresh is not near and fresh.num_agents == 2
    np.testing.assert_array_equal(v_info["positions"][:2], fresh.starts)
    np.testing.assert_array_equal(v_info["goals"][:2], fresh.goals)
    np.testing.assert_array_equal(v_info["on_goal"][:2], [False, False])
    np.testing.assert_array_equal(v_obs["vec"][:2, 3:], np.zeros((2, 4), np.float32))  # histories reset
    fresh_env = ScrimpEnv(config)
    fresh_obs, fresh_info = fresh_env.reset(seed=0, options={"instance": fresh})
    compare_world(v_obs, None, None, 0, 2, fresh_obs)
    for key in ("positions", "goals", "on_goal", "valid_actions"):
        np.testing.assert_array_equal(v_info[key][:2], fresh_info[key], err_msg=key)
    # world 1 still agrees with its twin after world 0's map changed
    t_obs, t_rewards, _, _, t_info = twin.step(actions[2:4])
    compare_world(v_obs, v_rewards, v_info, 1, 2, t_obs, t_rewards, t_info)

    # step 2: nothing ends
    stay = np.zeros(6, dtype=np.int64)
    v_obs, v_rewards, v_term, v_trunc, v_info = venv.step(stay)
    assert v_info["episodes"] == []
    assert "final_observation" not in v_info
    np.testing.assert_array_equal(venv.time, [1, 2, 2])
    t_obs, t_rewards, _, _, t_info = twin.step(stay[2:4])
    compare_world(v_obs, v_rewards, v_info, 1, 2, t_obs, t_rewards, t_info)
    f_obs, f_rewards, _, _, f_info = fresh_env.step(stay[:2])
    compare_world(v_obs, v_rewards, v_info, 0, 2, f_obs, f_rewards, f_info)

    # step 3: worlds 1 and 2 reach max_steps = 3; world 0 (restarted) is at its step 2
    v_obs, v_rewards, v_term, v_trunc, v_info = venv.step(stay)
    np.testing.assert_array_equal(v_term, [False] * 6)
    np.testing.assert_array_equal(v_trunc, [False, False, True, True, True, True])
    assert [w for w, _ in v_info["episodes"]] == [1, 2]
    for _, m in v_info["episodes"]:
        assert m.solved is False and m.episode_length == 3 and m.individual_success_rate == 0.0
    np.testing.assert_array_equal(v_info["final_agents"], [2, 3, 4, 5])
    assert v_info["final_observation"]["obs"].shape == (4, 8, 3, 3)
    np.testing.assert_array_equal(venv.time, [2, 0, 0])
    assert venv.instances[1] is not far1 and venv.instances[2] is not far2
    f_obs, f_rewards, _, _, f_info = fresh_env.step(stay[:2])
    compare_world(v_obs, v_rewards, v_info, 0, 2, f_obs, f_rewards, f_info)


def test_vector_env_without_autoreset_refuses_to_step_an_ended_world():
    venv, _, _ = autoreset_setup(autoreset=False)
    _, _, v_term, _, v_info = venv.step([R, L, S, S, S, S])
    assert [w for w, _ in v_info["episodes"]] == [0]
    np.testing.assert_array_equal(venv.time, [1, 1, 1])
    with pytest.raises(ScrimpError, match=r"worlds \[0\] ended"):
        venv.step(np.zeros(6, dtype=np.int64))


def test_vector_env_bad_arguments():
    with pytest.raises(ScrimpError, match="num_worlds"):
        VectorScrimpEnv(0, EnvConfig(num_agents=2, size=5))
    venv = VectorScrimpEnv(2, EnvConfig(num_agents=2, size=5))
    with pytest.raises(ScrimpError, match="reset"):
        venv.step(np.zeros(4, dtype=np.int64))
    with pytest.raises(ScrimpError, match="needs 2 instances"):
        venv.reset(seed=0, instances=[instance(OPEN_5X5, [(0, 0), (1, 1)], [(2, 2), (3, 3)])])
    venv.reset(seed=0)
    with pytest.raises(ScrimpError, match="agent 3"):
        venv.step([0, 0, 0, 5])


def test_map_mixed_into_random_worlds_by_seed():
    config = EnvConfig(map="warehouse", map_probability=0.5)
    names = [config.draw_instance(seed).grid.name for seed in range(40)]
    on_map = sum(name == "warehouse" for name in names)
    assert 8 <= on_map <= 32  # both kinds drawn
    assert names == [config.draw_instance(seed).grid.name for seed in range(40)]  # a pure function of the seed
    assert config.tile_shape() == (40, 42)  # fits the 21x42 warehouse and the 40x40 random worlds


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"map": "warehouse", "map_probability": 1.5}, "map_probability"),
        ({"map_probability": 0.5}, "set map"),
        ({"map": "warehouse", "size": 20}, "fixes the map"),
    ],
)
def test_map_mix_rejects_bad_settings(kwargs, message):
    with pytest.raises(ScrimpError, match=message):
        EnvConfig(**kwargs)
