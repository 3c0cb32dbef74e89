"""Access control of a fleet's key space: generated credentials, the router's rules, real sessions on 127.0.0.1."""

from __future__ import annotations

import json
import stat
import subprocess
import time

import numpy as np
import pytest

zenoh = pytest.importorskip("zenoh")

from scrimp_runtime import GridMap  # noqa: E402
from scrimp_runtime.errors import ScrimpError  # noqa: E402
from scrimp_runtime.fleet.access import FleetCredentials  # noqa: E402
from scrimp_runtime.fleet.agent import ZenohOptions  # noqa: E402
from scrimp_runtime.fleet.manager import LocalFleet, collisions, free_port, router_command  # noqa: E402
from scrimp_runtime.fleet.protocol import CONTROL_STOP, Codec, Control, GoalAssignment, State, keys  # noqa: E402
from scrimp_runtime.world.scenario import random_instance_on  # noqa: E402

FAST = ["--lease-ms", "1000", "--phase-timeout", "0.5", "--follow-timeout", "0.5", "--step-period", "0.05"]


def session(endpoint: str, config_file=None, user: str | None = None, password: str | None = None):
    """A client session of the router at ``endpoint``; it gives up after 3 s if the router refuses it."""
    conf = ZenohOptions(connect=(endpoint,), config_file=None if config_file is None else str(config_file)).config()
    conf.insert_json5("connect/timeout_ms", "3000")
    if user is not None:
        conf.insert_json5("transport/auth/usrpwd", json.dumps({"user": user, "password": password}))
    return zenoh.open(conf)


def test_credentials_are_random_private_and_the_rules_name_each_agent(tmp_path):
    first = FleetCredentials.generate("yard", range(3))
    second = FleetCredentials.generate("yard", range(3))
    passwords = [p for _, p in (first.router, first.manager, *first.agents.values())]
    assert len(set(passwords)) == 5 and all(len(p) == 32 for p in passwords)
    assert set(passwords).isdisjoint(p for _, p in second.agents.values())
    files = first.write(tmp_path / "secrets")
    for path in (files.router, files.manager, files.dictionary, *files.agents.values()):
        assert stat.S_IMODE(path.stat().st_mode) == 0o600, path
    assert stat.S_IMODE(files.folder.stat().st_mode) == 0o700
    assert files.dictionary.read_text().splitlines()[2] == f"scrimp-yard-agent-0:{first.agents[0][1]}"
    rules = {r["id"]: r for r in first.access_control()["rules"]}
    assert rules["agent-1-publish"]["key_exprs"] == [f"scrimp/yard/agent/1/{leaf}" for leaf in ("state", "proposal", "commit")] + ["scrimp/yard/request/*/1"]
    assert first.access_control()["default_permission"] == "deny"
    with pytest.raises(ScrimpError, match="has no credentials"):
        files.agent(7)
    for bad in ([], [-1], [True], ["3"]):
        with pytest.raises(ScrimpError):
            FleetCredentials.generate("yard", bad)
    with pytest.raises(ScrimpError, match="fleet name"):
        FleetCredentials.generate("a/b", [0])


@pytest.mark.parametrize("secured", [True, False])
def test_the_router_delivers_only_what_a_member_may_say(tmp_path, secured):
    """A spy with member 0's credentials listens to the whole fleet; member 1 speaks for itself, then
    forges a state for member 2, a goal and a stop; a session of no member and one with a wrong
    password try the same. Secured, only member 1's own state arrives and every outsider is refused;
    open, everything the sessions send arrives (so the test can tell the two apart)."""
    credentials = FleetCredentials.generate("acl", range(3))
    files = credentials.write(tmp_path / "acl")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = subprocess.Popen(router_command(endpoint, files.router if secured else None), stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        assert b"listening" in router.stdout.readline()
        spy = session(endpoint, files.agent(0) if secured else None)
        heard = []
        subscriber = spy.declare_subscriber("scrimp/acl/**", lambda s: heard.append((str(s.key_expr), s.payload.to_bytes())))
        member = session(endpoint, files.agent(1) if secured else None)
        time.sleep(0.5)
        base = keys("acl")["agent"]
        member.put(f"{base}/1/state", b"own state")
        member.put(f"{base}/2/state", b"forged state")
        member.put(f"{base}/2/goal", b"forged goal")
        member.put(keys("acl")["control"], b"forged stop")
        refused = 0
        for user, password in ((None, None), (credentials.agents[2][0], "wrong"), ("intruder", "secret")):
            try:
                outsider = session(endpoint, user=user, password=password)
            except zenoh.ZError:
                refused += 1
                continue
            outsider.put(f"{base}/2/state", b"outsider state")
            outsider.close()
        deadline = time.monotonic() + 3
        while time.monotonic() < deadline and len(heard) < (1 if secured else 5):
            time.sleep(0.05)
        time.sleep(0.3)
        subscriber.undeclare()
        member.close()
        spy.close()
    finally:
        router.terminate()
        router.wait(10)
    payloads = sorted(p for _, p in heard)
    if secured:
        assert payloads == [b"own state"] and refused == 3
    else:
        # an open router takes the session without credentials (those with credentials expect a router that asks for them)
        assert refused == 2 and payloads == sorted([b"own state", b"forged state", b"forged goal", b"forged stop", b"outsider state"])


def test_a_secured_fleet_solves_while_a_member_and_an_outsider_forge_states_goals_and_stops():
    """The attacks that stop an open fleet (a state far ahead for another id, a forged goal, a forged
    stop) come from a member's credentials and from an unauthenticated session; none reaches an agent."""
    grid = GridMap.builtin("empty-10")
    instance = random_instance_on(grid, 3, seed=8)
    with LocalFleet("secured", "empty-10", grid, instance.starts, seed=8, agent_args=FAST, agent_ids=range(4)) as local:
        assert local.files is not None
        codec, base = local.manager.codec, keys("secured")["agent"]
        for agent in range(3):
            local.spawn(agent)
        local.manager.wait_for(set(range(3)), timeout=60)
        local.manager.assign({k: tuple(int(v) for v in instance.goals[k]) for k in range(3)})
        time.sleep(0.3)
        with pytest.raises(zenoh.ZError):
            session(local.endpoint)  # no credentials: refused at the handshake
        insider = session(local.endpoint, local.files.agent(3))  # a member's credentials, a rogue session
        try:
            insider.put(f"{base}/1/goal", codec.goal(GoalAssignment(1, 10**6, tuple(int(v) for v in instance.starts[1]))))
            local.manager.start()
            deadline = time.monotonic() + 30
            while not local.manager.states and time.monotonic() < deadline:
                time.sleep(0.05)
            now = max(local.manager.states)
            insider.put(f"{base}/1/state", codec.state(State(1, now + 500, (0, 0), (9, 9), 0, np.zeros(codec.message_size, np.float32))))
            insider.put(keys("secured")["control"], codec.control(Control(0, 0, CONTROL_STOP)))
            done = local.manager.wait_until_on_goal(set(range(3)), max_steps=100, timeout=60)
        finally:
            insider.close()
        local.manager.stop()
        trajectory = local.manager.trajectory(list(range(3)), instance.starts)
        with local.manager.lock:
            forged_seen = any(state.step >= now + 400 for step in local.manager.states.values() for state in step.values())
    assert done is not None and not local.manager.stopped_by_another and not forged_seen
    assert collisions(trajectory) == {"vertex": 0, "swap": 0}
    assert local.files.folder.exists() is False  # the credentials are gone with the fleet


def test_scrimp_fleet_credentials_writes_the_files_and_refuses_bad_input(tmp_path, capsys):
    from scrimp_runtime.fleet.cli import fleet_main

    assert fleet_main(["credentials", "--fleet", "demo", "--agents", "2", "--out", str(tmp_path / "demo")]) == 0
    assert "scrimp-router --zenoh-config" in capsys.readouterr().out
    assert sorted(p.name for p in (tmp_path / "demo").iterdir()) == ["agent-0.json5", "agent-1.json5", "credentials.txt", "manager.json5", "router.json5"]
    router = json.loads((tmp_path / "demo" / "router.json5").read_text())
    assert router["access_control"]["enabled"] and router["transport"]["auth"]["usrpwd"]["dictionary_file"].endswith("credentials.txt")
    for argv, message in ((["--agents", "0", "--out", str(tmp_path / "x")], "--agents must be at least 1"),
                          (["--agents", "2", "--fleet", "a/b", "--out", str(tmp_path / "y")], "fleet name"),
                          (["--agents", "2", "--out", str(tmp_path / "demo" / "router.json5" / "z")], "cannot write credentials")):
        argv = argv if "--fleet" in argv else argv + ["--fleet", "demo"]
        assert fleet_main(["credentials", *argv]) == 2
        assert message in capsys.readouterr().err
