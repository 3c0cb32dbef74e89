"""Managing a fleet of Zenoh agents: goals, start and stop, and watching what they report (extra ``zenoh``).

The manager is not an arbiter: agents decide and settle among themselves; the manager assigns goals
(puts on ``scrimp/<fleet>/agent/<id>/goal``, any time, and answers queries on that key, so an agent
that starts or restarts asks for its current goal), says start and stop (``scrimp/<fleet>/control``) and
listens to the agents' states, from which it computes the paper's metrics and checks, independently
of the agents, that no two agents ever shared a cell or swapped cells.

``run_to_goals`` is one run of a fleet that is already there: wait for its agents, assign their goals,
start, follow the run until every agent is on its goal (or a limit, or somebody else's stop), stop and
report; ``scrimp-fleet manage`` runs it against agents started by hand.

``launch`` runs a whole fleet on this machine: a router process (``scrimp-router``), one process per
agent (``scrimp-agent``), goals from an instance, and ``run_to_goals``; then it stops everything and
reports. The router admits only the fleet's own sessions, each agent publishing only under its own id
(``access``: generated credentials and access-control rules).
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import defaultdict
from dataclasses import dataclass, field

import numpy as np

from .access import FleetCredentials
from .records import judge, read_records
from .agent import ZenohOptions
from ..world.episodic_buffer import EpisodicBuffer
from ..errors import ScrimpError
from .scheduling import SCHED_POLICIES, shared_cores_policy
from .protocol import CONTROL_START, CONTROL_STOP, CONTROL_TICK, MAX_STEP, Codec, Control, GoalAssignment, ProtocolError, State, agent_of_key, keys
from ..world.grid import GridMap
from ..world.metrics import EpisodeRecorder
from ..planning.model import load_model


LAUNCH_GRACE = 2.0  # s the agents of a launch have after its timeout to exit on their own before they are terminated
MAX_STATE_AHEAD = 1000  # the manager keeps no State further ahead of its members' lower median step than this


class FleetManager:
    """Goals, start/stop and a record of every agent's reported state, over one Zenoh session.

    Its goals carry its ``epoch`` (the wall clock of its start, in ms), so the goals of a manager started
    again after a crash come after those of the one before, and the agents take them."""

    def __init__(self, session, fleet: str, grid: GridMap, model=None) -> None:
        info = load_model(model).info if not hasattr(model, "info") else model.info
        self.session, self.fleet, self.grid = session, fleet, grid
        self.codec = Codec(fleet, grid.height, grid.width, info.lstm_size, info.message_size, EpisodicBuffer(1).config.capacity)
        self.keys = keys(fleet)
        self.lock = threading.Condition()
        self.states: dict[int, dict[int, State]] = defaultdict(dict)  # step -> agent -> state
        self.first_seen: dict[int, float] = {}  # step -> when its first state arrived (monotonic s)
        self.live: set[int] = set()
        self.drops = 0
        self.bytes = 0
        self.sequence = 0
        self.epoch = time.time_ns() // 1_000_000
        self.goals: dict[int, GoalAssignment] = {}
        self.latest: dict[int, int] = {}  # member -> the latest step it reported
        self.stopping = False  # we said stop
        self.stopped_by_another = False  # somebody else said stop on the fleet's control key
        self._subscribers = [
            session.declare_subscriber(self.keys["control"], self._on_control),
            session.declare_queryable(f"{self.keys['agent']}/*/goal", self._on_goal_query),
            session.declare_subscriber(f"{self.keys['agent']}/*/state", self._on_state),
            session.liveliness().declare_subscriber(self.keys["alive_all"], self._on_alive, history=True),
        ]

    def _on_state(self, sample) -> None:
        parsed = agent_of_key(str(sample.key_expr), self.keys["agent"])
        payload = sample.payload.to_bytes()
        try:
            message = self.codec.decode(payload, key_agent=None if parsed is None else parsed[0])
        except ProtocolError:
            self.drops += 1
            return
        if not isinstance(message, State) or message.agent not in self.live or message.step < 0:  # only members' reports count
            self.drops += 1
            return
        with self.lock:
            others = sorted(step for agent, step in self.latest.items() if agent != message.agent and agent in self.live)
            if others and message.step > others[(len(others) - 1) // 2] + MAX_STATE_AHEAD:
                self.drops += 1  # far ahead of the fleet: one member cannot make the manager keep (and build) that many steps
                return
            self.latest[message.agent] = max(self.latest.get(message.agent, -1), message.step)
            self.bytes += len(payload)
            self.states[message.step].setdefault(message.agent, message)
            self.first_seen.setdefault(message.step, time.monotonic())
            self.lock.notify_all()

    def _on_control(self, sample) -> None:
        try:
            message = self.codec.decode(sample.payload.to_bytes())
        except ProtocolError:
            return
        if isinstance(message, Control) and message.command == CONTROL_STOP and not self.stopping:
            with self.lock:
                self.stopped_by_another = True
                self.lock.notify_all()

    def _on_alive(self, sample) -> None:
        import zenoh

        parsed = agent_of_key(str(sample.key_expr), self.keys["alive"])
        if parsed is None:
            return
        with self.lock:
            (self.live.add if sample.kind == zenoh.SampleKind.PUT else self.live.discard)(parsed[0])
            self.lock.notify_all()

    def _on_goal_query(self, query) -> None:
        """An agent that starts (or restarts) asks for its current goal."""
        parsed = agent_of_key(str(query.key_expr), self.keys["agent"])
        assignment = self.goals.get(parsed[0]) if parsed else None
        if assignment is not None:
            query.reply(query.key_expr, self.codec.goal(assignment))

    def wait_for(self, agents: set[int], timeout: float) -> None:
        deadline = time.monotonic() + timeout
        with self.lock:
            while not agents <= self.live:
                if time.monotonic() > deadline:
                    raise ScrimpError(f"agents {sorted(agents - self.live)} did not join fleet {self.fleet!r} within {timeout:g} s "
                                      f"(alive: {sorted(self.live) or 'none'}; an agent is alive while it holds a liveliness token "
                                      f"on {self.keys['alive']}/<id>/<zid>)")
                self.lock.wait(0.1)

    def assign(self, goals: dict[int, tuple[int, int]]) -> None:
        self.sequence += 1
        for agent, goal in goals.items():
            assignment = GoalAssignment(int(agent), self.sequence, (int(goal[0]), int(goal[1])), self.epoch)
            self.goals[int(agent)] = assignment
            self.session.put(f"{self.keys['agent']}/{int(agent)}/goal", self.codec.goal(assignment))

    def start(self, step: int = 0) -> None:
        """Say start: the agents begin at ``step`` (0 for a new run; a fleet's own numbering, carried on)."""
        if isinstance(step, bool) or not isinstance(step, (int, np.integer)) or not 0 <= step <= MAX_STEP:
            raise ScrimpError(f"a start step is an integer in 0..{MAX_STEP}, got {step!r}")
        self.session.put(self.keys["control"], self.codec.control(Control(0, int(step), CONTROL_START)))

    def stop(self) -> None:
        self.stopping = True
        self.session.put(self.keys["control"], self.codec.control(Control(0, 0, CONTROL_STOP)))

    def tick(self, step: int) -> None:
        """Let a paced fleet begin ``step``."""
        self.session.put(self.keys["control"], self.codec.control(Control(0, step, CONTROL_TICK)))

    def wait_for_states(self, step: int, agents: set[int], timeout: float) -> dict[int, State]:
        """The states of ``step`` from ``agents`` that arrive within ``timeout`` seconds."""
        deadline = time.monotonic() + timeout
        with self.lock:
            while not agents <= set(self.states.get(step, {})) and time.monotonic() < deadline:
                self.lock.wait(0.05)
            return {a: s for a, s in self.states.get(step, {}).items() if a in agents}

    def wait_until_on_goal(self, agents: set[int], max_steps: int, timeout: float) -> int | None:
        """The first step at which every agent reported standing on the goal this manager assigned it
        (not the goal it says it has); None at the limits, or at once when somebody else stopped the fleet.

        The step limit counts by the slowest agent's reports, so a report far ahead from one sender does
        not end the wait.
        """
        deadline = time.monotonic() + timeout
        with self.lock:
            while time.monotonic() < deadline and not self.stopped_by_another:
                for step in sorted(self.states):
                    reports = self.states[step]
                    if agents <= set(reports) and all(a in self.goals and reports[a].cell == self.goals[a].goal for a in agents):
                        return step
                if agents <= set(self.latest) and min(self.latest[a] for a in agents) >= max_steps:
                    return None
                self.lock.wait(0.1)
        return None

    def trajectory(self, agents: list[int], starts: np.ndarray | None = None) -> np.ndarray:
        """``(T + 1, N, 2)``: each agent's reported cell per step (the last known one where a report is missing).

        ``starts`` fills the steps before an agent's first report; None: the cell of its first report
        (an agent never heard of stands off the map, at ``(-1, -1 - k)``)."""
        with self.lock:
            last = max(self.states) if self.states else 0
            if starts is None:
                first = {a: self.states[t][a].cell for t in sorted(self.states, reverse=True) for a in agents if a in self.states[t]}
                starts = [first.get(a, (-1, -1 - k)) for k, a in enumerate(agents)]
            cells = [np.array(starts, dtype=np.int64).reshape(-1, 2)]
            for step in range(0, last + 1):
                row = cells[-1].copy()
                for k, agent in enumerate(agents):
                    state = self.states.get(step, {}).get(agent)
                    if state is not None:
                        row[k] = state.cell
                cells.append(row)
        return np.stack(cells[1:])

    def close(self) -> None:
        for subscriber in self._subscribers:
            subscriber.undeclare()


def collisions(trajectory: np.ndarray) -> dict[str, int]:
    """Vertex collisions (two agents in one cell at one step) and swaps between consecutive steps."""
    vertex = swaps = 0
    for t in range(len(trajectory)):
        cells = [tuple(c) for c in trajectory[t].tolist()]
        vertex += len(cells) - len(set(cells))
        if t:
            before = [tuple(c) for c in trajectory[t - 1].tolist()]
            where = {c: k for k, c in enumerate(before)}
            for i, cell in enumerate(cells):
                j = where.get(cell)
                if j is not None and j != i and cells[j] == before[i]:
                    swaps += 1
    return {"vertex": vertex, "swap": swaps // 2}


# ------------------------------------------------------------------------------------ launching
@dataclass
class LaunchResult:
    solved: bool
    makespan: int | None
    steps: int
    sum_of_costs: int | None
    on_goal: int
    agents: int
    collisions: dict
    wall_s: float
    seconds_per_step: float
    agent_reports: list = field(default_factory=list)
    step_times: list = field(default_factory=list)  # when the manager first heard of each step (monotonic s)
    stopped_by_another: bool = False  # a stop on the control key that the launcher did not send
    ended: str = ""  # why the run ended: ENDINGS
    records: dict | None = None  # records.judge of the agents' own records (launch): every step they took, heard or not

    @property
    def safe(self) -> bool:
        """No collision in what the manager heard, and no cell held by two agents at once in their own records (when read)."""
        return not any(self.collisions.values()) and (self.records is None or self.records["overlaps"] == 0)

    def to_json(self) -> dict:
        return {k: v for k, v in vars(self).items() if k != "step_times"}


ENDINGS = ("on goal", "step limit", "timeout", "stopped by another")  # LaunchResult.ended


def run_to_goals(manager: FleetManager, goals: dict[int, tuple[int, int]], *, max_steps: int = 256, timeout: float = 600.0,
                 join_timeout: float = 120.0, starts: np.ndarray | None = None, log=None, deadline: float | None = None) -> LaunchResult:
    """One run of the fleet's agents ``goals`` names: wait until all are alive (``join_timeout``; a
    ``ScrimpError`` names the missing ones), assign each its goal, start, follow their reports until every
    agent is on its goal, ``max_steps`` or ``timeout`` s, or a stop by somebody else; then say stop and report.

    ``starts`` (in the order of the sorted ids) is where the agents stand before their first report
    (default: the cell of that report). ``deadline`` (monotonic s) ends both waits at the latest then. ``log`` gets a line of text at each stage. The result's
    ``agent_reports`` are left empty: the agents print their own.
    """
    say = log or (lambda text: None)
    agents = sorted(int(a) for a in goals)
    if not agents:
        raise ScrimpError("a run needs at least one agent")
    targets = np.array([goals[a] for a in agents], dtype=np.int64).reshape(-1, 2)
    began = time.monotonic()
    names = ", ".join(map(str, agents))
    say(f"waiting for agents {names} of fleet {manager.fleet!r} to be alive (tokens on {manager.keys['alive']}/<id>/*)")
    left = (lambda limit: limit) if deadline is None else (lambda limit: max(0.0, min(limit, deadline - time.monotonic())))
    manager.wait_for(set(agents), timeout=left(join_timeout))
    manager.assign(dict(zip(agents, map(tuple, targets.tolist()))))
    say(f"agents {names} alive; goals sent on {manager.keys['agent']}/<id>/goal; start on {manager.keys['control']}")
    time.sleep(0.5)  # the goals reach every agent before the start
    started = time.monotonic()
    manager.start()
    try:
        done = manager.wait_until_on_goal(set(agents), max_steps, left(timeout))
    finally:
        manager.stop()
    stepped = time.monotonic() - started
    trajectory = manager.trajectory(agents, starts)
    with manager.lock:
        step_times = [manager.first_seen[t] for t in sorted(manager.first_seen)]
        at_limit = set(agents) <= set(manager.latest) and min(manager.latest[a] for a in agents) >= max_steps
    if done is not None:
        ended = "on goal"
    else:
        ended = "stopped by another" if manager.stopped_by_another else "step limit" if at_limit else "timeout"
    steps = len(trajectory) - 1 if done is None else done
    on_goal = int(np.all(trajectory[min(steps, len(trajectory) - 1)] == targets, axis=1).sum())
    recorder = EpisodeRecorder(np.all(trajectory[0] == targets, axis=1))
    for t in range(1, min(steps, len(trajectory) - 1) + 1):
        recorder.record(np.zeros(len(agents), dtype=bool), np.all(trajectory[t] == targets, axis=1))
    metrics = recorder.finish()
    return LaunchResult(
        solved=done is not None,
        makespan=done,
        steps=steps,
        sum_of_costs=metrics.sum_of_costs if done is not None else None,
        on_goal=on_goal,
        agents=len(agents),
        collisions=collisions(trajectory[: steps + 1]),
        wall_s=round(time.monotonic() - began, 3),
        seconds_per_step=round(stepped / max(1, steps), 4),
        step_times=step_times,
        stopped_by_another=manager.stopped_by_another,
        ended=ended,
    )


def _die_with_parent() -> None:
    """In a child process: get SIGTERM when the launching process dies (Linux), so nothing is left running."""
    if sys.platform.startswith("linux"):
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def agent_command(fleet: str, agent: int, start, endpoint: str, *, map_spec: str, seed: int, model: str | None, extra: list[str] | None = None) -> list[str]:
    command = [
        sys.executable, "-m", "scrimp_runtime.fleet.cli", "agent",
        "--fleet", fleet, "--id", str(agent), "--start", f"{int(start[0])},{int(start[1])}",
        "--map", map_spec, "--seed", str(seed), "--connect", endpoint, "--json",
    ]
    if model:
        command += ["--model", str(model)]
    return command + list(extra or [])


def router_command(endpoint: str, config_file: str | os.PathLike | None = None) -> list[str]:
    command = [sys.executable, "-m", "scrimp_runtime.fleet.cli", "router", "--listen", endpoint]
    return command + (["--zenoh-config", str(config_file)] if config_file else [])


class LocalFleet:
    """A router and agent processes on this machine, stopped and reaped on ``close`` (a ``with`` block).

    With ``access_control`` (the default) the router admits only sessions with the fleet's generated
    credentials and lets each agent publish only under its own id (``access.FleetCredentials``); the
    credentials are for the ids ``agent_ids`` (default: one per start) and live in a private temporary
    folder removed on ``close``. ``access_control=False`` runs an open router (tests of the agents' own
    defences against traffic the router would refuse).

    The agents share this machine's cores, so they run under ``sched`` (``scrimp-agent --sched``):
    ``"batch"`` by default where Linux has it (SCHED_BATCH: an agent whose message wakes it does not
    preempt another agent in the middle of its step), ``"normal"`` for the default policy. Every agent
    runs Zenoh's runtime in one thread (``scheduling.one_runtime_thread``); the router keeps Zenoh's
    default pools (in one thread it stalled the fleet for seconds under a flood of oversized messages).

    Every agent keeps its own record (``scrimp-agent --record``) in the fleet's private folder
    (``record_of``); ``judge_records`` judges the run from them, steps the manager never heard included.
    ``connect_timeout`` bounds the wait for the router to listen.
    """

    def __init__(self, fleet: str, map_spec: str, grid: GridMap, starts: np.ndarray, *, seed: int = 0, model: str | None = None,
                 port: int | None = None, agent_args: list[str] | None = None, access_control: bool = True,
                 agent_ids=None, sched: str | None = None, connect_timeout: float = 30.0) -> None:
        sched = shared_cores_policy() if sched is None else sched
        if sched not in SCHED_POLICIES:
            raise ScrimpError(f"sched must be one of {', '.join(SCHED_POLICIES)}, got {sched!r}")
        self.fleet, self.map_spec, self.grid, self.seed, self.model, self.sched = fleet, map_spec, grid, seed, model, sched
        self.endpoint = f"tcp/127.0.0.1:{port or free_port()}"
        self.agent_args = agent_args or []
        self.starts = np.asarray(starts, dtype=np.int64)
        self.processes: dict[int, subprocess.Popen] = {}
        self.credentials, self.files = None, None
        self._folder = tempfile.TemporaryDirectory(prefix=f"scrimp-{fleet}-")
        if access_control:
            self.credentials = FleetCredentials.generate(fleet, range(len(self.starts)) if agent_ids is None else agent_ids)
            self.files = self.credentials.write(os.path.join(self._folder.name, "credentials"))
        self.router = subprocess.Popen(router_command(self.endpoint, self.files and self.files.router), stdout=subprocess.DEVNULL,
                                       stderr=subprocess.PIPE, preexec_fn=_die_with_parent)
        try:
            self.session = self._connect(timeout=connect_timeout)
            self.manager = FleetManager(self.session, fleet, grid, model)
        except BaseException:
            self.router.kill()
            self.router.wait()
            self._folder.cleanup()
            raise

    def options(self, config_file=None) -> ZenohOptions:
        """Zenoh options of a client of this fleet's router (with ``config_file``'s credentials, if any)."""
        return ZenohOptions(connect=(self.endpoint,), config_file=None if config_file is None else str(config_file))

    def _connect(self, timeout: float):
        """A client session to the router, once it listens (it may take a while on a busy machine)."""
        import zenoh

        deadline = time.monotonic() + timeout
        while True:
            if self.router.poll() is not None:
                raise ScrimpError(f"scrimp-router did not start on {self.endpoint}: {self.router.stderr.read().decode()[-500:]}")
            try:
                return zenoh.open(self.options(self.files and self.files.manager).config())
            except zenoh.ZError:
                if time.monotonic() > deadline:
                    self.router.kill()
                    raise ScrimpError(f"could not connect to scrimp-router on {self.endpoint} within {timeout:g} s") from None
                time.sleep(0.2)

    def record_of(self, agent: int) -> str:
        """The file agent ``agent`` appends its record to (a restarted agent goes on in the same file)."""
        return os.path.join(self._folder.name, f"agent-{int(agent)}.jsonl")

    def judge_records(self) -> dict:
        """``records.judge`` of the records every agent spawned here has written so far."""
        return judge(read_records([self.record_of(a) for a in sorted(self.processes) if os.path.exists(self.record_of(a))]))

    def spawn(self, agent: int, start=None, extra: list[str] | None = None) -> subprocess.Popen:
        start = self.starts[agent] if start is None else start
        secured = ["--zenoh-config", str(self.files.agent(agent))] if self.files is not None else []
        command = agent_command(self.fleet, agent, start, self.endpoint, map_spec=self.map_spec, seed=self.seed, model=self.model,
                                extra=secured + ["--sched", self.sched, "--record", self.record_of(agent)] + self.agent_args + list(extra or []))
        env = dict(os.environ, OMP_NUM_THREADS="1")
        process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, preexec_fn=_die_with_parent)
        self.processes[agent] = process
        return process

    def collect(self, wait: float) -> dict[int, tuple[int, bytes, bytes]]:
        """Each agent's (exit status, stdout, stderr) once it has exited: those still running after ``wait``
        seconds get SIGTERM (they stop within a phase, holding their cells), then SIGKILL a second later."""
        deadline = time.monotonic() + wait
        out: dict[int, tuple[int, bytes, bytes]] = {}
        for signal_to_send in (None, signal.SIGTERM, signal.SIGKILL):
            for agent, process in self.processes.items():
                if agent in out:
                    continue
                if signal_to_send is not None and process.poll() is None:
                    process.send_signal(signal_to_send)
            for agent, process in self.processes.items():
                if agent in out:
                    continue
                try:
                    stdout, stderr = process.communicate(timeout=max(0.05, deadline - time.monotonic()))
                    out[agent] = (process.returncode, stdout or b"", stderr or b"")
                except subprocess.TimeoutExpired:
                    pass
            deadline = time.monotonic() + 1.0
        return out

    def close(self, wait: float = 10.0) -> None:
        """Stop the agents (a stop on the control key; SIGTERM after ``wait`` s, SIGKILL a second later), then the router."""
        try:
            self.manager.stop()
        except Exception:  # noqa: BLE001 - the session may already be gone; the processes are reaped below
            pass
        if any(process.poll() is None for process in self.processes.values()):
            self.collect(wait)
        self.manager.close()
        self.session.close()
        self.router.send_signal(signal.SIGINT)
        try:
            self.router.wait(2)
        except subprocess.TimeoutExpired:
            self.router.kill()
            self.router.wait()
        self._folder.cleanup()

    def __enter__(self) -> LocalFleet:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def launch(grid: GridMap, map_spec: str, starts: np.ndarray, goals: np.ndarray, *, fleet: str = "launch", seed: int = 0,
           model: str | None = None, max_steps: int = 256, timeout: float = 600.0, port: int | None = None,
           agent_args: list[str] | None = None, progress=None, tie_break: str | None = None, access_control: bool = True,
           sched: str | None = None) -> LaunchResult:
    """Run a fleet of ``len(starts)`` agent processes to completion (or ``max_steps``) and report
    (``sched``: the agents' scheduling policy, ``LocalFleet``).

    ``timeout`` bounds the whole launch, router and agents included: at ``timeout`` s the run ends, the
    agents are told to stop, those that have not exited ``LAUNCH_GRACE`` s later are terminated (then
    killed), and the router is stopped. The result's ``records`` judge the run from the agents' own records."""
    import json

    agents = list(range(len(starts)))
    if not agents:
        raise ScrimpError("launch needs at least one agent")
    if not timeout > 0:
        raise ScrimpError(f"timeout must be > 0 s, got {timeout!r}")
    if tie_break is not None:
        agent_args = list(agent_args or []) + ["--tie-break", tie_break]
    began = time.monotonic()
    deadline = began + timeout
    with LocalFleet(fleet, map_spec, grid, starts, seed=seed, model=model, port=port, agent_args=agent_args,
                    access_control=access_control, sched=sched, connect_timeout=min(30.0, timeout)) as local:
        for agent in agents:
            local.spawn(agent)
        result = run_to_goals(local.manager, {a: tuple(goals[a]) for a in agents}, max_steps=max_steps, timeout=timeout,
                              join_timeout=120.0, starts=starts, deadline=deadline)
        exits = local.collect(max(0.0, min(deadline - time.monotonic(), 15.0)) + LAUNCH_GRACE)
        for agent in agents:
            status, out, err = exits.get(agent, (None, b"", b""))
            try:
                report = json.loads(out.decode().strip().splitlines()[-1])
            except (ValueError, IndexError):
                last = err.decode(errors="replace").strip().splitlines()[-1:] or ["no output"]
                report = {"agent_id": agent, "error": f"no report (exit status {status}): {last[0][:300]}"}
            report["exit_status"] = status
            result.agent_reports.append(report)
        result.records = local.judge_records()
    result.wall_s = round(time.monotonic() - began, 3)
    return result
