"""The POGEMA integration (scrimp_runtime.integrations.pogema): the same instances played through POGEMA's
env and through our World give the same positions step by step and the same metrics; the conversions go
both ways; what cannot be mapped is refused by name.

POGEMA pins numpy <= 1.26, so these run in .venv-pogema (scripts/setup_pogema.sh; scripts/test.sh runs
them there) and are skipped where pogema is not installed.
"""

from __future__ import annotations

import numpy as np
import pytest

pogema = pytest.importorskip("pogema")
from pogema import GridConfig, pogema_v0  # noqa: E402

from scrimp_runtime import EpisodeRecorder, GridMap, Instance, Planner, World, random_instance  # noqa: E402
from scrimp_runtime.integrations.pogema import (PogemaError, PogemaTasks, PolicySettings, ScrimpPolicy, global_state_env,  # noqa: E402
                                                grid_config_from_instance, instance_from_env, instance_from_grid_config, unpad)
from scrimp_runtime.planning.lifelong import PIBTStepper, PlannerStepper, run_lifelong  # noqa: E402
from scrimp_runtime.planning.pibt import solve_reference  # noqa: E402
from scrimp_runtime.world.metrics import pogema_metrics  # noqa: E402
from scrimp_runtime.world.tasks import TaskStream  # noqa: E402


def config(**fields) -> GridConfig:
    base = dict(num_agents=12, size=12, density=0.3, seed=1, on_target="nothing", collision_system="soft", observation_type="MAPF",
                obs_radius=2, max_episode_steps=48)
    return GridConfig(**(base | fields))


def play_pogema(env, policy) -> tuple[np.ndarray, dict]:
    """Every agent's unpadded cell after each step (``[0]`` the start) and POGEMA's metrics at the end."""
    observations, _ = env.reset()
    policy.reset_states()
    grid = env.unwrapped.grid
    cells = [np.array(grid.get_agents_xy(ignore_borders=True))]
    while True:
        observations, _, terminated, truncated, infos = env.step(policy.act(observations))
        cells.append(np.array(env.unwrapped.grid.get_agents_xy(ignore_borders=True)))
        if all(terminated) or all(truncated):
            return np.stack(cells), infos[0]["metrics"]


def play_world(instance: Instance, seed: int) -> tuple[np.ndarray, object]:
    """The same instance in our World, ``Planner`` deciding: the cells after each step and our metrics."""
    world, planner = World.from_instance(instance), Planner(instance.grid, seed=seed)
    recorder = EpisodeRecorder(world.on_goal)
    cells = [world.positions.copy()]
    for _ in range(instance.max_steps):
        if world.solved:
            break
        decisions = planner.step({k: (tuple(c), tuple(g)) for k, (c, g) in enumerate(zip(world.positions.tolist(), world.goals.tolist()))})
        outcome = world.step([decisions[k].action for k in range(world.num_agents)])
        recorder.record(outcome.hit_obstacle, outcome.on_goal)
        cells.append(world.positions.copy())
    return np.stack(cells), recorder.finish()


# ------------------------------------------------------------------------------------------ one-shot
@pytest.mark.parametrize("fields", [dict(seed=1), dict(seed=4, num_agents=20, size=14, obs_radius=1), dict(seed=7, density=0.1, obs_radius=5)],
                         ids=["12-agents", "20-agents-radius-1", "sparse-radius-5"])
def test_one_shot_pogema_and_our_world_take_the_same_steps_and_report_the_same_metrics(fields):
    env = pogema_v0(config(**fields))
    env.reset()
    instance = instance_from_env(env)
    assert instance.max_steps == 48 and instance.seed == fields["seed"]
    through_pogema, theirs = play_pogema(env, ScrimpPolicy(seed=3))
    through_world, ours = play_world(instance, seed=3)
    assert np.array_equal(through_pogema, through_world)  # soft collisions execute our joint moves unchanged
    assert theirs == pogema_metrics(ours)
    # POGEMA never starts an agent on its target: its definitions are ours there
    assert (theirs["CSR"], theirs["ISR"], theirs["SoC"], theirs["makespan"]) == (
        ours.cooperative_success_rate, ours.individual_success_rate, ours.sum_of_costs, ours.makespan)


@pytest.mark.parametrize("seed", [2, 3, 4])
def test_an_unsolved_episode_is_reported_alike_at_the_step_limit(seed):
    env = pogema_v0(config(seed=seed, num_agents=30, size=12, density=0.2, max_episode_steps=6))
    env.reset()
    instance = instance_from_env(env)  # (where the env stands: before the episode)
    through_pogema, theirs = play_pogema(env, ScrimpPolicy(seed=0))
    through_world, ours = play_world(instance, seed=0)
    assert np.array_equal(through_pogema, through_world) and len(through_world) == 7
    assert theirs["CSR"] == 0.0 and theirs == pogema_metrics(ours)


def test_an_agent_resting_on_its_target_costs_one_step_in_pogema_and_none_here():
    instance = random_instance(5, 6, 10, 0.2)
    goals = instance.goals.copy()
    goals[0] = instance.starts[0]  # agent 0 starts on its goal
    resting = Instance(instance.grid, instance.starts, goals, max_steps=40)
    env = pogema_v0(grid_config_from_instance(resting))
    through_pogema, theirs = play_pogema(env, ScrimpPolicy(seed=0))
    through_world, ours = play_world(resting, seed=0)
    assert np.array_equal(through_pogema, through_world)
    assert np.all(through_world[:, 0] == resting.starts[0])  # (no one needed its cell)
    assert theirs["SoC"] == ours.sum_of_costs + 1 == ours.pogema_sum_of_costs
    assert theirs == pogema_metrics(ours)


def test_plain_pibt_through_the_adapter_is_the_scrimp_eval_reference():
    env = pogema_v0(config(seed=3, num_agents=16))
    env.reset()
    instance = instance_from_env(env)
    through_pogema, _ = play_pogema(env, ScrimpPolicy(planner="pibt"))
    paths, _ = solve_reference(instance, instance.max_steps)
    assert np.array_equal(through_pogema, paths)


# ------------------------------------------------------------------------------------------ lifelong
@pytest.mark.parametrize("planner", ["scrimp", "pibt"])
def test_lifelong_pogema_and_run_lifelong_take_the_same_steps_and_count_the_same_throughput(planner):
    env = pogema_v0(config(on_target="restart", seed=5, num_agents=10, max_episode_steps=40))
    env.reset()
    tasks, instance = PogemaTasks(env), instance_from_env(env)
    through_pogema, theirs = play_pogema(env, ScrimpPolicy(planner=planner, seed=2))
    stepper = PlannerStepper(Planner(instance.grid, seed=2)) if planner == "scrimp" else PIBTStepper(instance.grid, seed=2)
    cells = [instance.starts]

    def recording(positions, goals, step):
        cells.append(np.asarray(stepper(positions, goals, step)))
        return cells[-1]

    result = run_lifelong(recording, instance.grid, instance.starts, tasks, 40)
    assert np.array_equal(through_pogema, np.stack(cells))
    assert result.arrivals.sum() > 10  # new targets came and were reached
    assert theirs == {"avg_throughput": result.throughput}


def test_a_lifelong_config_from_our_instance_hands_out_our_task_stream():
    instance = random_instance(9, 8, 12, 0.2)
    stream = TaskStream(instance.grid, instance.starts, 11, first=instance.goals)
    env = pogema_v0(grid_config_from_instance(instance, on_target="restart", tasks=stream, max_episode_steps=30))
    env.reset()
    assert instance_from_env(env) == instance
    replayed = PogemaTasks(env)
    assert all(replayed.goal(k, j) == stream.goal(k, j) for k in range(8) for j in range(3))
    through_pogema, theirs = play_pogema(env, ScrimpPolicy(seed=0))
    result = run_lifelong(PlannerStepper(Planner(instance.grid, seed=0)), instance.grid, instance.starts, stream, 30)
    assert theirs == {"avg_throughput": result.throughput}


# ------------------------------------------------------------------------------------------ conversions
def test_an_instance_goes_to_a_grid_config_and_back_unchanged():
    instance = Instance(random_instance(2, 10, 15, 0.3).grid, random_instance(2, 10, 15, 0.3).starts, random_instance(2, 10, 15, 0.3).goals,
                        max_steps=77, seed=4)
    grid_config = grid_config_from_instance(instance, obs_radius=3)
    assert (grid_config.on_target, grid_config.collision_system, grid_config.max_episode_steps, grid_config.seed) == ("nothing", "soft", 77, 4)
    back = instance_from_grid_config(grid_config)
    assert back == instance and back.max_steps == 77
    assert instance_from_grid_config(grid_config.dict()) == instance


def test_unpad_takes_the_map_out_of_the_border_of_any_radius():
    for radius in (1, 2, 5):
        env = pogema_v0(config(obs_radius=radius, seed=6))
        env.reset()
        grid = unpad(env.unwrapped.grid.get_obstacles(), radius)
        assert grid == GridMap(env.unwrapped.grid.get_obstacles(ignore_borders=True) == 1) and grid.shape == (12, 12)


def test_the_policy_reads_pomapf_and_default_observations_through_global_state_env():
    expected, _ = play_pogema(pogema_v0(config(seed=8)), ScrimpPolicy(seed=1))
    for observation_type in ("POMAPF", "default"):
        env = global_state_env(pogema_v0(config(seed=8, observation_type=observation_type)))
        assert np.array_equal(play_pogema(env, ScrimpPolicy(seed=1))[0], expected)


def test_a_new_map_starts_a_new_episode_without_reset_states():
    policy = ScrimpPolicy(seed=0)
    for seed in (1, 2):
        env = pogema_v0(config(seed=seed))
        observations, _ = env.reset()
        policy.act(observations)
        assert policy.grid == GridMap(env.unwrapped.grid.get_obstacles(ignore_borders=True) == 1) and policy.steps == 1


def test_pogemas_priority_collisions_hold_followers_back_and_the_policy_goes_on():
    env = pogema_v0(config(seed=1, collision_system="priority", max_episode_steps=64))
    _, metrics = play_pogema(env, ScrimpPolicy(seed=0))
    assert metrics["ISR"] > 0.5  # (the planner takes a held agent as one that stayed)


# ------------------------------------------------------------------------------------------ refused
def test_on_target_finish_is_refused_by_name():
    env = pogema_v0(config(on_target="finish"))
    env.reset()
    with pytest.raises(PogemaError, match="on_target='finish'"):
        instance_from_env(env)
    with pytest.raises(PogemaError, match="on_target='finish'"):
        global_state_env(pogema_v0(config(on_target="finish"))).reset()
    with pytest.raises(PogemaError, match="on_target='finish'"):
        grid_config_from_instance(random_instance(0, 2, 8, 0.0), on_target="finish")


@pytest.mark.parametrize("planner", ["scrimp", "pibt"])
def test_two_agents_on_one_cell_as_arrived_agents_of_on_target_finish_are_refused_by_name(planner):
    observations, _ = pogema_v0(config(obs_radius=2)).reset()  # (an env of on_target='finish' met without the wrapper)
    observations = [dict(o) for o in observations]
    observations[5]["global_xy"] = observations[2]["global_xy"]
    cell = tuple(v - 2 for v in observations[2]["global_xy"])
    with pytest.raises(PogemaError, match=f"agents 2 and 5 stand on one cell \\({cell[0]}, {cell[1]}\\).*on_target='finish'"):
        ScrimpPolicy(planner=planner).act(observations)


def test_observations_without_the_global_state_are_refused_with_the_fix():
    observations, _ = pogema_v0(config(observation_type="POMAPF")).reset()
    with pytest.raises(PogemaError, match="observation_type='MAPF'.*global_state_env"):
        ScrimpPolicy().act(observations)
    observations, _ = pogema_v0(config(observation_type="default")).reset()
    with pytest.raises(PogemaError, match="observation_type='MAPF'"):
        ScrimpPolicy().act(observations)
    with pytest.raises(PogemaError, match="non-empty list"):
        ScrimpPolicy().act([])


def test_a_grid_padded_by_another_radius_is_refused():
    env = pogema_v0(config(obs_radius=3))
    env.reset()
    padded = env.unwrapped.grid.get_obstacles()
    with pytest.raises(PogemaError, match="not all obstacles.*obs_radius 2"):
        unpad(padded, 2)
    with pytest.raises(PogemaError, match="at least 9x9"):
        unpad(np.ones((6, 6)), 4)
    with pytest.raises(PogemaError, match="obs_radius must be an integer >= 1"):
        unpad(padded, 0)
    observations, _ = env.reset()
    observations[0]["obstacles"] = observations[0]["obstacles"][:, :-1]
    with pytest.raises(PogemaError, match="square"):
        ScrimpPolicy().act(observations)


def test_positions_outside_the_map_are_refused_by_agent():
    observations, _ = pogema_v0(config(obs_radius=2)).reset()
    observations = [dict(o) for o in observations]
    observations[3]["global_xy"] = (0, 0)  # on the padding, outside the ring
    with pytest.raises(PogemaError, match="agent 3: its position \\(0, 0\\) \\(padded\\) lies outside"):
        ScrimpPolicy().act(observations)


def test_agents_sharing_a_target_in_a_one_shot_env_are_refused():
    shared = config(map=[[0] * 6 for _ in range(6)], agents_xy=[[0, 0], [5, 5]], targets_xy=[[3, 3], [3, 3]], num_agents=2)
    env = pogema_v0(shared)
    env.reset()
    with pytest.raises(PogemaError, match="agents 0 and 1: two goals in cell \\(3, 3\\).*its own goal"):
        instance_from_env(env)
    with pytest.raises(PogemaError, match="two goals in cell"):
        global_state_env(pogema_v0(shared)).reset()


def test_bad_policy_settings_are_refused_by_name():
    with pytest.raises(PogemaError, match="planner must be one of scrimp, pibt"):
        PolicySettings(planner="astar")
    with pytest.raises(PogemaError, match="tie_break must be one of"):
        PolicySettings(tie_break="coin")
    with pytest.raises(PogemaError, match="no model"):
        PolicySettings(planner="pibt", model="somewhere")
    with pytest.raises(PogemaError, match="seed must be an integer"):
        PolicySettings(seed=-1)
    with pytest.raises(PogemaError, match="not both"):
        ScrimpPolicy(PolicySettings(), seed=2)


def test_a_lifelong_config_needs_a_task_stream_and_agents_with_somewhere_to_go():
    with pytest.raises(PogemaError, match="give tasks="):
        grid_config_from_instance(Instance(GridMap.from_text("....\n....\n"), [[0, 0]], [[1, 3]]), on_target="restart")
    lonely = Instance(GridMap.from_text(".#..\n##..\n"), [[0, 0], [0, 2]], [[0, 0], [1, 3]], seed=1)
    with pytest.raises(PogemaError, match="agent 0 is alone in a region of one cell"):
        grid_config_from_instance(lonely, on_target="restart")
