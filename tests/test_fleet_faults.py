"""The fleet under network and member faults, with real processes on 127.0.0.1: a router killed and
restarted or killed for good, a launch whose router dies, a restarted manager, an equivocating member, a
far-future State, an agent restarted past step 1000, members set up differently. Safety is judged from the
agents' own records (every step they took, heard or not), never from what the manager heard alone."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

zenoh = pytest.importorskip("zenoh")

from scrimp_runtime import GridMap  # noqa: E402
from scrimp_runtime.fleet.agent import Agent, AgentConfig  # noqa: E402
from scrimp_runtime.fleet.manager import FleetManager, LocalFleet, collisions, router_command  # noqa: E402
from scrimp_runtime.fleet.protocol import Commit, Proposal, State, keys  # noqa: E402
from scrimp_runtime.fleet.records import judge, read_records  # noqa: E402
from scrimp_runtime.planning.model import bundled_model_path  # noqa: E402
from scrimp_runtime.world.scenario import random_instance_on  # noqa: E402

from .test_zenoh_agents import FAST, reports_of, spawn_and_assign, wait_for_step  # noqa: E402


def restart_router(local: LocalFleet) -> None:
    """A new router on the fleet's endpoint, with its rules (as an operator's restart of the service)."""
    local.router = subprocess.Popen(router_command(local.endpoint, local.files and local.files.router), stdout=subprocess.DEVNULL,
                                    stderr=subprocess.PIPE)


def kill_router(local: LocalFleet) -> None:
    local.router.send_signal(signal.SIGKILL)
    local.router.wait()


def outputs_of(local: LocalFleet, timeout: float) -> dict[int, tuple[int, dict | None, str]]:
    """Each agent's (exit status, JSON report or None, stderr), waiting at most ``timeout`` s in all."""
    out = {}
    for agent, (status, stdout, stderr) in local.collect(timeout).items():
        lines = stdout.decode().strip().splitlines()
        out[agent] = (status, json.loads(lines[-1]) if lines else None, stderr.decode())
    return out


def test_router_killed_and_restarted_mid_run_the_fleet_holds_then_solves_with_no_shared_cell():
    """Before this protocol the agents drove blind while the router was down (each alone, avoiding only the
    cells the others had held) and stepped into each other's cells; now each holds its cell without a
    quorum and the fleet goes on when the router is back."""
    grid = GridMap.builtin("empty-10")
    instance = random_instance_on(grid, 5, seed=21)
    with LocalFleet("routerloss", "empty-10", grid, instance.starts, seed=21, agent_args=FAST + ["--isolation-timeout", "30"]) as local:
        spawn_and_assign(local, instance, 5)
        local.manager.start()
        wait_for_step(local, 3)
        kill_router(local)
        time.sleep(2.5)  # down for longer than the lease and the phase deadline
        restart_router(local)
        done = local.manager.wait_until_on_goal(set(range(5)), max_steps=300, timeout=90)
        local.manager.stop()
        outputs = outputs_of(local, 20)
        verdict = local.judge_records()
    assert verdict["overlaps"] == 0, verdict["where"]
    assert verdict["agents"] == 5 and verdict["moves"] > 5
    assert done is not None, "the fleet did not solve its instance after the router came back"
    assert all(status == 0 for status, _, _ in outputs.values()), {a: (s, e[-500:]) for a, (s, _, e) in outputs.items()}
    assert sum(report["held"].get("no quorum", 0) for _, report, _ in outputs.values()) >= 1
    assert any("no quorum at step" in err and "quorum again at step" in err for _, _, err in outputs.values())


def test_router_killed_for_good_every_agent_stops_in_time_and_fails_holding_its_cell():
    """Before, the agents ran forever at full CPU with no step limit, moving alone."""
    grid = GridMap.builtin("empty-10")
    instance = random_instance_on(grid, 4, seed=22)
    with LocalFleet("routergone", "empty-10", grid, instance.starts, seed=22, agent_args=FAST + ["--isolation-timeout", "3"]) as local:
        spawn_and_assign(local, instance, 4)
        local.manager.start()
        wait_for_step(local, 3)
        killed = time.monotonic()
        kill_router(local)
        outputs = outputs_of(local, 15)
        stopped_within = time.monotonic() - killed
        verdict = local.judge_records()
        lines = [json.loads(line) for agent in range(4) for line in Path(local.record_of(agent)).read_text().splitlines()]
    assert all(status == 3 for status, _, _ in outputs.values()), {a: (s, e[-500:]) for a, (s, _, e) in outputs.items()}
    assert stopped_within < 3 + 6  # the isolation timeout, the phase and follow deadlines before it, and the exit
    assert all("no quorum for 3 s" in err for _, _, err in outputs.values())
    assert all(report["failure"].startswith("no quorum for 3 s") for _, report, _ in outputs.values())
    assert verdict["overlaps"] == 0, verdict["where"]
    ends = [line for line in lines if "end" in line]
    assert len(ends) == 4 and all(line["reason"] == "halted" for line in ends)
    last_move = max((line["time"] for line in lines if "to" in line), default=0.0)
    assert last_move < min(line["time"] for line in ends) - 2.5  # nobody moved in the seconds before it gave up


def test_launch_timeout_is_a_hard_bound_even_when_its_router_dies(tmp_path):
    """Before, ``scrimp-fleet launch --timeout 40`` returned after 297 s with its router killed: it waited 15 s
    on each agent it could not stop."""
    timeout = 12.0
    command = [sys.executable, "-m", "scrimp_runtime.fleet.cli", "fleet", "launch", "--agents", "6", "--map", "empty-10", "--seed", "3",
               "--timeout", str(timeout), "--max-steps", "100000", "--step-period", "0.3", "--json"]
    began = time.monotonic()
    launch = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        children: list[str] = []
        while len(children) < 7 and time.monotonic() - began < timeout:  # the router and the six agents
            children = Path(f"/proc/{launch.pid}/task/{launch.pid}/children").read_text().split()
            time.sleep(0.2)
        router = next(int(child) for child in children if b"router" in Path(f"/proc/{child}/cmdline").read_bytes())
        time.sleep(4)  # the agents load their model, join and step (0.3 s a step)
        os.kill(router, signal.SIGKILL)
        out, err = launch.communicate(timeout=timeout + 30)
    finally:
        if launch.poll() is None:
            launch.kill()
    wall = time.monotonic() - began
    assert wall < timeout + 5, wall
    assert launch.returncode == 1, err.decode()[-800:]
    result = json.loads(out)
    assert not result["solved"] and result["ended"] == "timeout"
    assert result["records"]["overlaps"] == 0
    assert len(result["agent_reports"]) == 6


def test_a_restarted_manager_s_new_goals_are_taken_and_solved():
    """Before, a restarted manager counted its goals from 1 again and every agent dropped them as old, silently."""
    grid = GridMap.builtin("empty-10")
    instance = random_instance_on(grid, 3, seed=23)
    with LocalFleet("newmanager", "empty-10", grid, instance.starts, seed=23, agent_args=FAST) as local:
        spawn_and_assign(local, instance, 3)
        local.manager.start()
        wait_for_step(local, 3)
        local.manager.close()  # the manager crashes (its session with it)
        local.session.close()
        time.sleep(0.2)
        local.session = zenoh.open(local.options(local.files and local.files.manager).config())
        local.manager = FleetManager(local.session, "newmanager", grid)
        local.manager.wait_for({0, 1, 2}, timeout=20)
        new_goals = {k: tuple(int(v) for v in instance.starts[k]) for k in range(3)}  # back where they came from
        local.manager.assign(new_goals)
        done = local.manager.wait_until_on_goal({0, 1, 2}, max_steps=10**6, timeout=60)
        local.manager.stop()
        verdict = local.judge_records()
    assert done is not None, "the agents did not take the restarted manager's goals"
    assert verdict["overlaps"] == 0


def _fake_member(local: LocalFleet, grid: GridMap, agent: int, cell, *, equivocate: bool, far_future: bool):
    """A member of an open fleet (its own token) that follows agent 0's steps with a State, one or two
    different Proposals and a Commit to stay; optionally one State two million steps ahead."""
    setup = Agent(AgentConfig(agent_id=agent, start=cell, fleet=local.fleet, map=local.map_spec, seed=local.seed)).setup
    codec, base = local.manager.codec, keys(local.fleet)["agent"]
    session = zenoh.open(local.options().config())
    token = session.liveliness().declare_token(f"{keys(local.fleet)['alive']}/{agent}/fakemember")
    zeros = np.zeros(codec.message_size, np.float32)
    sent = set()

    def follow(sample):
        step = codec.decode(sample.payload.to_bytes()).step
        if step in sent:
            return
        sent.add(step)
        session.put(f"{base}/{agent}/state", codec.state(State(agent, step, cell, cell, 0, zeros, setup)))
        for action in ((1, 2) if equivocate else (0,)):
            policy = np.full(5, 0.2)
            session.put(f"{base}/{agent}/proposal", codec.proposal(Proposal(agent, step, action, 0.0, policy, None, None, None, None, 0.0, "pibt")))
        session.put(f"{base}/{agent}/commit", codec.commit(Commit(agent, step, cell)))
        if far_future and len(sent) == 3:
            session.put(f"{base}/{agent}/state", codec.state(State(agent, 2_000_000, cell, cell, 0, zeros, setup)))

    subscriber = session.declare_subscriber(f"{base}/0/state", follow)
    return lambda: (subscriber.undeclare(), token.undeclare(), session.close())


def test_an_equivocating_member_and_a_far_future_state_stall_nobody_and_grow_nothing(capsys):
    """Before, a member sending two different proposals every step held every agent (15 steps in 25 s
    instead of about 80), and a State of step 2,000,000 made the manager build 2,000,001 rows."""
    grid = GridMap.builtin("empty-10")
    instance = random_instance_on(grid, 4, seed=24)
    free = [tuple(int(v) for v in c) for c in grid.free_cells() if tuple(c) not in {tuple(s) for s in instance.starts.tolist()}
            and tuple(c) not in {tuple(g) for g in instance.goals.tolist()}]
    with LocalFleet("equivocate", "empty-10", grid, instance.starts, seed=24, agent_args=FAST, access_control=False) as local:
        spawn_and_assign(local, instance, 4)
        close = _fake_member(local, grid, 9, free[0], equivocate=True, far_future=True)
        try:
            local.manager.wait_for({9}, timeout=10)
            began = time.monotonic()
            local.manager.start()
            done = local.manager.wait_until_on_goal(set(range(4)), max_steps=200, timeout=60)
            solved_in = time.monotonic() - began
            with local.manager.lock:
                highest = max(local.manager.states)
            trajectory = local.manager.trajectory(list(range(4)), instance.starts)
        finally:
            local.manager.stop()
            close()
        outputs = outputs_of(local, 20)
        verdict = local.judge_records()
    assert done is not None and solved_in < 30, solved_in
    assert highest < 1000 and len(trajectory) < 1000  # the far-future State was not kept
    assert verdict["overlaps"] == 0 and collisions(trajectory) == {"vertex": 0, "swap": 0}
    for status, report, err in outputs.values():
        assert status == 0 and report["drops"].get("conflicting", 0) >= 1
        assert err.count("member 9 sent two different messages for one step") == 1, err[-800:]
        assert report["steps"] < 1000  # nobody jumped to the far-future step


def test_an_agent_restarted_past_step_1000_rejoins_within_a_few_steps():
    """Before, an agent waiting to start counted as step 0 and dropped every State more than 1000 steps ahead:
    it could never join a fleet running for a few minutes."""
    grid = GridMap.builtin("empty-10")
    instance = random_instance_on(grid, 3, seed=25)
    with LocalFleet("rejoin", "empty-10", grid, instance.starts, seed=25, agent_args=FAST) as local:
        spawn_and_assign(local, instance, 3)
        local.manager.start(step=10_000)  # a fleet that has been running for a while
        wait_for_step(local, 10_003)
        local.processes[2].kill()
        local.processes[2].wait()
        with local.manager.lock:
            cell = next(local.manager.states[t][2].cell for t in sorted(local.manager.states, reverse=True) if 2 in local.manager.states[t])
        time.sleep(1.0)
        local.spawn(2, start=cell)
        restarted = time.monotonic()
        joined = None
        while joined is None and time.monotonic() - restarted < 30:
            with local.manager.lock:
                steps = [t for t in local.manager.states if t > 10_003 and 2 in local.manager.states[t]]
            joined = min(steps) if steps else None
            time.sleep(0.1)
        local.manager.stop()
        verdict = local.judge_records()
    assert joined is not None and joined > 10_003, "the restarted agent never joined"
    assert verdict["overlaps"] == 0


def test_members_set_up_differently_are_refused_at_join_and_the_fleet_goes_on(tmp_path):
    """Agent 3 runs another model package (the same graphs, a manifest that differs), agent 4 another
    settling mode. Each of the three agents set up alike says once that they are refused, blocks their cells
    and solves; each refused one says why, never moves, and stops without a quorum. Before, only the settling
    mode was on the wire and a member with another map or model settled differently, kept safe by the entry rule alone."""
    other_model = tmp_path / "other-model"
    shutil.copytree(bundled_model_path(), other_model)
    manifest = other_model / "model.json"
    manifest.write_text(manifest.read_text() + "\n")
    grid = GridMap.builtin("empty-10")
    instance = random_instance_on(grid, 5, seed=26)
    with LocalFleet("setups", "empty-10", grid, instance.starts, seed=26, agent_args=FAST + ["--isolation-timeout", "4"]) as local:
        for agent in range(5):
            local.spawn(agent, extra={3: ["--model", str(other_model)], 4: ["--tie-break", "value"]}.get(agent, []))
        local.manager.wait_for(set(range(5)), timeout=60)
        local.manager.assign({k: tuple(int(v) for v in instance.goals[k]) for k in range(5)})
        time.sleep(0.3)
        local.manager.start()
        done = local.manager.wait_until_on_goal({0, 1, 2}, max_steps=200, timeout=60)
        for agent in (3, 4):  # they give up on their own, without a quorum
            local.processes[agent].wait(20)
        local.manager.stop()
        outputs = outputs_of(local, 20)
        verdict = local.judge_records()
        moves = {agent: sum(1 for line in Path(local.record_of(agent)).read_text().splitlines() if '"to"' in line) for agent in range(5)}
    assert done is not None
    assert verdict["overlaps"] == 0 and moves[3] == 0 and moves[4] == 0 and min(moves[a] for a in (0, 1, 2)) > 0
    for agent in (0, 1, 2):
        status, report, err = outputs[agent]
        assert status == 0
        assert err.count("member 3 refused: its model differs") == 1, err[-800:]
        assert err.count("member 4 refused: its settling differs") == 1, err[-800:]
    for agent, part in ((3, "model"), (4, "settling")):
        status, report, err = outputs[agent]
        assert status == 3 and report["failure"].startswith("no quorum"), err[-800:]
        assert sum(f"refused: its {part} differs" in line for line in err.splitlines()) == 1, err[-800:]
