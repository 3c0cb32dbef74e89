"""EpisodeRecorder and summarize against hand-computed episodes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from scrimp_runtime import EpisodeMetrics, EpisodeRecorder, summarize
from scrimp_runtime.world.metrics import pogema_metrics, summarize_pogema

F, T = False, True


def play(recorder: EpisodeRecorder, script) -> None:
    for hit, on_goal in script:
        recorder.record(np.array(hit), np.array(on_goal))


# Two agents, five steps: agent 0 arrives at step 2, leaves at step 3, returns at step 4;
# agent 1 arrives at step 5. Three obstacle/edge collisions (agent 0 at step 1, both at step 3).
SCRIPT = [
    ([T, F], [F, F]),  # step 1
    ([F, F], [T, F]),  # step 2
    ([T, T], [F, F]),  # step 3
    ([F, F], [T, F]),  # step 4
    ([F, F], [T, T]),  # step 5
]


def test_hand_computed_solved_episode():
    recorder = EpisodeRecorder(np.array([F, F]))
    play(recorder, SCRIPT)
    metrics = recorder.finish()
    assert metrics == EpisodeMetrics(
        episode_length=5,
        solved=True,
        max_reached=2,
        collision_rate=30.0,  # 3 collisions / (5 steps * 2 agents) * 100
        num_agents=2,
        individual_success_rate=1.0,
        sum_of_costs=4 + 5,  # agent 0 is on its goal for good from step 4, agent 1 from step 5
        makespan=5,
        pogema_sum_of_costs=4 + 5,
        pogema_makespan=5,
    )
    assert metrics.cooperative_success_rate == 1.0
    assert metrics.as_dict() == {
        "episode_length": 5,
        "solved": True,
        "max_reached": 2,
        "collision_rate": 30.0,
        "num_agents": 2,
        "individual_success_rate": 1.0,
        "sum_of_costs": 9,
        "makespan": 5,
        "pogema_sum_of_costs": 9,
        "pogema_makespan": 5,
        "cooperative_success_rate": 1.0,
    }


def test_metrics_part_way_through_the_episode():
    recorder = EpisodeRecorder(np.array([F, F]))
    play(recorder, SCRIPT[:2])
    m = recorder.finish()
    assert (m.episode_length, m.solved, m.max_reached) == (2, False, 1)
    assert m.collision_rate == 25.0  # 1 / (2 * 2) * 100
    assert m.individual_success_rate == 0.5
    assert (m.sum_of_costs, m.makespan) == (2 + 2, 2)
    play(recorder, SCRIPT[2:3])  # agent 0 left its goal: nobody on goal, MR keeps its maximum
    m = recorder.finish()
    assert (m.episode_length, m.solved, m.max_reached) == (3, False, 1)
    assert m.collision_rate == 50.0  # 3 / (3 * 2) * 100
    assert m.individual_success_rate == 0.0
    assert m.cooperative_success_rate == 0.0
    assert (m.sum_of_costs, m.makespan) == (3 + 3, 3)
    play(recorder, SCRIPT[3:4])
    m = recorder.finish()
    assert (m.sum_of_costs, m.makespan, m.individual_success_rate) == (4 + 4, 4, 0.5)


def test_hand_computed_unsolved_episode():
    # three agents; agent 0 starts on its goal, leaves it at step 3 and is back at step 4;
    # agent 1 arrives at step 2; agent 2 never arrives
    recorder = EpisodeRecorder(np.array([T, F, F]))
    play(
        recorder,
        [
            ([F, T, F], [T, F, F]),
            ([F, F, F], [T, T, F]),
            ([F, F, F], [F, T, F]),
            ([F, F, F], [T, T, F]),
        ],
    )
    m = recorder.finish()
    assert m.episode_length == 4  # the number of steps, as it is unsolved
    assert m.solved is False
    assert m.max_reached == 2
    assert m.collision_rate == pytest.approx(100.0 / 12)
    assert m.num_agents == 3
    assert m.individual_success_rate == pytest.approx(2 / 3)
    assert m.cooperative_success_rate == 0.0
    assert m.sum_of_costs == 4 + 2 + 4
    assert m.makespan == 4


def test_agents_on_goal_from_the_start_cost_nothing():
    recorder = EpisodeRecorder(np.array([T, F]))
    assert recorder.finish().max_reached == 1
    play(recorder, [([F, F], [T, F]), ([F, F], [T, T])])
    m = recorder.finish()
    assert (m.episode_length, m.solved, m.sum_of_costs, m.makespan) == (2, True, 0 + 2, 2)


def test_episode_length_is_the_first_step_all_are_on_goal():
    recorder = EpisodeRecorder(np.array([F, F]))
    play(recorder, [([F, F], [T, F]), ([F, F], [T, T]), ([F, F], [F, T])])
    m = recorder.finish()
    assert m.solved is True
    assert m.episode_length == 2
    assert m.max_reached == 2


def test_batched_recorder_restart_leaves_other_worlds_alone():
    recorder = EpisodeRecorder(np.zeros((2, 2), dtype=bool))
    recorder.record(np.array([[T, F], [F, F]]), np.array([[T, F], [F, T]]))
    recorder.record(np.array([[F, F], [F, T]]), np.array([[T, T], [F, T]]))
    solved_world_0 = recorder.finish(0)
    assert solved_world_0 == EpisodeMetrics(2, True, 2, 25.0, 2, 1.0, 1 + 2, 2, 1 + 2, 2)
    before_world_1 = recorder.finish(1)
    assert before_world_1 == EpisodeMetrics(2, False, 1, 25.0, 2, 0.5, 2 + 1, 2, 2 + 1, 2)

    recorder.restart(np.array([0]), np.array([[F, T]]))
    assert recorder.finish(1) == before_world_1
    assert recorder.finish(0) == EpisodeMetrics(0, False, 1, 0.0, 2, 0.5, 0 + 0, 0, 1 + 1, 1)

    recorder.record(np.array([[F, F], [T, F]]), np.array([[F, T], [F, T]]))
    assert recorder.finish(0) == EpisodeMetrics(
        episode_length=1,
        solved=False,
        max_reached=1,
        collision_rate=0.0,
        num_agents=2,
        individual_success_rate=0.5,
        sum_of_costs=1 + 0,
        makespan=1,
        pogema_sum_of_costs=1 + 1,  # agent 1, on its goal from the restart on, costs a step in POGEMA
        pogema_makespan=1,
    )
    assert recorder.finish(1) == EpisodeMetrics(
        episode_length=3,
        solved=False,
        max_reached=1,
        collision_rate=pytest.approx(100.0 * 2 / 6),
        num_agents=2,
        individual_success_rate=0.5,
        sum_of_costs=3 + 1,
        makespan=3,
        pogema_sum_of_costs=3 + 1,
        pogema_makespan=3,
    )


# ----------------------------------------------------------------------------- summarize
def metrics(el, solved, mr, co, isr, soc, makespan, n=4):
    return EpisodeMetrics(el, solved, mr, co, n, isr, soc, makespan)


def test_summarize_hand_computed():
    episodes = [
        metrics(10, True, 4, 5.0, 1.0, 30, 10),
        metrics(20, True, 4, 15.0, 1.0, 50, 20),
        metrics(256, False, 2, 10.0, 0.5, 600, 256),
    ]
    s = summarize(episodes)
    assert s["episodes"] == 3
    assert s["EL"] == 15.0  # solved episodes only
    assert s["EL_std"] == 5.0
    assert s["MR"] == pytest.approx(10 / 3)
    assert s["MR_std"] == pytest.approx(math.sqrt(8 / 9))
    assert s["CO"] == pytest.approx(10.0)
    assert s["CO_std"] == pytest.approx(math.sqrt(50 / 3))
    assert s["SR"] == pytest.approx(200 / 3)
    assert s["ISR"] == pytest.approx(2.5 / 3)
    assert s["ISR_std"] == pytest.approx(math.sqrt(((1 / 6) ** 2 * 2 + (1 / 3) ** 2) / 3))
    assert s["CSR"] == pytest.approx(2 / 3)
    assert s["sum_of_costs"] == pytest.approx(680 / 3)
    assert s["sum_of_costs_std"] == pytest.approx(float(np.std([30, 50, 600])))
    assert s["makespan"] == pytest.approx(286 / 3)
    assert s["makespan_std"] == pytest.approx(float(np.std([10, 20, 256])))


def test_summarize_without_solved_episodes():
    s = summarize(iter([metrics(256, False, 1, 0.0, 0.25, 100, 256), metrics(256, False, 3, 2.0, 0.75, 90, 256)]))
    assert s["EL"] is None
    assert s["EL_std"] is None
    assert s["SR"] == 0.0
    assert s["CSR"] == 0.0
    assert s["MR"] == 2.0 and s["MR_std"] == 1.0
    assert s["ISR"] == 0.5 and s["ISR_std"] == 0.25
    assert s["makespan_std"] == 0.0


def test_summarize_single_episode():
    s = summarize([metrics(7, True, 4, 0.0, 1.0, 20, 7)])
    assert (s["EL"], s["EL_std"], s["SR"], s["CSR"]) == (7.0, 0.0, 100.0, 1.0)


def test_summarize_refuses_an_empty_list():
    with pytest.raises(ValueError, match="at least one episode"):
        summarize([])


# ----------------------------------------------------------------------------- POGEMA's definitions
def test_pogema_counts_an_agent_resting_on_its_goal_as_one_step_and_an_episode_as_at_least_one():
    recorder = EpisodeRecorder(np.array([T, F]))  # agent 0 starts on its goal and never leaves it
    play(recorder, [([F, F], [T, F]), ([F, F], [T, T])])
    m = recorder.finish()
    assert (m.sum_of_costs, m.makespan) == (0 + 2, 2)
    assert pogema_metrics(m) == {"CSR": 1.0, "ISR": 1.0, "SoC": 1 + 2, "makespan": 2, "ep_length": 2}
    solved_at_start = EpisodeRecorder(np.array([T, T])).finish()
    assert pogema_metrics(solved_at_start) == {"CSR": 1.0, "ISR": 1.0, "SoC": 2, "makespan": 1, "ep_length": 1}


def test_pogema_keeps_the_arrival_of_an_agent_that_leaves_its_goal_in_the_last_step():
    recorder = EpisodeRecorder(np.array([F, F]))
    play(recorder, [([F, F], [T, F]), ([F, F], [T, F]), ([F, F], [F, F])])  # agent 0 on goal from step 1, off at step 3 (the last)
    m = recorder.finish()
    assert (m.sum_of_costs, m.makespan) == (3 + 3, 3)
    assert (m.pogema_sum_of_costs, m.pogema_makespan) == (1 + 3, 3)
    play(recorder, [([F, F], [F, F])])  # one step more: now it left before the last step
    assert recorder.finish().pogema_sum_of_costs == 4 + 4


def test_pogema_and_our_definitions_agree_otherwise():
    recorder = EpisodeRecorder(np.array([F, F]))
    play(recorder, SCRIPT)
    m = recorder.finish()
    assert pogema_metrics(m) == {"CSR": 1.0, "ISR": 1.0, "SoC": m.sum_of_costs, "makespan": m.makespan, "ep_length": m.episode_length}
    assert summarize_pogema([m, EpisodeRecorder(np.array([T, T])).finish()]) == {
        "CSR": 1.0, "ISR": 1.0, "SoC": (9 + 2) / 2, "makespan": (5 + 1) / 2, "ep_length": (5 + 1) / 2}
