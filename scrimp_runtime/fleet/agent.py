"""A SCRIMP agent for one robot, over Zenoh: no central arbiter (extra ``zenoh``).

Each agent holds its own copy of the model, its own recurrent state and episodic buffer, and its own
position (it is the authority on where its robot is). Every step ``t`` has three phases, each ended by
a barrier with a deadline (``phase_timeout``):

1. **state**: put ``State(t)`` (cell, goal, the message of step t-1); gather the members' ``State(t)``.
2. **proposal**: build its own observation from what it heard, run encoder, comm (over the messages
   received) and heads for itself, draw its action (keyed by fleet seed, agent id and step); put a
   ``Proposal(t)`` carrying what anybody needs to settle the step with it (policy, value, its own
   priority for the shield (``Planner.own_priorities``, from its own waits and value), its settling
   mode, and when that is value also its recurrent state after the encoder, its fused message and its
   episodic buffer: the value tie-breaking runs the model on the others' hypotheses); gather the others'.
3. **commit**: settle the team's proposals with the one settling implementation (``Planner.settle``,
   the same code ``Planner.step`` runs: the PIBT collision shield or value-based tie-breaking, as
   ``tie_break`` says; every agent of a fleet must use the same). It is a deterministic function of the
   published data, so all agents that heard the same messages reach the same joint move; with a
   fixed seed it is the joint move ``Planner`` computes in one process. Put ``Commit(t)`` (the cell it
   will enter) and gather the others'.

Then it moves, but only when it is safe whatever the others concluded: it heard every member in every
phase, no other commit claims its cell, the cell is not blocked by a missing or dead peer, and, when it
follows an agent into the cell that agent leaves, that agent's ``State(t+1)`` shows it has left.
Otherwise it stays. An agent that missed anything stays and treats the missing peer's cells (its last
reported cell and the one it last committed to) as occupied; a peer that left the fleet (its
liveliness token is gone: killed, or frozen past its lease) keeps those cells blocked. Rotation cycles
are held (every member would wait for the one ahead). An agent that falls behind (it sees states of
later steps) or joins a running fleet skips to the fleet's step and stays for one step before it moves.

Faults never make it move alone: it moves only on a step whose states it heard from a strict majority
of its roster (every member it has seen since it joined, less those that left), so when the router dies
every agent holds its cell, and of two sides of a split only the majority moves. Without a quorum it
steps no further; it goes on when the fleet is back, and after ``isolation_timeout`` it stops, holding
its cell, with ``AgentReport.failure`` saying why. Every State carries the sender's setup (a fingerprint
of its settling mode, map, model and seed): a member set up differently is refused and its cell
blocked. A member that sends two different messages for one slot is set aside for that step, and the
others move on around it. ``--record`` keeps the agent's own record of every move (``records``).

Lost or late messages are asked for again within the phase: an agent that waits for a member's
message asks that member for it (a ``Request`` on ``scrimp/<fleet>/request/<id>/<asker>``) at once when
it already has a later message of that member (so this one was lost), and otherwise after
``ask_after`` and then after twice as long each time; the member publishes the same bytes again if it
sent them (it keeps this step's and the last step's messages). One resend reaches everybody who missed
the message, so a lost message costs about a round trip instead of the phase deadline.

Membership is the set of liveliness tokens ``scrimp/<fleet>/alive/<id>/<zid>``: messages from ids
without a token are dropped ("non-member"). A member that lets ``SILENT_PHASES`` phases in a row pass
without a message is no longer waited for (its cells stay blocked) until it speaks again, and an agent
skips ahead only to the lower median of its members' latest steps, so one sender cannot move it. An id already taken
is refused at start; of two agents that claimed one id at the same moment, the one with the larger
session id leaves. Messages are checked by ``protocol.Codec``; bad ones are dropped and counted.
"""

from __future__ import annotations

import json
import re
import sys
import threading
import time
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..world.episodic_buffer import EpisodicBuffer
from ..errors import ScrimpError
from .protocol import (
    CONTROL_START,
    CONTROL_STOP,
    CONTROL_TICK,
    FLAG_JOINING,
    FLAG_LEAVING,
    GHOST_BASE,
    FLAG_ON_GOAL,
    KIND_COMMIT,
    KIND_PROPOSAL,
    KIND_STATE,
    MAX_STEP,
    STEP_KINDS,
    Codec,
    Commit,
    Control,
    GoalAssignment,
    Proposal,
    ProtocolError,
    Request,
    State,
    agent_of_key,
    fingerprint,
    keys,
    validate_agent_id,
)
from .records import Recorder
from ..world.grid import GridMap, load_map
from ..world.keyed_random import Stream, keyed_uniforms
from ..planning.pibt import next_counters, next_waits
from ..planning.planner import Planner, Team
from ..world.rewards import extrinsic_rewards
from ..world.rules import ACTION_DELTAS, STAY, rotation_cycles

MAX_AGENTS_PER_STEP = 4096  # bounds what a flood of made-up ids can make an agent store
SILENT_PHASES = 3  # a member that let this many phases in a row pass without a message is no longer waited for
LINGER = 0.25  # s a leaving agent waits before withdrawing its token (data and tokens travel apart)
_KIND_OF_LEAF = {"state": State, "proposal": Proposal, "commit": Commit, "goal": GoalAssignment}
_LEAF_OF_KIND = {KIND_STATE: "state", KIND_PROPOSAL: "proposal", KIND_COMMIT: "commit"}
_KIND_OF_TYPE = {State: KIND_STATE, Proposal: KIND_PROPOSAL, Commit: KIND_COMMIT}
KEY_CACHE_SIZE = 4096  # agent keys parsed once each (a flood of made-up keys is parsed every time, never stored)
FUTURE_STATES = 1000  # a State up to this many steps ahead is kept (for the fleet's step); any later one only tells its step
MALFORMED_REPORT_AFTER = 5.0  # s of nothing but malformed messages from a member before the agent says so on stderr
EXIT_HALTED = 3  # scrimp-agent's exit status when it stopped on its own (``Halted``, ``AgentReport.failure``)


def zenoh_error_text(error) -> str:
    """A Zenoh error as one line for a person: without the Rust source location zenoh appends."""
    return re.sub(r"\s+at\s+\S+\.rs:\d+(?::\d+)?\.?", "", " ".join(str(error).split())).strip()


@dataclass
class ZenohOptions:
    """How the agent's Zenoh session connects. Defaults: a client of a router on this machine."""

    mode: str = "client"
    connect: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    listen: tuple[str, ...] = ()
    config_file: str | None = None
    lease_ms: int = 3000  # a frozen peer is dropped after this long

    def config(self):
        import zenoh

        if self.mode not in ("client", "peer", "router"):
            raise ScrimpError(f"zenoh mode must be client, peer or router, got {self.mode!r}")
        conf = zenoh.Config.from_file(self.config_file) if self.config_file else zenoh.Config()
        conf.insert_json5("mode", json.dumps(self.mode))
        if self.connect:
            conf.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        if self.listen:
            conf.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        if not self.config_file:  # one machine by default: no multicast scouting of other fleets
            conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("transport/link/tx/lease", str(int(self.lease_ms)))
        return conf

    def open(self):
        """A Zenoh session with these options (a ``ScrimpError`` saying where it tried, when none opens)."""
        import zenoh

        try:
            return zenoh.open(self.config())
        except zenoh.ZError as error:
            hint = ""
            if self.mode == "client":
                hint = " (is scrimp-router listening there? one with access control also wants this session's --zenoh-config)"
            raise ScrimpError(f"cannot open a Zenoh session ({self.mode}, connect {list(self.connect)}){hint}: {zenoh_error_text(error)}") from None


@dataclass
class AgentConfig:
    agent_id: int
    start: tuple[int, int]
    fleet: str = "default"
    map: str = "warehouse"
    model: str | None = None  # None: the bundled model
    seed: int = 0  # the fleet's seed (all agents of a fleet must share it)
    tie_break: str = "lacam"  # how the team's proposals are settled (all agents of a fleet must share it; "auto" settles as "lacam")
    goal: tuple[int, int] | None = None  # None: wait for the manager's assignment
    phase_timeout: float = 2.0  # s to wait for the members' messages of one phase
    ask_after: float = 0.02  # s a phase waits before it asks the members it misses to publish again (0: never ask)
    follow_timeout: float = 2.0  # s to wait for the agent ahead to leave
    start_timeout: float = 60.0  # s to wait for a goal and a start (or a running fleet to join)
    isolation_timeout: float = 30.0  # s without a quorum (router gone, fleet unreachable) before it stops and fails
    record: str | None = None  # a file to append its record to (``records``: every start, move and end, flushed)
    max_steps: int | None = None
    step_period: float = 0.0  # s, the shortest step (a robot's time to drive a cell)
    paced: bool = False  # begin step t only on the manager's tick for t (a simulator drives the robots)
    # fault injection (tests, validation): each outgoing message is lost with this probability, or
    # sent late (by up to delay_seconds) with delay_probability; seeded by the fleet seed and agent id
    drop_probability: float = 0.0
    delay_probability: float = 0.0
    delay_seconds: float = 0.0
    zenoh: ZenohOptions = field(default_factory=ZenohOptions)

    def __post_init__(self) -> None:
        validate_agent_id(self.agent_id)
        if not self.ask_after >= 0:
            raise ScrimpError(f"ask_after must be >= 0 s (0: never ask), got {self.ask_after!r}")
        for name in ("phase_timeout", "follow_timeout", "start_timeout", "isolation_timeout"):
            if not getattr(self, name) > 0:
                raise ScrimpError(f"{name} must be > 0 s, got {getattr(self, name)!r}")
        if not 0.0 <= self.step_period < float("inf"):
            raise ScrimpError(f"step_period must be a finite number of seconds >= 0, got {self.step_period!r}")
        for name in ("drop_probability", "delay_probability"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ScrimpError(f"{name} must be in [0, 1], got {getattr(self, name)!r}")


class DuplicateAgentError(ScrimpError):
    """Another live agent of the fleet already has this id."""


class Halted(ScrimpError):
    """The agent stopped on its own, holding its cell: no quorum for ``isolation_timeout`` seconds, or its
    model's outputs were not finite (``AgentReport.failure`` says which)."""


class Inbox:
    """Messages by (kind, step, agent), filled by Zenoh's callback thread, read by the step loop."""

    def __init__(self) -> None:
        self.condition = threading.Condition()
        self.messages: dict[tuple[int, int], dict[int, object]] = defaultdict(dict)
        self.drops: Counter = Counter()
        self.received = 0
        self.bytes = 0
        self.latest: dict[int, int] = {}  # agent -> the latest step of its states
        self.equivocators: Counter = Counter()  # agent -> the slots it filled twice with different messages
        self.goal: GoalAssignment | None = None
        self.control: Control | None = None
        self.tick = -1  # the latest step a paced fleet's manager let begin
        # what the step loop's gather waits for: (kind, step, the agents still missing, those already
        # known to have lost theirs); while it waits,
        # a message wakes it only when it ends the wait (the last one missing, or a later message of a
        # missing agent: that one lost its message). Every wake-up of the loop is a context switch, and
        # 16 agents on 2 cores hear 45 messages a step each.
        self.awaited: tuple[int, int, set[int], frozenset[int]] | None = None

    def _wakes(self, kind: int, message) -> bool:
        if self.awaited is None:
            return True
        awaited_kind, awaited_step, missing, known_lost = self.awaited
        if message.agent not in missing:
            return False
        if (kind, message.step) == (awaited_kind, awaited_step):
            missing.discard(message.agent)
            return not missing
        return message.agent not in known_lost and (message.step, kind) > (awaited_step, awaited_kind)

    def put(self, kind: int, message) -> None:
        with self.condition:
            slot = self.messages[(kind, message.step)]
            if len(slot) >= MAX_AGENTS_PER_STEP:
                self.drops["flood"] += 1
                return
            if message.agent in slot:  # a repeat, or a slot already distrusted (None)
                previous = slot[message.agent]
                same = previous is not None and _same(previous, message)
                self.drops["duplicate" if same else "conflicting"] += 1
                if not same:
                    slot[message.agent] = None  # two different messages for one slot: trust neither
                    self.equivocators[message.agent] += 1
                    if self.awaited is not None and self.awaited[:2] == (kind, message.step):
                        self.awaited[2].discard(message.agent)  # nothing to wait for from it in this slot any more
                        if not self.awaited[2]:
                            self.condition.notify_all()
                return
            slot[message.agent] = message
            if kind == KIND_STATE:
                self.latest[message.agent] = max(self.latest.get(message.agent, -1), message.step)
            if self._wakes(kind, message):
                self.condition.notify_all()

    def gather(self, kind: int, step: int, agents: set[int], deadline: float, live: callable, known_lost=frozenset()) -> tuple[dict[int, object], set[int]]:
        """Wait until every agent of ``agents`` still live has a message of ``kind`` for ``step``, or
        until one we wait for, not in ``known_lost``, is seen to have lost it: a later message of that
        agent is in (it sends its messages in order). Returns (what was heard, who lost theirs)."""
        later = [(k, step) for k in STEP_KINDS if k > kind] + [(KIND_STATE, step + 1)]
        with self.condition:
            try:
                while True:
                    slot = self.messages.get((kind, step), {})
                    waiting = {a for a in agents if a not in slot and live(a)}
                    lost = {a for a in waiting - set(known_lost) if any(a in self.messages.get(key, ()) for key in later)}
                    remaining = deadline - time.monotonic()
                    if not waiting or lost or remaining <= 0:
                        return {a: slot[a] for a in agents if slot.get(a) is not None}, lost
                    self.awaited = (kind, step, waiting, frozenset(known_lost))
                    self.condition.wait(min(remaining, 0.05))
            finally:
                self.awaited = None

    def note_latest(self, agent: int, step: int) -> None:
        """A member's State of ``step`` that is not kept (too far ahead) still tells where that member is."""
        with self.condition:
            if step > self.latest.get(agent, -1):
                self.latest[agent] = step
                self.condition.notify_all()

    def distrusted(self, kind: int, step: int) -> set[int]:
        """The agents that sent two different messages of ``kind`` for ``step``: neither is used."""
        with self.condition:
            return {a for a, m in self.messages.get((kind, step), {}).items() if m is None}

    def fleet_step(self, agents: set[int]) -> int:
        """The step the fleet is at by its members' states: the lower median, so one sender cannot move it (-1: none)."""
        with self.condition:
            steps = sorted(self.latest[a] for a in agents if a in self.latest)
        return steps[(len(steps) - 1) // 2] if steps else -1

    def forget_before(self, step: int) -> None:
        with self.condition:
            for key in [k for k in self.messages if k[1] < step]:
                del self.messages[key]


def _package_files(path) -> list[bytes]:
    """The bytes of a model package's manifest and graphs, in a fixed order (what the fleet's fingerprint of a model reads)."""
    return [(Path(path) / name).read_bytes() for name in ("model.json", "encoder.onnx", "comm.onnx", "heads.onnx")]


def _same(a, b) -> bool:
    for name, value in vars(a).items():
        other = getattr(b, name)
        if isinstance(value, np.ndarray):
            if not np.array_equal(value, other):
                return False
        elif value != other:
            return False
    return True


@dataclass
class AgentReport:
    agent_id: int
    steps: int
    moves: int
    on_goal: bool
    cell: tuple[int, int]
    held: Counter  # why the agent stayed against its decision
    injected: Counter  # faults injected into its own outgoing messages
    drops: Counter  # dropped messages by reason
    received: int
    bytes_received: int
    bytes_sent: int
    step_seconds: list[float]
    cpu_seconds: float  # CPU time of the process while it stepped (all its threads)
    asked: int = 0  # requests it sent for messages it missed
    resent: int = 0  # messages it published again because somebody asked
    step_cpu_seconds: list[float] = field(default_factory=list)  # per step: CPU of the process (all threads)
    step_thread_seconds: list[float] = field(default_factory=list)  # per step: CPU of the stepping thread alone
    failure: str = ""  # why it stopped on its own (no quorum for isolation_timeout, its model's outputs not finite); "" otherwise


def fleet_settling(mode: str) -> str:
    """The settling mode a Zenoh fleet runs for ``mode``: ``"auto"`` settles as ``"lacam"``. Its lifelong part
    (the congestion-aware order of ``planning.guidance``) is built from the history of the team's goals and
    cells, which an agent that joins late does not have, and every agent must settle alike."""
    return "lacam" if mode == "auto" else mode


class Agent:
    """One robot's SCRIMP agent; ``run()`` steps until stopped (``stop()``, the manager, ``max_steps``)."""

    def __init__(self, config: AgentConfig, planner: Planner | None = None) -> None:
        self.config = config
        self.grid: GridMap = load_map(config.map)
        self.planner = planner or Planner(self.grid, config.model, seed=config.seed, tie_break=fleet_settling(config.tie_break))
        self.settling = fleet_settling(self.planner.tie_break)  # what goes on the wire and into the fingerprint
        info = self.planner.model.info
        self.codec = Codec(config.fleet, self.grid.height, self.grid.width, info.lstm_size, info.message_size, EpisodicBuffer(1).config.capacity,
                           settling=self.settling)
        self.keys = keys(config.fleet)
        self.id = config.agent_id
        self.cell = self._checked_cell(config.start, "start")
        self._components = self.grid.components()
        self.goal = None if config.goal is None else self._checked_cell(config.goal, "goal")
        self.inbox = Inbox()
        self.members: dict[int, set[str]] = defaultdict(set)  # live id -> session ids of its tokens
        self.silent: Counter = Counter()  # member -> phases in a row it was waited for in vain
        self.blocked: dict[int, set[tuple[int, int]]] = {}  # peer -> cells it may occupy (last state, last commit)
        self.held: Counter = Counter()
        self.bytes_sent = 0
        self.steps_done = 0
        self.moves = 0
        self.step_seconds: list[float] = []
        self.step_cpu_seconds: list[float] = []
        self.step_thread_seconds: list[float] = []
        self._stop = threading.Event()
        self._faults = np.random.default_rng([config.seed, config.agent_id, 0xFA17])
        self.injected: Counter = Counter()
        self._send_lock = threading.Lock()  # the step loop and Zenoh's callback thread (answers to requests) both send
        self._publishers: dict = {}
        self.outbox: dict[tuple[int, int], tuple[bytes, float]] = {}  # (kind, step) -> what we sent and when (this step's and the last)
        self._resent: dict[tuple[int, int], float] = {}  # (kind, step) -> when we last published it again
        self.resent = 0
        self.asked = 0
        self._told_settling: set[int] = set()  # peers we said settle differently (once each, on stderr)
        self._agent_keys: dict[str, tuple[int, str]] = {}  # agent key -> (agent id, leaf), as agent_of_key parsed it
        # Safety under network faults: the roster is every id that has been a member since this agent
        # joined (liveliness tokens seen), less those that said they leave (a State with FLAG_LEAVING).
        # An agent moves only on a step whose states it heard from a strict majority of its roster
        # (itself included), so of two sides of a split at most one moves, and an agent cut off from
        # everyone (the router died) holds its cell instead of driving alone.
        self.roster: set[int] = {self.id}
        self.refused: dict[int, tuple[int, int]] = {}  # member whose setup differs -> its last reported cell (blocked)
        self.setup = fingerprint(self.settling, self.grid.obstacles, _package_files(self.planner.model.info.path), config.seed)
        self._told: set = set()  # what it said once on stderr (refused setups, old goals, equivocators, malformed peers)
        self._malformed_since: dict[tuple[int, str], tuple[float, str]] = {}  # (member, leaf) -> since when those are malformed, and why
        self._isolated_since: float | None = None  # when it last lost the quorum (None: it has one)
        self.failure = ""
        self.recorder = Recorder(config.record, self.id) if config.record else None  # opened now: a bad path fails before joining
        self._restart_episode()

    # ------------------------------------------------------------------ own state
    def _checked_cell(self, cell, what: str) -> tuple[int, int]:
        row, col = (int(v) for v in cell)
        if not (0 <= row < self.grid.height and 0 <= col < self.grid.width) or self.grid.obstacles[row, col]:
            raise ScrimpError(f"agent {self.id}: {what} {(row, col)} is not a free cell of {self.grid.name or 'the map'}")
        return row, col

    def _goal_problem(self, goal: tuple[int, int]) -> str | None:
        """Why this agent cannot take ``goal`` (an obstacle, or out of reach of its cell), or None."""
        row, col = goal
        if self.grid.obstacles[row, col]:
            return "it is on an obstacle"
        labels = self._components
        if labels[row, col] != labels[self.cell]:
            return f"it cannot be reached from {self.cell}"
        return None

    def _restart_episode(self) -> None:
        """Fresh recurrent state and buffer (a new goal starts a new episode, as in ``Planner``)."""
        info = self.planner.model.info
        self.h = np.zeros((1, info.lstm_size), dtype=np.float32)
        self.c = np.zeros_like(self.h)
        self.message = np.zeros(info.message_size, dtype=np.float32)
        self.buffer = EpisodicBuffer(1)
        self.buffer.reset(np.array([self.cell]))
        self.histories = [np.zeros(1, np.float32), np.zeros(1, np.float32), np.zeros(1, np.float32), np.zeros(1, np.int64)]
        self.counter = np.zeros(1)  # steps since on goal, and steps without its first choice: as Planner carries them
        self.waits = np.zeros(1)

    def say(self, key, text: str) -> None:
        """Say ``text`` on stderr, once for each ``key``."""
        if key not in self._told:
            self._told.add(key)
            print(f"agent {self.id}: {text}", file=sys.stderr, flush=True)

    def stop(self) -> None:
        self._stop.set()
        with self.inbox.condition:
            self.inbox.condition.notify_all()

    # ------------------------------------------------------------------ zenoh
    def _on_sample(self, sample) -> None:
        key = str(sample.key_expr)
        payload = sample.payload.to_bytes()
        self.inbox.received += 1
        self.inbox.bytes += len(payload)
        parsed = self._agent_keys.get(key)
        if parsed is None:
            parsed = agent_of_key(key, self.keys["agent"])
            if parsed is not None and len(self._agent_keys) < KEY_CACHE_SIZE:
                self._agent_keys[key] = parsed
        if parsed is None:
            self.inbox.drops["bad key"] += 1
            return
        agent, leaf = parsed
        try:
            message = self.codec.decode(payload, key_agent=agent)
        except ProtocolError as error:
            self.inbox.drops[error.reason] += 1
            if error.reason == "settling" and self._live(agent) and agent not in self._told_settling:  # a fleet set up wrong
                self._told_settling.add(agent)
                print(f"agent {self.id}: {error}; its proposals are dropped (every agent of a fleet must use the same --tie-break)",
                      file=sys.stderr, flush=True)
            elif error.reason == "malformed" and agent != self.id and self._live(agent):
                self._malformed_since.setdefault((agent, leaf), (time.monotonic(), str(error)))  # said on stderr if it goes on
            return
        if _KIND_OF_LEAF.get(leaf) is not type(message):
            self.inbox.drops["malformed"] += 1
            return
        if isinstance(message, GoalAssignment):
            if agent == self.id:
                self._on_goal(message)
            return
        if agent == self.id:
            return  # our own messages come back to us
        if not self._live(agent):
            self.inbox.drops["non-member"] += 1  # only the fleet's members (liveliness tokens) count
            return
        self._malformed_since.pop((agent, leaf), None)
        if isinstance(message, State) and message.setup != self.setup:
            self._refuse(agent, message)
            return
        if agent in self.refused:
            if isinstance(message, State):  # the same setup as ours now (restarted with the fleet's): admitted
                with self.inbox.condition:
                    self.refused.pop(agent, None)
                    self.roster.add(agent)
            else:
                self.inbox.drops["setup"] += 1
                return
        self.silent[agent] = 0  # it speaks: wait for it again
        if isinstance(message, State) and message.flags & FLAG_LEAVING:
            with self.inbox.condition:
                self.roster.discard(agent)  # it stops for good: it no longer counts for the quorum (its cell stays blocked)
        current = self.steps_done
        if message.step < current - 1:
            self.inbox.drops["stale"] += 1
            return
        if message.step > current + 1 and (not isinstance(message, State) or message.step > current + FUTURE_STATES):
            self.inbox.drops["future"] += 1
            if isinstance(message, State):
                self.inbox.note_latest(agent, message.step)  # far ahead: a running fleet to join, or a fleet we fell behind
            return
        self.inbox.put(_KIND_OF_TYPE[type(message)], message)

    def _on_goal(self, message: GoalAssignment) -> None:
        """Our manager's goal: taken when it comes after the last one taken (a later epoch, or the same epoch and
        a larger sequence number); an older one is dropped and said once per epoch on stderr."""
        if problem := self._goal_problem(message.goal):
            self.inbox.drops["bad goal"] += 1  # the goal the agent has (or the wait for one) stands
            print(f"agent {self.id}: goal {message.goal} refused: {problem}", file=sys.stderr, flush=True)
            return
        with self.inbox.condition:
            last = self.inbox.goal
            if last is None or message.order > last.order:
                self.inbox.goal = message
                self.inbox.condition.notify_all()
                return
        if message.order < last.order:
            self.inbox.drops["old goal"] += 1
            self.say(("old goal", message.epoch), f"goal {message.goal} dropped: its manager's epoch {message.epoch} and sequence "
                     f"{message.step} come before those of the goal it has (epoch {last.epoch}, sequence {last.step}); "
                     f"is a manager running with its clock behind?")

    def _refuse(self, agent: int, message: State) -> None:
        """A member whose setup differs is never admitted: its messages are dropped, its cell is blocked, and
        it still counts for the quorum (so a lone member set up wrong never has one)."""
        self.inbox.drops["setup"] += 1
        with self.inbox.condition:
            self.refused[agent] = message.cell
            self.roster.add(agent)
        differ = ", ".join(self.setup.differences(message.setup))
        self.say(("setup", differ), f"member {agent} refused: its {differ} differ{'s' if ',' not in differ else ''} from this agent's "
                 f"(every member of a fleet shares the map, model, --tie-break and --seed); its cell {message.cell} is blocked")

    def _on_request(self, sample) -> None:
        """A member asks us (``scrimp/<fleet>/request/<our id>/<asker>``) for a message it misses."""
        parsed = agent_of_key(str(sample.key_expr), self.keys["request"])
        asker = int(parsed[1]) if parsed is not None and parsed[0] == self.id and parsed[1].isdigit() and len(parsed[1]) <= 9 else None
        if asker is None:
            self.inbox.drops["bad key"] += 1
            return
        try:
            message = self.codec.decode(sample.payload.to_bytes(), key_agent=asker)
        except ProtocolError as error:
            self.inbox.drops[error.reason] += 1
            return
        if not isinstance(message, Request) or message.wanted != self.id:
            self.inbox.drops["malformed"] += 1
            return
        if not self._live(asker):
            self.inbox.drops["non-member"] += 1
            return
        self._answer(message.kind, message.step, message.lost)

    def _answer(self, kind: int, step: int, lost: bool) -> None:
        """Publish our ``kind`` message of ``step`` again, if we sent one and it may be lost: the asker
        says so (it has our later messages), or it has been on its way for ``ask_after``. One resend
        reaches everybody who missed it, so the next waits a quarter of ``ask_after`` at least."""
        with self._send_lock:
            payload, sent = self.outbox.get((kind, step), (None, 0.0))
            now = time.monotonic()
            if payload is None or now - self._resent.get((kind, step), -1.0) < self.config.ask_after / 4:
                return
            if not lost and now - max(sent, self._resent.get((kind, step), -1.0)) < self.config.ask_after:
                return  # sent (or sent again) so recently that it is probably still on its way
            self._resent[(kind, step)] = now
            self.resent += 1
        self._put(self._publishers[_LEAF_OF_KIND[kind]], payload)

    def _on_control(self, sample) -> None:
        try:
            message = self.codec.decode(sample.payload.to_bytes())
        except ProtocolError as error:
            self.inbox.drops[error.reason] += 1
            return
        if not isinstance(message, Control):
            self.inbox.drops["malformed"] += 1
            return
        with self.inbox.condition:
            if message.command == CONTROL_TICK:
                self.inbox.tick = max(self.inbox.tick, message.step)
            else:
                self.inbox.control = message
            self.inbox.condition.notify_all()
        if message.command == CONTROL_STOP:
            self.stop()

    def _on_liveliness(self, sample) -> None:
        import zenoh

        parsed = agent_of_key(str(sample.key_expr), self.keys["alive"])
        if parsed is None:
            return
        agent, zid = parsed
        with self.inbox.condition:
            if sample.kind == zenoh.SampleKind.PUT:
                self.members[agent].add(zid)
                self.roster.add(agent)
                if agent == self.id and zid != self.zid and zid < self.zid:
                    self.duplicate = zid  # an agent with our id and a smaller session id: we leave
                    self._stop.set()
            else:
                self.members[agent].discard(zid)
                if not self.members[agent]:
                    del self.members[agent]
            self.inbox.condition.notify_all()

    def _fleet_step(self) -> int:
        with self.inbox.condition:
            others = {a for a in self.members if a != self.id and a not in self.refused}
        return self.inbox.fleet_step(others)

    def _peers(self) -> tuple[set[int], set[int]]:
        """(the live members other than itself, admitted; those of them it waits for in the state phase: not silent)."""
        with self.inbox.condition:
            members = {a for a in self.members if a != self.id and a not in self.refused}
        return members, {a for a in members if self.silent[a] < SILENT_PHASES}

    def quorum(self) -> int:
        """How many members (itself included) a step's states must come from before it may move: a strict majority of its roster."""
        with self.inbox.condition:
            return len(self.roster | {self.id}) // 2 + 1

    def _await_quorum(self, step: int, states: dict[int, State]) -> dict[int, State] | None:
        """Hold the cell until the states of step ``step`` come from a quorum (returned), the fleet is seen
        ahead (None: skip to it), or the agent is stopped (None). Past ``isolation_timeout`` without a
        quorum it raises ``Halted``. It publishes its ``State(step)`` again every ``phase_timeout`` for
        members that come back (a restarted router), and steps no further while it waits."""
        config = self.config
        now = time.monotonic()
        if self._isolated_since is None:
            self._isolated_since = now
            print(f"agent {self.id}: no quorum at step {step} (heard {len(states) + 1} of the {self.quorum()} members needed, "
                  f"roster of {len(self.roster | {self.id})}): holding cell {self.cell}", file=sys.stderr, flush=True)
        self.held["no quorum"] += 1
        resend = now + config.phase_timeout
        while not self._stop.is_set():
            if len(states) + 1 >= self.quorum():
                return states
            now = time.monotonic()
            if now - self._isolated_since > config.isolation_timeout:
                raise Halted(f"no quorum for {config.isolation_timeout:g} s (heard {len(states) + 1} of the {self.quorum()} members "
                               f"needed at step {step}; is the router up?): stopped, holding cell {self.cell}")
            if (ahead := self._fleet_step()) > step + 1:  # the fleet went on without us (we were cut off): join it where it is
                print(f"agent {self.id}: the fleet went on to step {ahead} while it held at step {step}: joining it there",
                      file=sys.stderr, flush=True)
                return None
            if now >= resend:
                self._answer(KIND_STATE, step, lost=True)  # the same bytes again, for whoever missed them
                resend = now + config.phase_timeout
            _, peers = self._peers()
            waiting = peers - set(states) - self.inbox.distrusted(KIND_STATE, step)
            if waiting:
                states.update(self._gather(KIND_STATE, step, waiting, min(resend, now + config.phase_timeout), count_silence=False))
            else:
                with self.inbox.condition:
                    self.inbox.condition.wait(0.1)  # nobody to hear: wait for members to come back
        return None

    def _gather(self, kind: int, step: int, agents: set[int], deadline: float, count_silence: bool = True) -> dict:
        """``Inbox.gather``, asking the members we miss to publish again (a lost or late message costs a
        round trip, not the phase deadline): at once for one whose later message is in, and otherwise
        after ``ask_after``, then after twice as long each time (up to 8x); and counting who let the
        phase pass in silence (``SILENT_PHASES``)."""
        wait = self.config.ask_after
        ask = time.monotonic() + wait if wait else deadline
        known_lost: set[int] = set()
        while True:
            heard, lost = self.inbox.gather(kind, step, agents, min(deadline, ask), self._live, known_lost)
            now = time.monotonic()
            if now >= deadline or self._stop.is_set():
                break
            if lost and wait:  # their later messages are in: this one was lost, ask for it now (and once only so)
                self._ask(kind, step, lost, lost=True)
                known_lost |= lost
                continue
            distrusted = self.inbox.distrusted(kind, step)  # they sent two different messages: nothing to wait for
            missing = {a for a in agents if a not in heard and a not in distrusted and self._live(a)}
            if not missing:
                break
            if lost:
                known_lost |= lost  # asking is off: just wait
            elif now >= ask:
                self._ask(kind, step, missing)
                wait = min(2 * wait, 8 * self.config.ask_after)
                ask = now + wait
        if count_silence:
            for agent in agents:
                self.silent[agent] = 0 if agent in heard else self.silent[agent] + 1
        return heard

    def _ask(self, kind: int, step: int, agents: set[int], lost: bool = False) -> None:
        """Ask each of ``agents`` for its ``kind`` message of ``step`` (on its own request key)."""
        for agent in sorted(agents):
            publisher = self._publishers.get(("request", agent))
            if publisher is None:
                publisher = self._session.declare_publisher(f"{self.keys['request']}/{agent}/{self.id}", allowed_destination=self._remote)
                self._publishers[("request", agent)] = publisher
            self.asked += 1
            self._put(publisher, self.codec.request(Request(self.id, step, kind, agent, lost)))

    def _send(self, kind: int, step: int, payload: bytes) -> None:
        """Publish a message of our step and keep it (this step's and the last one's) for whoever asks again."""
        with self._send_lock:
            self.outbox[(kind, step)] = (payload, time.monotonic())
            for store in (self.outbox, self._resent):
                for key in [k for k in store if k[1] < step - 1]:
                    del store[key]
        self._put(self._publishers[_LEAF_OF_KIND[kind]], payload)

    def _live(self, agent: int) -> bool:
        return agent in self.members

    def _put(self, publisher, payload: bytes) -> None:
        config = self.config
        with self._send_lock:
            if config.drop_probability and self._faults.random() < config.drop_probability:
                self.injected["dropped"] += 1
                return
            self.bytes_sent += len(payload)
            delay = None
            if config.delay_probability and self._faults.random() < config.delay_probability:
                self.injected["delayed"] += 1
                delay = self._faults.uniform(0, config.delay_seconds)
        if delay is not None:
            timer = threading.Timer(delay, publisher.put, args=(payload,))
            timer.daemon = True
            timer.start()
        else:
            publisher.put(payload)

    # ------------------------------------------------------------------ the run
    def run(self, session=None) -> AgentReport:
        """Open a session (or use ``session``), join the fleet, step until stopped; return the report."""
        import zenoh

        own = session is None
        if own:
            session = self.config.zenoh.open()
        try:
            self.zid = str(session.zid())
            alive = f"{self.keys['alive']}/{self.id}"
            taken = [r for r in session.liveliness().get(f"{alive}/*", timeout=1.0) if r.ok is not None]
            if taken:
                raise DuplicateAgentError(f"agent id {self.id} is already live in fleet {self.config.fleet!r}")
            self.duplicate = None
            token = session.liveliness().declare_token(f"{alive}/{self.zid}")
            subscribers = [
                session.declare_subscriber(self.keys["agents_all"], self._on_sample),
                session.declare_subscriber(self.keys["control"], self._on_control),
                session.liveliness().declare_subscriber(self.keys["alive_all"], self._on_liveliness, history=True),
                session.declare_subscriber(f"{self.keys['request']}/{self.id}/*", self._on_request),
            ]
            base = f"{self.keys['agent']}/{self.id}"
            for reply in session.get(f"{base}/goal", timeout=1.0):  # the manager's current goal for us, if any
                if reply.ok is not None:
                    self._on_sample(reply.ok)
            block = zenoh.CongestionControl.BLOCK
            remote = zenoh.Locality.REMOTE  # our own messages need not come back to us
            publishers = {
                leaf: session.declare_publisher(f"{base}/{leaf}", congestion_control=block, allowed_destination=remote)
                for leaf in ("state", "proposal", "commit")
            }
            self._session, self._remote, self._publishers = session, remote, publishers
            cpu_began = time.process_time()
            try:
                self._loop(publishers)
                self.cpu_seconds = time.process_time() - cpu_began
                time.sleep(LINGER)  # our last messages reach the others before our token disappears
            finally:
                if self.recorder is not None:
                    self.recorder.close()
                for item in [*subscribers, *self._publishers.values(), token]:
                    item.undeclare()
            if self.duplicate is not None:
                raise DuplicateAgentError(f"agent id {self.id} was claimed at the same time by session {self.duplicate}; leaving")
        finally:
            if own:
                session.close()
        return AgentReport(
            self.id, self.steps_done, self.moves, self.goal is not None and self.cell == self.goal, self.cell,
            self.held, self.injected, self.inbox.drops, self.inbox.received, self.inbox.bytes, self.bytes_sent, self.step_seconds,
            getattr(self, "cpu_seconds", 0.0), self.asked, self.resent, self.step_cpu_seconds, self.step_thread_seconds, self.failure,
        )

    def _wait_to_start(self) -> int | None:
        """The step to begin with: 0 on the manager's start, the fleet's step when joining a running fleet.

        Says on stderr what it waits for and on which key, once each time that changes (a user running
        the fleet by hand sees what to send)."""
        deadline = time.monotonic() + self.config.start_timeout
        said = None
        with self.inbox.condition:
            while not self._stop.is_set():
                if self.inbox.goal is not None and (self.goal is None or self.inbox.goal.goal != self.goal):
                    self.goal = self._checked_cell(self.inbox.goal.goal, "goal")
                started = self.inbox.control is not None and self.inbox.control.command == CONTROL_START
                running = self.inbox.latest and self._fleet_step() >= 0
                if self.goal is not None and (started or running):
                    return max(self.inbox.control.step if started else 0, self._fleet_step(), 0)
                waiting = [what for what, missing in ((f"a goal on {self.keys['agent']}/{self.id}/goal", self.goal is None),
                                                      (f"the start signal on {self.keys['control']}", not started)) if missing]
                if waiting != said:
                    print(f"agent {self.id}: waiting for {' and '.join(waiting)}"
                          + (f" (goal {self.goal})" if self.goal is not None else ""), file=sys.stderr, flush=True)
                    said = waiting
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise ScrimpError(f"agent {self.id}: no goal and start within {self.config.start_timeout:g} s"
                                      f" (still waiting for {' and '.join(waiting)})")
                self.inbox.condition.wait(min(remaining, 0.1))
        return None

    def _loop(self, publishers) -> None:
        step = self._wait_to_start()
        if step is None:
            return
        joining = step > 0
        if self.recorder is not None:
            self.recorder.start(step, self.cell)
        ended = "stopped"
        limit = MAX_STEP if self.config.max_steps is None else min(self.config.max_steps, MAX_STEP)
        while not self._stop.is_set() and step < limit:
            began, cpu, thread_cpu = time.monotonic(), time.process_time(), time.thread_time()
            ahead = self._fleet_step()
            if ahead > step + 1:  # fell behind the fleet: skip ahead and warm up
                step, joining = ahead, True
            self.steps_done = step
            self._take_new_goal()
            try:
                stepped = self._step(step, publishers, joining)
            except Halted as error:
                self.failure, ended = str(error), "halted"
                break
            self._say_what_peers_do()
            if not stepped:
                continue  # stopped, or the fleet went on while it held without a quorum: skip to it
            joining = False
            self.inbox.forget_before(step)
            step += 1
            self.steps_done = step
            spent = time.monotonic() - began
            self.step_seconds.append(spent)
            self.step_cpu_seconds.append(time.process_time() - cpu)
            self.step_thread_seconds.append(time.thread_time() - thread_cpu)
            if self.config.step_period > spent:
                self._stop.wait(self.config.step_period - spent)
        else:
            ended = "stopped" if self._stop.is_set() else "step limit"
        # the last state, flagged "leaving": followers and the manager see where we ended, and nobody counts on us any more
        self._send(KIND_STATE, step, self._state_payload(step, joining=False, leaving=True))
        if self.recorder is not None:
            self.recorder.end(step, self.cell, ended)

    def _say_what_peers_do(self) -> None:
        """Say once on stderr which members send two different messages for one slot, and which have sent
        nothing but malformed messages for ``MALFORMED_REPORT_AFTER`` s (a corrupt model, another version)."""
        for agent in list(self.inbox.equivocators):
            self.say(("equivocates", agent), f"member {agent} sent two different messages for one step: neither is used, its cells "
                     f"are blocked that step and the others settle without it")
        now = time.monotonic()
        for (agent, leaf), (since, reason) in list(self._malformed_since.items()):
            if now - since >= MALFORMED_REPORT_AFTER:
                self.say(("malformed", agent), f"every {leaf} of member {agent} for {now - since:.0f} s was dropped as malformed "
                         f"({reason}); is its model broken?")

    def _take_new_goal(self) -> None:
        assignment = self.inbox.goal
        if assignment is not None and assignment.goal != self.goal:
            self.goal = self._checked_cell(assignment.goal, "goal")
            self._restart_episode()

    def _state_payload(self, step: int, joining: bool, leaving: bool = False) -> bytes:
        flags = (FLAG_JOINING if joining else 0) | (FLAG_ON_GOAL if self.cell == self.goal else 0) | (FLAG_LEAVING if leaving else 0)
        return self.codec.state(State(self.id, step, self.cell, self.goal, flags, self.message, self.setup))

    # ------------------------------------------------------------------ one step
    def _wait_for_tick(self, step: int) -> bool:
        deadline = time.monotonic() + self.config.start_timeout
        with self.inbox.condition:
            while self.inbox.tick < step and not self._stop.is_set():
                if time.monotonic() > deadline:
                    self._stop.set()  # the manager is gone
                    break
                self.inbox.condition.wait(0.1)
        return not self._stop.is_set()

    def _step(self, step: int, publishers, joining: bool) -> bool:
        """One step; False when it was abandoned before settling (stopped, or the fleet went on while it
        held without a quorum), True otherwise."""
        timeout = self.config.phase_timeout
        self._send(KIND_STATE, step, self._state_payload(step, joining))
        if self.config.paced and not self._wait_for_tick(step):
            return False
        members, peers = self._peers()
        states = self._gather(KIND_STATE, step, peers, time.monotonic() + timeout)
        if len(states) + 1 < self.quorum():  # cut off from the fleet: hold, never move alone
            states = self._await_quorum(step, states)
            if states is None:
                return False
            members, peers = self._peers()
            if waiting := peers - set(states) - self.inbox.distrusted(KIND_STATE, step):
                states.update(self._gather(KIND_STATE, step, waiting, time.monotonic() + timeout))
            print(f"agent {self.id}: quorum again at step {step} ({len(states) + 1} members heard) after "
                  f"{time.monotonic() - self._isolated_since:.1f} s", file=sys.stderr, flush=True)
        self._isolated_since = None
        distrusted = self.inbox.distrusted(KIND_STATE, step) & peers  # two different states: unknown, like a missing member
        complete = set(states) | distrusted >= peers and not self._stop.is_set()
        for agent in set(self.blocked) & set(states):
            del self.blocked[agent]
        for agent in [a for a, s in states.items() if s.flags & FLAG_LEAVING]:
            self.blocked[agent] = {states.pop(agent).cell}  # it has stopped for good there: a blocked cell, not a teammate
        with self.inbox.condition:
            refused = dict(self.refused)
        missing = {a: self.blocked.get(a, set()) for a in members - set(states) - set(refused)}
        missing.update({a: {cell} for a, cell in refused.items()})

        team = self._team(states, missing)
        if team is None:  # inconsistent reports (two agents in one cell): nothing is safe but staying
            self.held["inconsistent states"] += 1
            team = self._team({}, {**missing, **{a: {s.cell} for a, s in states.items()}})
            complete = False
        ids, cells, goals, messages, mask, me = team
        forward = self.planner.forward(ids, cells, goals, messages, self.h, self.c, self.histories, np.array([me]), step, comm_mask=mask)
        if not (np.isfinite(forward.policies).all() and np.isfinite(forward.values).all() and np.isfinite(forward.message).all()):
            raise Halted(f"its model's outputs are not finite at step {step} (policy {forward.policies[0].tolist()}, value "
                           f"{float(forward.values[0])}): stopped, holding cell {self.cell}")
        proposed = STAY if joining else int(forward.proposed[0])
        self.counter = next_counters(self.counter, np.array([self.cell == self.goal]))
        priority = float(self.planner.own_priorities(cells[me : me + 1], goals[me : me + 1], forward.values, self.counter, self.waits)[0])
        buffer_cells = self.buffer.positions[0, : self.buffer.sizes[0]].astype(np.int64)
        self._send(
            KIND_PROPOSAL, step,
            self.codec.proposal(
                Proposal(self.id, step, proposed, float(forward.values[0]), forward.policies[0], forward.h_next[0], forward.c_next[0], forward.fused[0], buffer_cells,
                         priority, self.settling)
            ),
        )
        real = {int(a) for a in ids if a < GHOST_BASE and a != self.id}
        proposals = self._gather(KIND_PROPOSAL, step, real, time.monotonic() + timeout)
        complete &= set(proposals) | self.inbox.distrusted(KIND_PROPOSAL, step) >= real  # an equivocator's row stays put

        settled, team_buffer = self._settle(ids, cells, goals, me, proposed, forward, buffer_cells, proposals, step, priority)
        self.waits = next_waits(self.waits, settled.tie_break.outcome[me : me + 1])
        target = tuple(int(v) for v in settled.targets[me])
        if not complete:
            if target != self.cell:
                self.held["missing messages"] += 1
            target = self.cell
        elif target != self.cell and rotation_cycles(self.grid, cells, settled.actions)[me]:
            target = self.cell
            self.held["rotation"] += 1
        self._send(KIND_COMMIT, step, self.codec.commit(Commit(self.id, step, target)))
        commits = self._gather(KIND_COMMIT, step, real, time.monotonic() + timeout)
        unknown = self.inbox.distrusted(KIND_COMMIT, step) & real  # two different commits: it may enter any cell around it
        for agent, commit in commits.items():
            self.blocked[agent] = {states[agent].cell, commit.target} if agent in states else {commit.target}
        suspect = set()
        for agent in set(states) - set(commits):  # it may have entered any neighbouring cell
            cell = np.array(states[agent].cell)
            around = cell + ACTION_DELTAS
            around = around[~self.grid.blocked_near(around)]
            self.blocked[agent] = {tuple(int(v) for v in c) for c in around}
            if agent in unknown:
                suspect |= self.blocked[agent]
        heard_all = complete and set(commits) | unknown == real
        if target != self.cell and not self._may_enter(target, step, states, commits, heard_all, ghosts=cells[len(real) + 1 :], suspect=suspect):
            target = self.cell
        self._advance(target, step, settled, team_buffer, me, forward)
        return True

    def _team(self, states: dict[int, State], missing: dict[int, set]):
        """The team arrays (sorted ids, then the blocked cells as stayers) and this agent's row."""
        ids = sorted([self.id, *states])
        cells = {self.id: self.cell, **{a: s.cell for a, s in states.items()}}
        goals = {self.id: self.goal, **{a: s.goal for a, s in states.items()}}
        if len(set(cells.values())) != len(cells):
            return None
        info = self.planner.model.info
        messages = {self.id: self.message, **{a: s.message for a, s in states.items()}}
        occupied = set(cells.values())
        ghosts = sorted({cell for blocked in (*missing.values(), *self.blocked.values()) for cell in blocked} - occupied)
        all_ids = np.array(ids + [GHOST_BASE + k for k in range(len(ghosts))], dtype=np.int64)
        all_cells = np.array([cells[a] for a in ids] + ghosts, dtype=np.int64).reshape(-1, 2)
        all_goals = np.array([goals[a] for a in ids] + ghosts, dtype=np.int64).reshape(-1, 2)
        all_messages = np.zeros((len(all_ids), info.message_size), dtype=np.float32)
        all_messages[: len(ids)] = np.stack([messages[a] for a in ids])
        mask = self.planner._comm_mask(all_cells)
        mask[len(ids) :, :] = False  # blocked cells take no part in communication
        mask[:, len(ids) :] = False
        mask[np.arange(len(all_ids)), np.arange(len(all_ids))] = True
        return all_ids, all_cells, all_goals, all_messages, mask, ids.index(self.id)

    def _settle(self, ids, cells, goals, me, proposed, forward, buffer_cells, proposals, step, priority):
        n, info = len(ids), self.planner.model.info
        team = Team(
            proposed=np.zeros(n, np.int64),
            policies=np.zeros((n, 5)),
            values=np.zeros(n),
            h_next=np.zeros((n, info.lstm_size), np.float32),
            c_next=np.zeros((n, info.lstm_size), np.float32),
            fused=np.zeros((n, info.message_size), np.float32),
            buffer=EpisodicBuffer(n),
            priorities=np.zeros(n),
            swappers=self.planner.swappers(np.zeros(n)),  # (the shield: every agent; an agent knows no other's waits)
        )
        team.policies[:, STAY] = 1.0
        team.buffer.reset(cells)
        rows = {self.id: (proposed, forward.policies[0], forward.values[0], forward.h_next[0], forward.c_next[0], forward.fused[0], buffer_cells, priority)}
        for agent, p in proposals.items():
            rows[agent] = (p.action, p.policy.astype(np.float64), p.value, p.h, p.c, p.fused, p.buffer, p.priority)
        for k, agent in enumerate(ids.tolist()):
            if agent not in rows:
                continue  # a blocked cell, or a member whose proposal is missing: it stays (all on "stay": never pushed)
            action, policy, value, h, c, fused, buffer, priority = rows[agent]
            team.proposed[k], team.policies[k], team.values[k], team.priorities[k] = action, policy, value, priority
            if h is not None:  # the recurrent state and buffer travel only in a fleet settling by value (the only reader)
                team.h_next[k], team.c_next[k], team.fused[k] = h, c, fused
                team.buffer.positions[k, : len(buffer)] = buffer
                team.buffer.sizes[k] = len(buffer)
        return self.planner.settle(ids, cells, goals, team, step, rows=np.array([me])), team.buffer

    def _may_enter(self, target, step, states, commits, complete, ghosts, suspect=frozenset()) -> bool:
        """The entry rule: every commit heard, nobody else claims the cell, and whoever held it has left."""
        if not complete:
            self.held["missing commits"] += 1
            return False
        if any(tuple(g) == target for g in ghosts.tolist()):
            self.held["blocked cell"] += 1
            return False
        if target in suspect:
            self.held["equivocating neighbour"] += 1
            return False
        if any(c.target == target for a, c in commits.items()):
            self.held["claimed by another"] += 1
            return False
        ahead = [a for a, s in states.items() if s.cell == target]
        if not ahead:
            return True
        leader = ahead[0]
        if commits[leader].target == target:
            self.held["leader stays"] += 1
            return False
        # wait for the leader's next state: it shows where the leader went
        deadline = time.monotonic() + self.config.follow_timeout
        seen = self._gather(KIND_STATE, step + 1, {leader}, deadline, count_silence=False)
        if leader in seen and seen[leader].cell != target:
            return True
        self.held["leader did not leave"] += 1
        return False

    def _advance(self, target: tuple[int, int], step: int, settled, team_buffer: EpisodicBuffer, me: int, forward) -> None:
        """Move (or stay) and carry the recurrent state, the buffer and the histories to the next step."""
        self.h, self.c = forward.h_next, forward.c_next
        self.message = forward.message[0].astype(np.float32)
        if target == tuple(int(v) for v in settled.targets[me]):  # as settled: what Planner.step stores
            self.histories = [settled.reward_ex, settled.reward_in, settled.buffer_distance, settled.executed[me : me + 1]]  # settle's rows: [me]
            self.buffer.positions[0], self.buffer.sizes[0] = team_buffer.positions[me], team_buffer.sizes[me]
        else:  # held back: the outcome of staying, by the same reward and buffer rules
            stay = np.array([STAY])
            on_goal = np.array([self.cell == self.goal])
            reward_ex = extrinsic_rewards(self.planner.rewards, stay, np.array([False]), on_goal, np.zeros(1))
            draws = keyed_uniforms(2, self.planner.seed, int(Stream.EPISODIC_BUFFER), np.array([self.id]), step)
            reward_in, nearest = self.buffer.step(np.array([self.cell]), on_goal, self.buffer.draw_thresholds(draws[:, 0]), draws[:, 1])
            if self.planner.intrinsic_weight == 0:
                reward_in = np.zeros(1)
            self.histories = [reward_ex.astype(np.float32), reward_in.astype(np.float32), nearest.astype(np.float32), stay]
        if target != self.cell:
            self.moves += 1
            if self.recorder is not None:
                self.recorder.move(step, self.cell, target)  # written (and flushed) before anybody hears it has left
        self.cell = target


__all__ = ["Agent", "AgentConfig", "AgentReport", "DuplicateAgentError", "EXIT_HALTED", "Halted", "ZenohOptions", "zenoh_error_text"]
