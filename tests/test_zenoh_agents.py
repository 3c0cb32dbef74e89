"""Zenoh agents: the wire format, agreement with Planner, and faults with real processes on 127.0.0.1."""

from __future__ import annotations

import json
import os
import signal
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

zenoh = pytest.importorskip("zenoh")

from scrimp_runtime import GridMap, Planner  # noqa: E402
from scrimp_runtime.errors import ScrimpError  # noqa: E402
from scrimp_runtime.fleet.agent import Agent, AgentConfig, ZenohOptions  # noqa: E402
from scrimp_runtime.fleet.manager import LocalFleet, agent_command, collisions, free_port, launch, router_command  # noqa: E402
from scrimp_runtime.fleet.protocol import (  # noqa: E402
    CONTROL_START,
    CONTROL_STOP,
    FLAG_ON_GOAL,
    HEADER,
    Codec,
    Commit,
    Control,
    GoalAssignment,
    Proposal,
    KIND_COMMIT,
    KIND_PROPOSAL,
    KIND_STATE,
    ProtocolError,
    Request,
    State,
    keys,
)
from scrimp_runtime.world.scenario import random_instance_on  # noqa: E402

CODEC = Codec("test", 10, 10, lstm_size=4, message_size=3, buffer_capacity=8)



class _Sample:
    """What a Zenoh subscriber callback receives: a key expression and a payload."""

    def __init__(self, key: str, payload: bytes) -> None:
        self.key_expr, self.payload = key, zenoh.ZBytes(payload)


# ---------------------------------------------------------------------------- wire format
def test_every_message_round_trips():
    state = State(3, 7, (1, 2), (9, 9), 2, np.array([0.5, -1.0, 2.0], np.float32))
    proposal = Proposal(3, 7, 4, -0.25, np.array([0.1, 0.2, 0.3, 0.2, 0.2]), np.arange(4, dtype=np.float32),
                        -np.arange(4, dtype=np.float32), np.ones(3, np.float32), np.array([[1, 2], [1, 3]]), priority=12.625)
    for message, encode in ((state, CODEC.state), (proposal, CODEC.proposal), (Commit(3, 7, (1, 3)), CODEC.commit),
                            (GoalAssignment(3, 2, (5, 5)), CODEC.goal), (Control(0, 0, CONTROL_START), CODEC.control),
                            (Request(3, 7, KIND_PROPOSAL, 5, lost=True), CODEC.request)):
        decoded = CODEC.decode(encode(message), key_agent=message.agent)
        for name, value in vars(message).items():
            assert np.array_equal(np.asarray(getattr(decoded, name)), np.asarray(value)), name


@pytest.mark.parametrize(
    "mutate, reason",
    [
        (lambda b: b[:10], "malformed"),  # shorter than the header
        (lambda b: b"XX" + b[2:], "malformed"),  # magic
        (lambda b: b[:2] + bytes([9]) + b[3:], "version"),
        (lambda b: Codec("other", 10, 10, 4, 3, 8).state(State(3, 7, (1, 2), (9, 9), 0, np.zeros(3, np.float32))), "foreign"),
        (lambda b: b + b"\0", "malformed"),  # wrong body size
        (lambda b: b[:HEADER.size] + struct.pack("<hhhhB", 10, 0, 1, 1, 0) + b[HEADER.size + 9 :], "malformed"),  # off the map
        (lambda b: b[: len(b) - 4] + struct.pack("<f", float("nan")), "malformed"),
        (lambda b: b[:3] + bytes([42]) + b[4:], "malformed"),  # unknown kind
        (lambda b: b * 5000, "oversized"),
    ],
)
def test_bad_messages_are_refused_with_a_reason(mutate, reason):
    good = CODEC.state(State(3, 7, (1, 2), (9, 9), 0, np.zeros(3, np.float32)))
    with pytest.raises(ProtocolError) as raised:
        CODEC.decode(mutate(good), key_agent=3)
    assert raised.value.reason == reason
    with pytest.raises(ProtocolError, match="on agent 4's key"):
        CODEC.decode(good, key_agent=4)


# ---------------------------------------------------------------------------- agreement with Planner
def run_threaded_fleet(grid_name: str, agents: int, seed: int, steps: int, tie_break: str = "value"):
    """Agents as threads, each with its own Zenoh session, through a router session; returns states."""
    port = free_port()
    router = zenoh.open(ZenohOptions(mode="router", connect=(), listen=(f"tcp/127.0.0.1:{port}",)).config())
    options = ZenohOptions(connect=(f"tcp/127.0.0.1:{port}",))
    grid = GridMap.builtin(grid_name)
    instance = random_instance_on(grid, agents, seed)
    fleet = f"eq{seed}"
    members = [Agent(AgentConfig(agent_id=k, start=tuple(int(v) for v in instance.starts[k]), fleet=fleet, map=grid_name,
                                 seed=seed, max_steps=steps, zenoh=options, tie_break=tie_break)) for k in range(agents)]
    reports = [None] * agents
    threads = [threading.Thread(target=lambda k=k: reports.__setitem__(k, members[k].run())) for k in range(agents)]
    for thread in threads:
        thread.start()
    manager = zenoh.open(options.config())
    states: dict[int, dict[int, tuple]] = {}
    codec, k_ = members[0].codec, keys(fleet)

    def on_state(sample):
        message = codec.decode(sample.payload.to_bytes())
        states.setdefault(message.step, {})[message.agent] = message.cell

    subscriber = manager.declare_subscriber(f"{k_['agent']}/*/state", on_state)
    try:
        deadline = time.monotonic() + 30
        while not all(len(m.members) == agents for m in members):  # everyone sees everyone before the start
            assert time.monotonic() < deadline, "agents did not see each other"
            time.sleep(0.05)
        for k in range(agents):
            manager.put(f"{k_['agent']}/{k}/goal", codec.goal(GoalAssignment(k, 1, tuple(int(v) for v in instance.goals[k]))))
        time.sleep(0.3)
        manager.put(k_["control"], codec.control(Control(0, 0, CONTROL_START)))
        for thread in threads:
            thread.join(120)
    finally:
        subscriber.undeclare()
        manager.close()
        router.close()
    return instance, states, reports


@pytest.mark.parametrize("grid_name, agents, seed, steps, tie_break", [
    ("empty-10", 10, 3, 30, "value"), ("warehouse", 12, 1, 25, "value"), ("empty-10", 14, 5, 30, "pibt"), ("warehouse", 16, 2, 25, "pibt"),
    ("warehouse", 16, 4, 25, "lacam"),
])
def test_a_fleet_takes_the_joint_moves_planner_takes(grid_name, agents, seed, steps, tie_break):
    instance, states, reports = run_threaded_fleet(grid_name, agents, seed, steps, tie_break)
    # (a fleet's shield has no guide costs, no agent knowing the team's planned traffic: it ranks by distance, "closer")
    order = "closer" if tie_break == "pibt" else None
    planner = Planner(GridMap.builtin(grid_name), seed=seed, tie_break=tie_break, candidate_order=order)
    cells = {k: tuple(int(v) for v in instance.starts[k]) for k in range(agents)}
    moved = 0
    for t in range(steps):
        assert {k: states.get(t, {}).get(k) for k in range(agents)} == cells, f"step {t}"
        decisions = planner.step({k: (cells[k], tuple(int(v) for v in instance.goals[k])) for k in range(agents)})
        moved += sum(decisions[k].next_cell != cells[k] for k in range(agents))
        cells = {k: decisions[k].next_cell for k in range(agents)}
    assert moved > agents  # the comparison covered real motion, conflicts included
    assert all(not r.held for r in reports), [(r.agent_id, dict(r.held)) for r in reports if r.held]  # all heard everything


# ---------------------------------------------------------------------------- faults with processes
FAST = ["--lease-ms", "1000", "--phase-timeout", "0.5", "--follow-timeout", "0.5", "--step-period", "0.05"]


def wait_for_step(local: LocalFleet, step: int, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while (max(local.manager.states) if local.manager.states else -1) < step:
        assert time.monotonic() < deadline, f"the fleet did not reach step {step}"
        time.sleep(0.05)


def last_cell(local: LocalFleet, agent: int) -> tuple[int, int]:
    with local.manager.lock:
        for step in sorted(local.manager.states, reverse=True):
            if agent in local.manager.states[step]:
                return local.manager.states[step][agent].cell
    raise AssertionError(f"agent {agent} never reported")


def spawn_and_assign(local: LocalFleet, instance, agents: int) -> None:
    """Start ``agents`` agent processes, wait for all of them, and give each its goal of ``instance``."""
    for agent in range(agents):
        local.spawn(agent)
    local.manager.wait_for(set(range(agents)), timeout=60)
    local.manager.assign({k: tuple(int(v) for v in instance.goals[k]) for k in range(agents)})
    time.sleep(0.3)  # the goals reach every agent before the start


def reports_of(local: LocalFleet) -> dict[int, dict]:
    out = {}
    for agent, process in local.processes.items():
        stdout, _ = process.communicate(timeout=20)
        lines = stdout.decode().strip().splitlines()
        if lines:
            out[agent] = json.loads(lines[-1])
    return out


def test_killed_frozen_and_restarted_agents_never_cause_a_collision():
    grid = GridMap.builtin("empty-20")
    instance = random_instance_on(grid, 6, seed=11)
    with LocalFleet("faults", "empty-20", grid, instance.starts, seed=11, agent_args=FAST) as local:
        for agent in range(6):
            local.spawn(agent)
        local.manager.wait_for(set(range(6)), timeout=60)
        goals = {k: tuple(int(v) for v in instance.goals[k]) for k in range(6)}
        local.manager.assign(goals)
        time.sleep(0.3)
        local.manager.start()
        wait_for_step(local, 5)

        local.processes[1].send_signal(signal.SIGSTOP)  # frozen: detected when its lease runs out
        frozen_at = max(local.manager.states)
        time.sleep(3.0)
        stepped_while_frozen = max(local.manager.states) - frozen_at
        local.processes[1].send_signal(signal.SIGCONT)
        resumed_at = max(local.manager.states)

        local.processes[2].kill()  # dead: its cell stays blocked
        local.processes[2].wait()
        wait_for_step(local, max(local.manager.states) + 3)
        dead_cell, killed_at = last_cell(local, 2), max(local.manager.states)
        wait_for_step(local, killed_at + 10)
        local.spawn(2, start=dead_cell)  # restarted where its robot stands: it rejoins
        rejoin_from = max(local.manager.states)
        local.manager.assign({k: tuple(int(v) for v in instance.goals[(k + 1) % 6]) for k in range(6)})  # new goals mid-run
        wait_for_step(local, rejoin_from + 40, timeout=60)  # a new process needs about a second to start (~20 steps here)
        local.manager.stop()
        trajectory = local.manager.trajectory(list(range(6)), instance.starts)
        reports = reports_of(local)

    assert collisions(trajectory) == {"vertex": 0, "swap": 0}
    assert stepped_while_frozen >= 2  # the others went on once the frozen agent's lease expired
    others = [k for k in range(6) if k != 2]
    between = trajectory[killed_at + 1 : rejoin_from]
    assert not any(tuple(c) == dead_cell for c in between[:, others].reshape(-1, 2).tolist())  # nobody drove into the dead robot
    with local.manager.lock:
        assert any(2 in local.manager.states.get(t, {}) for t in range(rejoin_from + 1, rejoin_from + 40))  # it rejoined
        assert any(1 in local.manager.states.get(t, {}) for t in range(resumed_at + 1, rejoin_from + 40))  # so did the frozen one
    assert set(reports) >= {0, 1, 3, 4, 5} and all(local.processes[k].returncode == 0 for k in (0, 1, 3, 4, 5))


def test_rogue_and_malformed_traffic_and_duplicate_ids_are_dropped_and_counted():
    grid = GridMap.builtin("empty-10")
    instance = random_instance_on(grid, 4, seed=5)
    with LocalFleet("rogue", "empty-10", grid, instance.starts, seed=5, agent_args=FAST, access_control=False) as local:
        for agent in range(4):
            local.spawn(agent)
        local.manager.wait_for(set(range(4)), timeout=60)
        first = local.processes[0]
        second = local.spawn(0)  # a second agent 0 is refused
        local.processes[0] = first
        local.manager.assign({k: tuple(int(v) for v in instance.goals[k]) for k in range(4)})
        time.sleep(0.3)
        local.manager.start()
        wait_for_step(local, 2)
        session, codec, base = local.session, local.manager.codec, keys("rogue")["agent"]
        foreign = Codec("elsewhere", 10, 10, codec.lstm_size, codec.message_size, codec.buffer_capacity)
        captured, replayed = {}, set()

        def capture(sample):  # agent 1's states: keep the first, and send each one again at once (a duplicate)
            payload = sample.payload.to_bytes()
            captured.setdefault("first", payload)
            if payload not in replayed:
                replayed.add(payload)
                session.put(f"{base}/1/state", payload)

        spy = session.declare_subscriber(f"{base}/1/state", capture)
        wait_for_step(local, 4)
        for _ in range(5):
            now = max(local.manager.states)
            state = State(1, now, (0, 0), (0, 0), 0, np.zeros(codec.message_size, np.float32))
            session.put(f"{base}/1/state", b"\x00garbage")  # malformed
            session.put(f"{base}/1/state", codec.state(state)[:2] + bytes([7]) + codec.state(state)[3:])  # version
            session.put(f"{base}/1/state", foreign.state(state))  # another fleet's
            session.put(f"{base}/2/state", codec.state(state))  # agent 1's message on agent 2's key
            session.put(f"{base}/1/state", b"\x00" * 70000)  # oversized
            session.put(f"{base}/1/proposal", codec.state(state))  # a state on the proposal key
            session.put(f"{base}/1/state", captured["first"])  # a delayed replay: stale by now
            session.put(f"{base}/one/state", b"hello")  # not an agent's key
            time.sleep(0.1)
        spy.undeclare()
        done = local.manager.wait_until_on_goal(set(range(4)), max_steps=200, timeout=60)
        local.manager.stop()
        trajectory = local.manager.trajectory(list(range(4)), instance.starts)
        second_out = second.communicate(timeout=20)
        reports = reports_of(local)
    assert second.returncode == 2 and b"already live" in second_out[1]
    assert done is not None  # the fleet still solved its instance
    assert collisions(trajectory) == {"vertex": 0, "swap": 0}
    drops = {}
    for report in reports.values():
        for reason, count in report["drops"].items():
            drops[reason] = drops.get(reason, 0) + count
    for reason in ("malformed", "version", "foreign", "oversized", "stale", "duplicate", "bad key"):
        assert drops.get(reason, 0) > 0, (reason, drops)


def test_a_non_member_and_a_silent_member_do_not_stop_the_fleet():
    """A State from an id with no liveliness token, 500 steps ahead, moves nobody; a member's jump alone
    does not either; a token held for an agent that never speaks costs a few phases, not every phase."""
    grid = GridMap.builtin("empty-10")
    instance = random_instance_on(grid, 4, seed=6)
    with LocalFleet("hostile", "empty-10", grid, instance.starts, seed=6, agent_args=FAST, access_control=False) as local:
        spawn_and_assign(local, instance, 4)
        session, codec, base = local.session, local.manager.codec, keys("hostile")["agent"]
        ghost = session.liveliness().declare_token(f"{keys('hostile')['alive']}/77/fakezid")  # a member that never speaks
        local.manager.start()
        wait_for_step(local, 2)
        now = max(local.manager.states)
        for sender in (99, 1):  # a non-member, then one member's key, both far ahead
            session.put(f"{base}/{sender}/state", codec.state(State(sender, now + 500, (0, 0), (9, 9), 0, np.zeros(codec.message_size, np.float32))))
        def step_of_agent_0():  # the manager also recorded the forged states: go by an honest agent
            with local.manager.lock:
                return max(t for t in local.manager.states if 0 in local.manager.states[t])

        deadline = time.monotonic() + 30
        while step_of_agent_0() < now + 6:  # the three silent phases are behind us
            assert time.monotonic() < deadline
            time.sleep(0.05)
        began, start_step = time.monotonic(), step_of_agent_0()
        while step_of_agent_0() < start_step + 10:
            assert time.monotonic() < deadline
            time.sleep(0.05)
        ten_steps = time.monotonic() - began
        done = local.manager.wait_until_on_goal(set(range(4)), max_steps=200, timeout=60)
        last_honest = step_of_agent_0()
        local.manager.stop()
        ghost.undeclare()
        trajectory = local.manager.trajectory(list(range(4)), instance.starts)
        reports = reports_of(local)
    assert done is not None and last_honest < now + 400  # solved, and nobody jumped 500 steps ahead
    assert collisions(trajectory) == {"vertex": 0, "swap": 0}
    assert ten_steps < 10 * 0.5  # not a phase deadline (0.5 s) per step for the silent member
    assert sum(r["drops"].get("non-member", 0) for r in reports.values()) >= 3


def test_a_forged_goal_and_a_forged_stop_do_not_fool_the_manager():
    """The manager judges by the goals it assigned, and notices at once a stop it did not send."""
    grid = GridMap.builtin("empty-10")
    instance = random_instance_on(grid, 3, seed=8)
    with LocalFleet("forged", "empty-10", grid, instance.starts, seed=8, agent_args=FAST, access_control=False) as local:
        spawn_and_assign(local, instance, 3)
        session, codec, base = local.session, local.manager.codec, keys("forged")["agent"]
        forged_goal = tuple(int(v) for v in instance.starts[1])  # agent 1 is told to stay where it is
        session.put(f"{base}/1/goal", codec.goal(GoalAssignment(1, 10**6, forged_goal, local.manager.epoch + 1)))  # after the manager's
        time.sleep(0.3)
        local.manager.start()
        assert local.manager.wait_until_on_goal(set(range(3)), max_steps=40, timeout=30) is None  # not "solved"
        with local.manager.lock:
            last = max(local.manager.latest.values())
            reported = local.manager.states[last].get(1)
        assert reported is not None and reported.goal == forged_goal and reported.flags & FLAG_ON_GOAL  # agent 1 believed it
        other = zenoh.open(local.options().config())
        try:
            other.put(keys("forged")["control"], codec.control(Control(0, 0, CONTROL_STOP)))
            started = time.monotonic()
            assert local.manager.wait_until_on_goal(set(range(3)), max_steps=10**6, timeout=30) is None
            assert time.monotonic() - started < 3 and local.manager.stopped_by_another  # noticed at once
        finally:
            other.close()


@pytest.mark.parametrize("tie_break", ["value", "pibt"])
def test_scrimp_fleet_launch_solves_an_instance_like_planner(tie_break):
    grid = GridMap.builtin("empty-10")
    instance = random_instance_on(grid, 6, seed=2)
    result = launch(grid, "empty-10", instance.starts, instance.goals, fleet=f"launchtest{tie_break}", seed=2, max_steps=100, timeout=120,
                    tie_break=tie_break)
    reference = Planner(grid, seed=2, tie_break=tie_break).solve(instance.starts, instance.goals, max_steps=100)
    assert result.solved and result.collisions == {"vertex": 0, "swap": 0}
    assert result.makespan == reference.metrics.episode_length
    assert all(r.get("on_goal") for r in result.agent_reports)
    for report in result.agent_reports:  # per-step CPU, the process's and the stepping thread's (bench_zenoh reports them)
        assert 0 < report["median_step_thread_cpu_ms"] <= report["median_step_cpu_ms"] + 1e-3


def test_inbox_wakes_the_gather_only_when_its_wait_ends():
    """The step loop's gather sleeps through messages that do not end its wait (context switches are the
    fleet's cost on few cores), and wakes at once on the last missing one, or on a later message of a
    missing agent (it lost the one we wait for), well before its 50 ms poll."""
    from scrimp_runtime.fleet.agent import Inbox

    inbox = Inbox()
    members = {1, 2, 3}

    def gather_in_thread(known_lost=frozenset()):
        out = {}

        def run():
            began = time.monotonic()
            out["result"] = inbox.gather(KIND_PROPOSAL, 5, members, time.monotonic() + 5.0, lambda a: True, known_lost)
            out["seconds"] = time.monotonic() - began

        thread = threading.Thread(target=run)
        thread.start()
        while inbox.awaited is None:
            time.sleep(0.001)
        return thread, out

    def proposal(agent, step):
        return Proposal(agent, step, 0, 0.0, np.full(5, 0.2, np.float32), np.zeros(4, np.float32), np.zeros(4, np.float32),
                        np.zeros(4, np.float32), np.zeros((0, 2), np.int64), 0.0)

    thread, out = gather_in_thread()
    inbox.put(KIND_PROPOSAL, proposal(1, 5))
    inbox.put(KIND_PROPOSAL, proposal(2, 5))
    assert inbox.awaited is not None and inbox.awaited[2] == {3}  # still waiting for agent 3
    inbox.put(KIND_PROPOSAL, proposal(3, 5))
    thread.join(2)
    heard, lost = out["result"]
    assert set(heard) == members and not lost and inbox.awaited is None

    inbox = Inbox()
    thread, out = gather_in_thread()
    time.sleep(0.2)  # several polls pass: nothing changes
    inbox.put(KIND_COMMIT, Commit(2, 5, (0, 0)))  # agent 2's commit of step 5 is in: its proposal was lost
    thread.join(2)
    heard, lost = out["result"]
    assert heard == {} and lost == {2}

    inbox = Inbox()  # an agent already asked for (known lost): its later messages do not end the wait again
    thread, out = gather_in_thread(known_lost=frozenset({2}))
    inbox.put(KIND_COMMIT, Commit(2, 5, (0, 0)))
    assert thread.is_alive()
    for agent in members:
        inbox.put(KIND_PROPOSAL, proposal(agent, 5))
    thread.join(2)
    assert set(out["result"][0]) == members and out["seconds"] < 2


def test_zenoh_settings_pass_through_and_a_config_file_is_read(tmp_path):
    config = tmp_path / "fleet.json5"
    config.write_text('{ mode: "peer", listen: { endpoints: ["tcp/127.0.0.1:0"] }, /* comments are JSON5 */ }')
    options = ZenohOptions(mode="peer", connect=(), config_file=str(config), lease_ms=1500)
    conf = options.config()
    assert json.loads(conf.get_json("listen/endpoints")) in (["tcp/127.0.0.1:0"], {"router": ["tcp/127.0.0.1:0"], "peer": ["tcp/127.0.0.1:0"], "client": ["tcp/127.0.0.1:0"]})
    assert json.loads(conf.get_json("transport/link/tx/lease")) == 1500
    with pytest.raises(Exception, match="mode"):
        ZenohOptions(mode="broker").config()


def test_agent_command_line_refuses_bad_input(capsys):
    from scrimp_runtime.fleet.cli import agent_main

    assert agent_main(["--id", "1", "--start", "2,4", "--map", "warehouse"]) == 2  # (2, 4) is a shelf
    assert "not a free cell" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        agent_main(["--id", "1", "--start", "two,four"])
    assert agent_main(["--id", "-3", "--start", "0,0"]) == 2
    assert "agent id" in capsys.readouterr().err


def test_scrimp_fleet_launch_refuses_an_empty_or_negative_team_at_once(capsys):
    from scrimp_runtime.fleet.cli import fleet_main

    for agents in ("0", "-2"):
        started = time.monotonic()
        assert fleet_main(["launch", "--agents", agents, "--timeout", "60"]) == 2
        assert time.monotonic() - started < 5  # no waiting for a fleet that will never come
        assert f"--agents must be at least 1, got {agents}" in capsys.readouterr().err


def test_the_collision_check_of_the_fault_tests_sees_collisions():
    clean = np.array([[[0, 0], [0, 2]], [[0, 1], [0, 3]], [[1, 1], [0, 2]]])  # a follow and moves apart
    assert collisions(clean) == {"vertex": 0, "swap": 0}
    vertex = np.array([[[0, 0], [0, 2]], [[0, 1], [0, 1]]])
    swap = np.array([[[0, 0], [0, 1]], [[0, 1], [0, 0]]])
    assert collisions(vertex) == {"vertex": 1, "swap": 0}
    assert collisions(swap) == {"vertex": 0, "swap": 1}


def test_lost_and_late_messages_are_asked_for_again_and_cost_few_steps():
    """5% of every agent's messages lost and 5% late (up to 0.4 s): the agents ask for what they miss and
    get it again within the phase, so the fleet solves in at most 1.5x the steps of Planner, with no
    collision; with asking switched off (``--ask-after 0``) the same faults make them wait and hold."""
    grid = GridMap.builtin("empty-10")
    instance = random_instance_on(grid, 6, seed=8)
    clean = Planner(grid, seed=8).solve(instance.starts, instance.goals, max_steps=100).metrics.episode_length
    faults = ["--phase-timeout", "0.3", "--follow-timeout", "0.3", "--drop-outgoing", "0.05", "--delay-outgoing", "0.05", "--delay-seconds", "0.4"]
    outcomes = {}
    for name, extra in (("asking", []), ("silent", ["--ask-after", "0"])):
        with LocalFleet(f"lossy{name}", "empty-10", grid, instance.starts, seed=8, agent_args=FAST + faults + extra) as local:
            spawn_and_assign(local, instance, 6)
            local.manager.start()
            done = local.manager.wait_until_on_goal(set(range(6)), max_steps=int(1.5 * clean), timeout=90)
            local.manager.stop()
            trajectory = local.manager.trajectory(list(range(6)), instance.starts)
            reports = reports_of(local)
        assert collisions(trajectory) == {"vertex": 0, "swap": 0}
        total = lambda field: sum(sum(r[field].values()) if isinstance(r[field], dict) else r[field] for r in reports.values())  # noqa: E731
        outcomes[name] = {"done": done, "injected": total("injected"), "held": total("held"), "asked": total("asked"), "resent": total("resent")}
    asking, silent = outcomes["asking"], outcomes["silent"]
    assert asking["injected"] > 0 and asking["asked"] > 0 and asking["resent"] > 0, outcomes
    assert asking["done"] is not None and asking["done"] <= 1.5 * clean, outcomes
    assert silent["asked"] == 0 and silent["held"] > asking["held"], outcomes  # the same faults, nobody asking: agents hold


def test_requests_are_answered_only_by_the_named_agent_and_only_with_what_it_sent():
    from scrimp_runtime.fleet.agent import Agent, AgentConfig

    agent = Agent(AgentConfig(agent_id=2, start=(0, 0), map="empty-10", fleet="test"))
    sent = []

    class Publisher:
        def put(self, payload):
            sent.append(payload)

    agent._publishers = {"state": Publisher(), "proposal": Publisher(), "commit": Publisher()}
    agent.members[5].add("zid5")
    codec = agent.codec

    class Sample:
        def __init__(self, key, payload):
            self.key_expr, self.payload = key, type("P", (), {"to_bytes": lambda _self: payload})()

    request_key = f"{keys('test')['request']}/2/5"
    agent._on_request(Sample(request_key, codec.request(Request(5, 3, KIND_STATE, 2, lost=True))))
    assert sent == []  # nothing of step 3 sent yet: nothing to send again
    agent._send(KIND_STATE, 3, b"state of step 3")
    agent._on_request(Sample(request_key, codec.request(Request(5, 3, KIND_STATE, 2, lost=True))))
    assert sent == [b"state of step 3", b"state of step 3"]
    agent._on_request(Sample(request_key, codec.request(Request(5, 3, KIND_STATE, 2, lost=True))))
    assert len(sent) == 2  # asked again at once: the resend is on its way
    agent._on_request(Sample(f"{keys('test')['request']}/2/6", codec.request(Request(6, 3, KIND_STATE, 2, lost=True))))
    agent._on_request(Sample(request_key, codec.request(Request(5, 3, KIND_STATE, 4, lost=True))))  # for somebody else
    agent._on_request(Sample(f"{keys('test')['request']}/2/7", codec.request(Request(5, 3, KIND_STATE, 2, lost=True))))  # 5's request on 7's key
    agent._on_request(Sample(f"{keys('test')['request']}/2/x", b"junk"))
    assert len(sent) == 2
    assert agent.inbox.drops["non-member"] == 1 and agent.inbox.drops["malformed"] == 1
    assert agent.inbox.drops["foreign"] == 1 and agent.inbox.drops["bad key"] == 1


@pytest.mark.parametrize("priority", [float("nan"), float("inf"), -float("inf")])
def test_a_proposal_with_a_bad_priority_is_refused(priority):
    proposal = Proposal(3, 7, 4, -0.25, np.array([0.1, 0.2, 0.3, 0.2, 0.2]), np.zeros(4, np.float32), np.zeros(4, np.float32),
                        np.zeros(3, np.float32), np.array([[1, 2]]), priority=priority)
    with pytest.raises(ProtocolError, match="priority out of range") as raised:
        CODEC.decode(CODEC.proposal(proposal), key_agent=3)
    assert raised.value.reason == "malformed"


def _patched(payload: bytes, offset: int, fmt: str, *values) -> bytes:
    return payload[:offset] + struct.pack(fmt, *values) + payload[offset + struct.calcsize(fmt):]


# offsets in a proposal of CODEC (H = 4, M = 3): action 16, settling 17, value 18, priority 26, policy 34 (the
# end of a proposal of any mode but value: 74), h 74, c 90, fused 106, count 118, buffer 120
@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda b: _patched(b, 16, "<B", 5), "action, value or priority out of range"),
        (lambda b: _patched(b, 17, "<B", 5), "unknown settling mode 5"),
        (lambda b: _patched(b, 18, "<d", float("nan")), "action, value or priority out of range"),
        (lambda b: _patched(b, 34 + 8, "<d", float("inf")), "non-finite policy"),
        (lambda b: _patched(b, 34, "<dd", -0.1, 0.4), "policy is not a distribution"),
        (lambda b: _patched(b, 34, "<d", 0.5), "policy is not a distribution"),
        (lambda b: _patched(b, 74, "<f", float("nan")), "non-finite numbers"),  # h
        (lambda b: _patched(b, 90 + 12, "<f", float("inf")), "non-finite numbers"),  # c
        (lambda b: _patched(b, 106 + 8, "<f", float("nan")), "non-finite numbers"),  # fused
        (lambda b: _patched(b, 118, "<H", 0), "buffer of 0 cells"),
        (lambda b: _patched(b, 118, "<H", 9), "buffer of 9 cells"),
        (lambda b: _patched(b, 120 + 4, "<hh", 10, 0), "buffer cell off the map"),
        (lambda b: _patched(b, 120, "<hh", 0, -1), "buffer cell off the map"),
        (lambda b: b[:-4], "body of"),
        (lambda b: b[:74], "proposal too short"),  # the state cut off
        (lambda b: _patched(b, 17, "<B", 0), "body of 112 bytes, expected 58"),  # says pibt, carries the state
    ],
)
def test_every_field_of_a_proposal_is_checked(mutate, message):
    proposal = Proposal(3, 7, 4, -0.25, np.array([0.1, 0.2, 0.3, 0.2, 0.2]), np.arange(4, dtype=np.float32), np.ones(4, np.float32),
                        np.full(3, 2, np.float32), np.array([[1, 2], [3, 4]]), priority=0.5)
    good = CODEC.proposal(proposal)
    decoded = CODEC.decode(good, key_agent=3)
    assert decoded.h.tolist() == [0, 1, 2, 3] and decoded.c.tolist() == [1] * 4 and decoded.fused.tolist() == [2] * 3
    with pytest.raises(ProtocolError, match=message) as raised:
        CODEC.decode(mutate(good), key_agent=3)
    assert raised.value.reason == "malformed"


def _valid_messages() -> list[bytes]:
    """One valid payload of every kind, the proposal in both layouts."""
    policy = np.array([0.1, 0.2, 0.3, 0.2, 0.2])
    return [
        CODEC.state(State(3, 7, (1, 2), (9, 9), 2, np.array([0.5, -1.0, 2.0], np.float32))),
        CODEC.proposal(Proposal(3, 7, 4, -0.25, policy, np.arange(4.0), np.ones(4), np.ones(3), np.array([[1, 2], [1, 3]]), 0.5)),
        CODEC.proposal(Proposal(3, 7, 4, -0.25, policy, None, None, None, None, 0.5, "pibt")),
        CODEC.commit(Commit(3, 7, (1, 3))), CODEC.goal(GoalAssignment(3, 2, (5, 5))),
        CODEC.control(Control(0, 0, CONTROL_START)), CODEC.request(Request(3, 7, KIND_PROPOSAL, 5, lost=True)),
    ]


@settings(max_examples=400, deadline=None)
@given(which=st.integers(0, 6), edits=st.lists(st.tuples(st.integers(0, 2000), st.integers(0, 255)), max_size=6),
       cut=st.integers(0, 2000), tail=st.binary(max_size=40), kind=st.integers(0, 8))
def test_decode_answers_any_bytes_with_a_message_or_a_protocol_error(which, edits, cut, tail, kind):
    """Hostile payloads: a valid message of each kind with bytes changed, its kind byte changed, cut short
    or lengthened. Decoding gives a message or a ProtocolError with a counted reason, never another error."""
    payload = bytearray(_valid_messages()[which])
    for offset, value in edits:
        if offset >= 16:  # past the header, which is checked before anything else
            payload[offset % len(payload)] = value
    if kind:
        payload[3] = kind
    payload = bytes(payload[: max(cut, 16)]) + tail
    try:
        message = CODEC.decode(payload, key_agent=3)
    except ProtocolError as error:
        assert error.reason in {"malformed", "oversized", "version", "foreign", "settling"}
        return
    assert type(message).__name__ in {"State", "Proposal", "Commit", "GoalAssignment", "Control", "Request"}


@pytest.mark.parametrize("settling", ["pibt", "random", "stop"])
def test_a_proposal_settling_by_anything_but_value_carries_no_state(settling):
    proposal = Proposal(3, 7, 4, -0.25, np.array([0.1, 0.2, 0.3, 0.2, 0.2]), np.arange(4, dtype=np.float32), np.ones(4, np.float32),
                        np.full(3, 2, np.float32), np.array([[1, 2], [3, 4]]), priority=0.5, settling=settling)
    payload = CODEC.proposal(proposal)
    assert len(payload) == 74  # header, action, settling, value, priority, policy: no h, c, fused or buffer
    decoded = CODEC.decode(payload, key_agent=3)
    assert (decoded.action, decoded.value, decoded.priority, decoded.settling) == (4, -0.25, 0.5, settling)
    assert decoded.policy.tolist() == [0.1, 0.2, 0.3, 0.2, 0.2] and decoded.policy.dtype == np.float64
    assert decoded.h is None and decoded.c is None and decoded.fused is None and decoded.buffer is None
    with pytest.raises(ProtocolError, match="body of 62 bytes, expected 58"):
        CODEC.decode(payload + bytes(4), key_agent=3)


def test_an_agent_refuses_the_proposals_of_another_settling_mode():
    value = CODEC.proposal(Proposal(3, 7, 4, -0.25, np.full(5, 0.2), np.zeros(4), np.zeros(4), np.zeros(3), np.array([[1, 2]])))
    shield = CODEC.proposal(Proposal(3, 7, 4, -0.25, np.full(5, 0.2), None, None, None, None, settling="pibt"))
    own = Codec("test", 10, 10, lstm_size=4, message_size=3, buffer_capacity=8, settling="pibt")
    assert own.decode(shield, key_agent=3).settling == "pibt"
    with pytest.raises(ProtocolError, match="agent 3 settles by value, this agent by pibt") as raised:
        own.decode(value, key_agent=3)
    assert raised.value.reason == "settling"
    with pytest.raises(ProtocolError, match="settles by pibt, this agent by value"):
        Codec("test", 10, 10, 4, 3, 8, settling="value").decode(shield, key_agent=3)
    with pytest.raises(ScrimpError, match="settling must be one of pibt, value, random, stop, lacam, got 'shield'"):
        Codec("test", 10, 10, 4, 3, 8, settling="shield")
    with pytest.raises(ScrimpError, match="a proposal's settling must be one of"):
        CODEC.proposal(Proposal(3, 7, 4, -0.25, np.full(5, 0.2), None, None, None, None, settling="shield"))
    with pytest.raises(ScrimpError, match="a proposal settling by value carries h, c, fused and buffer"):
        CODEC.proposal(Proposal(3, 7, 4, -0.25, np.full(5, 0.2), None, None, None, None))  # settling defaults to value


def test_the_settling_codes_are_the_planners_modes():
    from scrimp_runtime.fleet.protocol import SETTLING_MODES
    from scrimp_runtime.planning.planner import SETTLE_MODES

    from scrimp_runtime.fleet.agent import fleet_settling

    assert set(SETTLING_MODES) == {fleet_settling(mode) for mode in SETTLE_MODES}  # "auto" goes on the wire as "lacam"
    assert fleet_settling("auto") == "lacam" and all(fleet_settling(m) == m for m in SETTLING_MODES)


# ---------------------------------------------------------------------------- a fleet run by hand
def fleet_command(*argv: str) -> list[str]:
    """``scrimp-fleet ARGV`` as a user would type it, in a process of its own."""
    return [sys.executable, "-m", "scrimp_runtime.fleet.cli", "fleet", *argv]


def start_router(endpoint: str, config_file=None):
    router = subprocess.Popen(router_command(endpoint, config_file), stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    assert b"listening" in router.stdout.readline(), router.stderr.read().decode()
    return router


def start_agent(fleet: str, agent: int, start, endpoint: str, map_spec: str, seed: int, extra=()):
    command = agent_command(fleet, agent, start, endpoint, map_spec=map_spec, seed=seed, model=None, extra=["--start-timeout", "60", *extra])
    return subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=dict(os.environ, OMP_NUM_THREADS="1"))


def stop_all(*processes) -> None:
    for process in processes:
        if process.poll() is None:
            process.kill()
        process.wait(10)


def test_scrimp_fleet_manage_drives_a_secured_fleet_started_by_hand(tmp_path):
    """Router, three agents and the manager in processes of their own (a user's four terminals), with the
    files of ``scrimp-fleet credentials``: each agent says on stderr, once, that it waits for a goal and
    the start on their keys; the manager sends them, the fleet solves as Planner does, the manager
    reports it in JSON and exits 0, and the agents, told to stop, exit 0 on their goals."""
    from scrimp_runtime.fleet.cli import fleet_main

    fleet, grid = "byhand", GridMap.builtin("empty-10")
    instance = random_instance_on(grid, 3, seed=4)
    assert fleet_main(["credentials", "--fleet", fleet, "--agents", "3", "--out", str(tmp_path / "creds")]) == 0
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = start_router(endpoint, tmp_path / "creds" / "router.json5")
    agents = [start_agent(fleet, k, instance.starts[k], endpoint, "empty-10", 4, ["--zenoh-config", str(tmp_path / "creds" / f"agent-{k}.json5")])
              for k in range(3)]
    try:
        for k, agent in enumerate(agents):  # each one waits, and says so, before the manager exists
            assert agent.stderr.readline().decode().strip() == (
                f"agent {k}: waiting for a goal on scrimp/{fleet}/agent/{k}/goal and the start signal on scrimp/{fleet}/control")
        goals = ";".join(f"{k}:{r},{c}" for k, (r, c) in enumerate(instance.goals.tolist()))
        manage = subprocess.run(fleet_command("manage", "--fleet", fleet, "--map", "empty-10", "--goals", goals, "--connect", endpoint,
                                              "--zenoh-config", str(tmp_path / "creds" / "manager.json5"), "--max-steps", "100",
                                              "--join-timeout", "30", "--timeout", "60", "--json"), capture_output=True, timeout=120)
        outputs = [agent.communicate(timeout=20) for agent in agents]
    finally:
        stop_all(*agents, router)
    assert manage.returncode == 0, manage.stderr.decode()
    result = json.loads(manage.stdout)
    reference = Planner(grid, seed=4).solve(instance.starts, instance.goals, max_steps=100).metrics
    assert result["goals"] == {str(k): list(g) for k, g in enumerate(instance.goals.tolist())} and result["fleet"] == fleet
    assert result["solved"] and result["ended"] == "on goal" and result["on_goal"] == result["agents"] == 3
    assert result["makespan"] == reference.episode_length and result["collisions"] == {"vertex": 0, "swap": 0}
    assert f"agents 0, 1, 2 alive; goals sent on scrimp/{fleet}/agent/<id>/goal" in manage.stderr.decode()
    for k, (out, err) in enumerate(outputs):
        assert agents[k].returncode == 0 and json.loads(out.decode().splitlines()[-1])["on_goal"], err.decode()
        waiting = [line for line in err.decode().splitlines() if "waiting" in line]
        assert waiting == [f"agent {k}: waiting for the start signal on scrimp/{fleet}/control (goal {tuple(instance.goals[k].tolist())})"]


def test_scrimp_fleet_manage_draws_goals_tells_the_starts_and_stops_at_the_step_limit():
    """``--ids`` with random goals: the manager, started first, says where the agents of its seed's
    instance start and waits for them; at the step limit it stops the fleet, reports and exits 1."""
    grid, fleet = GridMap.builtin("empty-10"), "drawn"
    instance = random_instance_on(grid, 2, seed=1)  # the agents need more than 3 steps: 13 and 7 cells to go
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = start_router(endpoint)
    manage = subprocess.Popen(fleet_command("manage", "--fleet", fleet, "--map", "empty-10", "--ids", "5,3", "--seed", "1", "--connect", endpoint,
                                            "--max-steps", "3", "--join-timeout", "60", "--json"), stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    agents = []
    try:
        told = manage.stderr.readline().decode()
        assert told.startswith("scrimp-fleet: random goals of seed 1; that instance's starts (scrimp-agent --start): "), told
        starts = dict(item.split(" at ") for item in told.split(": ", 2)[2].strip().split("; "))
        assert starts == {f"agent {a}": f"{r},{c}" for a, (r, c) in zip((3, 5), instance.starts.tolist())}
        agents = [start_agent(fleet, a, tuple(int(v) for v in starts[f"agent {a}"].split(",")), endpoint, "empty-10", 1) for a in (3, 5)]
        out, err = manage.communicate(timeout=60)
        outputs = [agent.communicate(timeout=20) for agent in agents]
    finally:
        stop_all(manage, *agents, router)
    assert manage.returncode == 1, err.decode()
    result = json.loads(out)
    assert result["goals"] == {"3": instance.goals[0].tolist(), "5": instance.goals[1].tolist()}
    assert not result["solved"] and result["ended"] == "step limit" and result["steps"] >= 3 and result["on_goal"] < 2
    assert all(agent.returncode == 0 for agent in agents), [e.decode() for _, e in outputs]  # told to stop


def test_scrimp_fleet_manage_fails_clearly_without_agents_or_router_and_an_agent_says_what_it_missed():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = start_router(endpoint)
    try:
        lonely = start_agent("quiet", 7, (1, 1), endpoint, "empty-10", 0, ["--start-timeout", "1.5"])
        began = time.monotonic()
        manage = subprocess.run(fleet_command("manage", "--fleet", "absent", "--map", "empty-10", "--agents", "2", "--connect", endpoint,
                                              "--join-timeout", "1", "--json"), capture_output=True, timeout=60)
        waited = time.monotonic() - began
        _, lonely_err = lonely.communicate(timeout=30)
    finally:
        stop_all(router)
    assert manage.returncode == 2 and manage.stdout == b"" and waited < 10
    assert "scrimp-fleet: error: agents [0, 1] did not join fleet 'absent' within 1 s (alive: none" in manage.stderr.decode()
    lines = lonely_err.decode().strip().splitlines()  # one line while it waited 1.5 s, then why it gave up
    assert lonely.returncode == 2 and len(lines) == 2, lines
    assert lines[0] == "agent 7: waiting for a goal on scrimp/quiet/agent/7/goal and the start signal on scrimp/quiet/control"
    assert lines[1].startswith("scrimp-agent: error: agent 7: no goal and start within 1.5 s (still waiting for a goal on")
    nobody = subprocess.run(fleet_command("manage", "--agents", "1", "--connect", f"tcp/127.0.0.1:{free_port()}"), capture_output=True, timeout=60)
    assert nobody.returncode == 2 and "cannot open a Zenoh session (client, connect" in nobody.stderr.decode()
    assert "is scrimp-router listening there?" in nobody.stderr.decode()


@pytest.mark.parametrize("argv, message", [
    (["--goals", "3:2,4"], "agent 3: goal (2, 4) is not a free cell of warehouse"),  # a shelf
    (["--goals", "3:1,1;4:1,1"], "agents 3 and 4 have the same goal (1, 1)"),
    (["--goals", "3:1,1", "--map", "empty-10", "--fleet", "a/b"], "fleet name"),
    (["--agents", "0"], "--agents must be at least 1, got 0"),
    (["--agents", "2", "--join-timeout", "0"], "--join-timeout must be > 0 s"),
    (["--agents", "2", "--max-steps", "0"], "--max-steps must be at least 1"),
    (["--ids", "3,-1"], "agent id must be an integer"),
])
def test_scrimp_fleet_manage_refuses_bad_input_before_connecting(argv, message, capsys):
    from scrimp_runtime.fleet.cli import fleet_main

    assert fleet_main(["manage", *argv, "--connect", "tcp/127.0.0.1:1"]) == 2
    assert message in capsys.readouterr().err


@pytest.mark.parametrize("argv", [["--goals", "3:1,1;x"], ["--goals", "3:1,1;3:2,2"], ["--ids", "3,3"], [], ["--agents", "2", "--goals", "0:1,1"]])
def test_scrimp_fleet_manage_refuses_malformed_arguments(argv, capsys):
    from scrimp_runtime.fleet.cli import fleet_main

    with pytest.raises(SystemExit):
        fleet_main(["manage", *argv])
    assert "scrimp-fleet manage: error:" in capsys.readouterr().err


@pytest.mark.parametrize("chunk, parsed", [
    ("0", 0), ("1073741823", 1073741823),  # every id validate_agent_id accepts (below GHOST_BASE) parses
    ("1073741824", None), ("99999999999", None), ("07", None), ("\u00b2", None), ("\u0663", None), ("-1", None), ("", None),
])
def test_agent_keys_parse_every_valid_id_and_only_those(chunk, parsed):
    from scrimp_runtime.fleet.protocol import agent_of_key

    assert agent_of_key(f"scrimp/f/agent/{chunk}/state", "scrimp/f/agent") == (None if parsed is None else (parsed, "state"))


def test_a_hostile_key_with_unicode_digits_is_dropped_not_raised():
    agent = Agent(AgentConfig(agent_id=3, start=(1, 4), fleet="test", goal=(10, 2)))
    agent._on_sample(_Sample("scrimp/test/agent/\u00b2/state", b"x"))
    assert agent.inbox.drops["bad key"] == 1


def test_a_member_settling_differently_is_dropped_and_named_once(capsys):
    agent = Agent(AgentConfig(agent_id=3, start=(1, 4), fleet="test", goal=(10, 2)))  # the lookahead, the default
    agent.members[5].add("zid5")
    info = agent.planner.model.info
    H, M = info.lstm_size, info.message_size
    def by_value(sender):
        return agent.codec.proposal(Proposal(sender, 0, 1, 0.0, np.full(5, 0.2), np.zeros(H), np.zeros(H), np.zeros(M), np.array([[2, 2]])))

    for _ in range(3):
        agent._on_sample(_Sample("scrimp/test/agent/5/proposal", by_value(5)))
    agent._on_sample(_Sample("scrimp/test/agent/6/proposal", by_value(6)))  # not a member
    assert agent.inbox.drops["settling"] == 4 and not agent.inbox.messages
    err = capsys.readouterr().err
    assert err.count("agent 3: settling: agent 5 settles by value, this agent by lacam") == 1  # once, and for members only
    assert "every agent of a fleet must use the same --tie-break" in err and "agent 6" not in err
    alike = agent.codec.proposal(Proposal(5, 0, 1, 0.0, np.full(5, 0.2), None, None, None, None, settling="lacam"))
    agent.steps_done = 0
    agent._on_sample(_Sample("scrimp/test/agent/5/proposal", alike))
    assert agent.inbox.messages[(KIND_PROPOSAL, 0)][5].settling == "lacam"


def test_a_goal_on_an_obstacle_or_out_of_reach_is_refused_and_the_agent_keeps_its_own(tmp_path, capsys):
    walled = tmp_path / "walled.map"  # two rooms that no door joins
    walled.write_text("type octile\nheight 3\nwidth 5\nmap\n..@..\n..@..\n..@..\n")
    agent = Agent(AgentConfig(agent_id=3, start=(0, 0), fleet="test", map=str(walled)))
    codec, key = agent.codec, "scrimp/test/agent/3/goal"
    agent._on_sample(_Sample(key, codec.goal(GoalAssignment(3, 1, (1, 2)))))  # the wall
    agent._on_sample(_Sample(key, codec.goal(GoalAssignment(3, 2, (1, 4)))))  # the other room
    assert agent.inbox.goal is None and agent.inbox.drops["bad goal"] == 2
    err = capsys.readouterr().err
    assert "goal (1, 2) refused: it is on an obstacle" in err and "goal (1, 4) refused: it cannot be reached from (0, 0)" in err
    agent._on_sample(_Sample(key, codec.goal(GoalAssignment(3, 3, (2, 1)))))  # a good one is taken
    assert agent.inbox.goal.goal == (2, 1)


def test_bench_zenoh_runs_a_fleet_of_each_settling_mode_and_the_shield_sends_less():
    """benchmarks/bench_zenoh.py end to end on 4 agents: the fleet solves with no collision, the JSON names
    the mode, and a fleet under the shield receives under half the bytes of one settling by value (its
    proposals carry no recurrent state)."""
    from scrimp_runtime.fleet.scheduling import shared_cores_policy

    script = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_zenoh.py"
    received = {}
    for mode in ("pibt", "value"):
        done = subprocess.run([sys.executable, str(script), "--json", "--agents", "4", "--steps", "200", "--loss", "0", "--delay", "0",
                               "--tie-break", mode], capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, done.stderr[-2000:]
        out = json.loads(done.stdout)
        clean = out["clean"]
        assert out["tie_break"] == mode and out["sched"] == shared_cores_policy() and clean["solved"] and clean["collisions"] == {"vertex": 0, "swap": 0}
        assert "lossy" not in out and out["reference_planner_step_ms"]["median"] > 0
        received[mode] = clean["bytes_per_agent_per_step"]["received"]
    assert received["pibt"] < received["value"] / 2, received


@pytest.mark.skipif(not hasattr(os, "SCHED_BATCH"), reason="SCHED_BATCH is Linux's")
def test_a_local_fleet_runs_its_agents_under_sched_batch_in_every_thread_or_as_asked_and_zenoh_in_one_thread():
    """Agents that share the machine's cores run under SCHED_BATCH (``LocalFleet``'s default): the agent
    process sets it before it opens its Zenoh session, so Zenoh's and onnxruntime's threads have it too.
    The agents run Zenoh's runtime in one thread."""
    grid = GridMap.builtin("empty-10")
    instance = random_instance_on(grid, 2, seed=3)
    for sched, policy in (("batch", os.SCHED_BATCH), ("normal", os.SCHED_OTHER)):
        with LocalFleet(f"sched{sched}", "empty-10", grid, instance.starts, seed=3, agent_args=FAST, sched=sched) as local:
            for agent in range(2):
                local.spawn(agent)
            local.manager.wait_for({0, 1}, timeout=60)
            for process in local.processes.values():
                threads = [int(tid) for tid in os.listdir(f"/proc/{process.pid}/task")]
                names = {open(f"/proc/{process.pid}/task/{tid}/comm").read().strip() for tid in threads}
                assert "app-0" in names and not names & {"rx-0", "rx-1", "tx-0", "net-0", "acc-0"}, names  # one Zenoh runtime thread
                assert len(threads) > 2  # the stepping thread, Zenoh's runtime, its callbacks, ...
                assert {os.sched_getscheduler(tid) for tid in threads} == {policy}, sched
    with pytest.raises(ScrimpError, match="sched must be one of normal, batch"):
        LocalFleet("schedbad", "empty-10", grid, instance.starts, sched="fifo")


def test_one_runtime_thread_is_asked_for_unless_the_environment_says_otherwise():
    from scrimp_runtime.fleet.scheduling import ONE_RUNTIME_THREAD, one_runtime_thread

    environ = {}
    one_runtime_thread(environ)
    assert environ == {"ZENOH_RUNTIME": ONE_RUNTIME_THREAD}
    environ = {"ZENOH_RUNTIME": "()"}
    one_runtime_thread(environ)
    assert environ == {"ZENOH_RUNTIME": "()"}


def test_agents_sharing_cores_default_to_batch_only_where_linux_has_it(monkeypatch):
    from scrimp_runtime.fleet import scheduling

    assert scheduling.shared_cores_policy() == ("batch" if hasattr(os, "SCHED_BATCH") else "normal")
    monkeypatch.delattr(scheduling.os, "SCHED_BATCH", raising=False)
    assert scheduling.shared_cores_policy() == "normal"
    with pytest.raises(ScrimpError, match="needs Linux"):
        scheduling.set_scheduling("batch")


def test_set_scheduling_refuses_an_unknown_policy_and_normal_changes_nothing():
    from scrimp_runtime.fleet.scheduling import set_scheduling

    before = os.sched_getscheduler(0) if hasattr(os, "sched_getscheduler") else None
    set_scheduling("normal")
    assert (os.sched_getscheduler(0) if before is not None else None) == before
    with pytest.raises(ScrimpError, match="--sched must be one of normal, batch, got 'idle'"):
        set_scheduling("idle")
