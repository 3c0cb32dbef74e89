"""The wire format of a SCRIMP fleet over Zenoh: key expressions and binary messages (no zenoh here).

Key expressions (the public interface; ``<fleet>`` is the fleet's name, ``<id>`` an agent id):

| key | who puts | what |
|---|---|---|
| ``scrimp/<fleet>/alive/<id>/<zid>`` | each agent (liveliness token) | membership; ``<zid>`` is its Zenoh session id |
| ``scrimp/<fleet>/agent/<id>/state`` | agent ``<id>``, each step | ``State``: step, cell, goal, flags, setup (settling, map, model, seed), the message of the previous step |
| ``scrimp/<fleet>/agent/<id>/proposal`` | agent ``<id>``, each step | ``Proposal``: proposed action, settling mode, value, shield priority, policy; in a fleet settling by value also the recurrent state, fused message and episodic buffer |
| ``scrimp/<fleet>/agent/<id>/commit`` | agent ``<id>``, each step | ``Commit``: the cell it will enter (its own when it stays) |
| ``scrimp/<fleet>/request/<id>/<asker>`` | agent ``<asker>``, when a phase waits for ``<id>`` | ``Request``: the kind and step of ``<id>``'s message it misses; ``<id>`` publishes it again |
| ``scrimp/<fleet>/agent/<id>/goal`` | the fleet's manager | ``GoalAssignment``: a new goal (any time), with the manager's epoch and sequence number |
| ``scrimp/<fleet>/control`` | the fleet's manager | ``Control``: start, stop, or (paced fleets) the step that may begin |

Every message starts with the same 16-byte header, little-endian:
``magic b"SC" | version u8 | kind u8 | fleet tag u32 (CRC-32 of the fleet name) | agent id u32 | step i32``,
followed by a body of a fixed size for its kind (a proposal of a fleet settling by value ends with
its buffer, ``u16`` count then ``count`` cells). ``decode`` checks all of it (size, magic, version, kind, fleet, the agent id of
the key, finite numbers, cells on the map) and raises ``ProtocolError`` with a short reason that the
agent counts; it never trusts a field it has not checked.
"""

from __future__ import annotations

import math
import struct
import zlib
from dataclasses import dataclass

import numpy as np

from ..errors import ScrimpError

VERSION = 5  # 2: the proposal carries the agent's priority for the collision shield; 3: requests for lost messages;
# 4: the proposal says its settling mode and carries the recurrent state and buffer only when that is value;
# 5: the state carries the sender's setup (settling, map, model, seed), a goal its manager's epoch, flag 4 "leaving"
SETTLING_MODES = ("pibt", "value", "random", "stop", "lacam")  # a proposal's settling byte is the index here (Planner's SETTLE_MODES)
MAGIC = b"SC"
MAX_PAYLOAD = 65536
MAX_STEP = 2**31 - 2  # the header's step is an i32: the last step an agent takes, so that its last State still fits
HEADER = struct.Struct("<2sBBIIi")
KIND_STATE, KIND_PROPOSAL, KIND_COMMIT, KIND_GOAL, KIND_CONTROL, KIND_REQUEST = 1, 2, 3, 4, 5, 6
STEP_KINDS = (KIND_STATE, KIND_PROPOSAL, KIND_COMMIT)  # the messages of a step's three phases, in order
FLAG_JOINING, FLAG_ON_GOAL, FLAG_LEAVING = 1, 2, 4
CONTROL_START, CONTROL_STOP, CONTROL_TICK = 1, 2, 3
_STATE = struct.Struct("<hhhhBBIII")  # cell, goal, flags, then the setup: settling, map, model, seed
_PROPOSAL = struct.Struct("<BBdd")  # action, settling, value, priority
_POLICY = struct.Struct("<5d")
_CELL = struct.Struct("<hh")
_GOAL = struct.Struct("<hhQ")  # goal, the manager's epoch
_CONTROL = struct.Struct("<B")
_COUNT = struct.Struct("<H")
_REQUEST = struct.Struct("<BIB")


class ProtocolError(ScrimpError):
    """A message that is dropped; ``reason`` is the counter it goes to."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


def fleet_tag(fleet: str) -> int:
    return zlib.crc32(fleet.encode()) & 0xFFFFFFFF


GHOST_BASE = 1 << 30  # agent ids are below this; the agents' team arrays give blocked cells the ids from here on


def validate_agent_id(agent_id) -> int:
    if isinstance(agent_id, bool) or not isinstance(agent_id, int) or not 0 <= agent_id < GHOST_BASE:
        raise ScrimpError(f"agent id must be an integer in 0..{GHOST_BASE - 1}, got {agent_id!r}")
    return agent_id


def validate_fleet_name(fleet: str) -> str:
    if not isinstance(fleet, str) or not fleet or not all(ch.isalnum() or ch in "-_" for ch in fleet):
        raise ScrimpError(f"fleet name must be non-empty letters, digits, '-' or '_', got {fleet!r}")
    return fleet


def keys(fleet: str) -> dict[str, str]:
    base = f"scrimp/{validate_fleet_name(fleet)}"
    return {
        "alive": f"{base}/alive",
        "agent": f"{base}/agent",
        "control": f"{base}/control",
        "agents_all": f"{base}/agent/*/*",
        "request": f"{base}/request",
        "alive_all": f"{base}/alive/**",
    }


@dataclass(frozen=True)
class Setup:
    """What every member of a fleet must share to settle alike, as it travels in each ``State``: the
    settling mode (its index in ``SETTLING_MODES``) and CRC-32s of the map, the model package and the seed
    (``fingerprint``). A member whose setup differs is refused, never admitted."""

    settling: int
    map: int
    model: int
    seed: int

    def differences(self, other: Setup) -> list[str]:
        """The names of the parts that differ from ``other`` (empty when they agree)."""
        return [name for name in ("settling", "map", "model", "seed") if getattr(self, name) != getattr(other, name)]


NO_SETUP = Setup(0, 0, 0, 0)


def fingerprint(settling: str, grid_obstacles: np.ndarray, model_files: list[bytes], seed: int) -> Setup:
    """The ``Setup`` of an agent: its settling mode, and CRC-32s of its map (shape and obstacles), its model
    package (the bytes of its files, in the order given) and its seed (decimal ASCII)."""
    if settling not in SETTLING_MODES:
        raise ScrimpError(f"settling must be one of {', '.join(SETTLING_MODES)}, got {settling!r}")
    obstacles = np.ascontiguousarray(grid_obstacles, dtype=np.uint8)
    map_crc = zlib.crc32(obstacles.tobytes(), zlib.crc32(struct.pack("<II", *obstacles.shape)))
    model_crc = 0
    for data in model_files:
        model_crc = zlib.crc32(data, model_crc)
    return Setup(SETTLING_MODES.index(settling), map_crc & 0xFFFFFFFF, model_crc & 0xFFFFFFFF, zlib.crc32(str(int(seed)).encode()) & 0xFFFFFFFF)


@dataclass
class State:
    agent: int
    step: int
    cell: tuple[int, int]
    goal: tuple[int, int]
    flags: int
    message: np.ndarray  # (M,) float32
    setup: Setup = NO_SETUP  # the sender's settling, map, model and seed (fingerprint)


@dataclass
class Proposal:
    """What one agent proposes for a step. Only the value tie-breaking reads the other agents' recurrent
    state, fused message and buffer (it values their hypothetical next observations), so a proposal
    carries them when ``settling`` is ``"value"`` and they are None otherwise."""

    agent: int
    step: int
    action: int
    value: float
    policy: np.ndarray  # (5,) float64 (exact: every agent settles with the same numbers)
    h: np.ndarray | None  # (H,)
    c: np.ndarray | None  # (H,)
    fused: np.ndarray | None  # (M,)
    buffer: np.ndarray | None  # (B, 2) int cells, in slot order
    priority: float = 0.0  # the agent's own priority this step (the collision shield's order: Planner.own_priorities)
    settling: str = "value"  # the sender's settling mode (SETTLING_MODES; every agent of a fleet must share it)


@dataclass
class Commit:
    agent: int
    step: int
    target: tuple[int, int]


@dataclass
class Request:
    """Agent ``agent`` waits for the ``kind`` message of ``step`` from agent ``wanted``, which
    publishes it again (the same bytes) if it has sent it."""

    agent: int
    step: int
    kind: int  # KIND_STATE, KIND_PROPOSAL or KIND_COMMIT
    wanted: int
    lost: bool = False  # the asker has a later message of ``wanted``: this one was lost, not slow


@dataclass
class GoalAssignment:
    agent: int
    step: int  # the manager's sequence number of this assignment (from 1 in each epoch)
    goal: tuple[int, int]
    epoch: int = 0  # the manager's epoch (u64: its wall-clock start in ms): a restarted manager's goals come after the last one's

    @property
    def order(self) -> tuple[int, int]:
        """Assignments are taken in this order: a later epoch first, then a larger sequence number."""
        return self.epoch, self.step


@dataclass
class Control:
    agent: int  # 0 (unused)
    step: int
    command: int


class Codec:
    """Encode and decode the fleet's messages for one fleet, map and model size.

    ``settling`` (an agent's codec: its own settling mode) refuses the proposals of another mode as
    ``settling``: agents that settle differently never reach the same joint move. None (the manager's)
    decodes proposals of every mode."""

    def __init__(self, fleet: str, height: int, width: int, lstm_size: int, message_size: int, buffer_capacity: int,
                 settling: str | None = None) -> None:
        self.fleet = validate_fleet_name(fleet)
        self.tag = fleet_tag(fleet)
        self.height, self.width = height, width
        self.lstm_size, self.message_size, self.buffer_capacity = lstm_size, message_size, buffer_capacity
        if settling is not None and settling not in SETTLING_MODES:
            raise ScrimpError(f"settling must be one of {', '.join(SETTLING_MODES)}, got {settling!r}")
        self.settling = settling
        self._bounds = np.array([height, width])

    # ------------------------------------------------------------------ encoding
    def _header(self, kind: int, agent: int, step: int) -> bytes:
        return HEADER.pack(MAGIC, VERSION, kind, self.tag, agent, step)

    def state(self, message: State) -> bytes:
        setup = message.setup
        body = _STATE.pack(*message.cell, *message.goal, message.flags, setup.settling, setup.map, setup.model, setup.seed)
        return self._header(KIND_STATE, message.agent, message.step) + body + _floats(message.message, self.message_size)

    def proposal(self, message: Proposal) -> bytes:
        if message.settling not in SETTLING_MODES:
            raise ScrimpError(f"a proposal's settling must be one of {', '.join(SETTLING_MODES)}, got {message.settling!r}")
        parts = [
            self._header(KIND_PROPOSAL, message.agent, message.step),
            _PROPOSAL.pack(message.action, SETTLING_MODES.index(message.settling), message.value, message.priority),
            np.asarray(message.policy, dtype="<f8").reshape(5).tobytes(),
        ]
        if message.settling == "value":  # the state the value tie-breaking values the others' hypotheses with
            if any(part is None for part in (message.h, message.c, message.fused, message.buffer)):
                raise ScrimpError("a proposal settling by value carries h, c, fused and buffer; one of them is None")
            buffer = np.asarray(message.buffer, dtype=np.int16).reshape(-1, 2)
            parts += [
                _floats(message.h, self.lstm_size),
                _floats(message.c, self.lstm_size),
                _floats(message.fused, self.message_size),
                _COUNT.pack(len(buffer)),
                buffer.astype("<i2").tobytes(),
            ]
        return b"".join(parts)

    def commit(self, message: Commit) -> bytes:
        return self._header(KIND_COMMIT, message.agent, message.step) + _CELL.pack(*message.target)

    def goal(self, message: GoalAssignment) -> bytes:
        return self._header(KIND_GOAL, message.agent, message.step) + _GOAL.pack(*message.goal, message.epoch)

    def control(self, message: Control) -> bytes:
        return self._header(KIND_CONTROL, 0, message.step) + _CONTROL.pack(message.command)

    def request(self, message: Request) -> bytes:
        if message.kind not in STEP_KINDS:
            raise ScrimpError(f"a request is for a state, proposal or commit, got kind {message.kind}")
        return self._header(KIND_REQUEST, message.agent, message.step) + _REQUEST.pack(message.kind, message.wanted, int(message.lost))

    # ------------------------------------------------------------------ decoding
    def decode(self, payload: bytes, key_agent: int | None = None):
        """The message in ``payload``, checked; ``key_agent`` is the agent id of the key it came on."""
        if len(payload) > MAX_PAYLOAD:
            raise ProtocolError("oversized", f"{len(payload)} bytes")
        if len(payload) < HEADER.size:
            raise ProtocolError("malformed", "shorter than the header")
        magic, version, kind, tag, agent, step = HEADER.unpack_from(payload)
        if magic != MAGIC:
            raise ProtocolError("malformed", "bad magic")
        if version != VERSION:
            raise ProtocolError("version", f"version {version}, expected {VERSION}")
        if tag != self.tag:
            raise ProtocolError("foreign", "another fleet's message")
        if key_agent is not None and agent != key_agent:
            raise ProtocolError("foreign", f"agent {agent} on agent {key_agent}'s key")
        body = memoryview(payload)[HEADER.size :]
        if kind == KIND_STATE:
            return self._decode_state(agent, step, body)
        if kind == KIND_PROPOSAL:
            return self._decode_proposal(agent, step, body)
        if kind == KIND_COMMIT:
            _expect(body, _CELL.size)
            return Commit(agent, step, self._cell(_CELL.unpack_from(body), "target"))
        if kind == KIND_GOAL:
            _expect(body, _GOAL.size)
            row, col, epoch = _GOAL.unpack_from(body)
            return GoalAssignment(agent, step, self._cell((row, col), "goal"), int(epoch))
        if kind == KIND_CONTROL:
            _expect(body, _CONTROL.size)
            (command,) = _CONTROL.unpack_from(body)
            if command not in (CONTROL_START, CONTROL_STOP, CONTROL_TICK):
                raise ProtocolError("malformed", f"unknown control command {command}")
            if not 0 <= step <= MAX_STEP:
                raise ProtocolError("malformed", f"control for step {step} (0..{MAX_STEP})")
            return Control(agent, step, command)
        if kind == KIND_REQUEST:
            _expect(body, _REQUEST.size)
            wanted_kind, wanted, lost = _REQUEST.unpack_from(body)
            if wanted_kind not in STEP_KINDS or lost > 1:
                raise ProtocolError("malformed", f"request for kind {wanted_kind} (lost flag {lost})")
            return Request(agent, step, int(wanted_kind), int(wanted), bool(lost))
        raise ProtocolError("malformed", f"unknown kind {kind}")

    def _decode_state(self, agent: int, step: int, body: memoryview) -> State:
        _expect(body, _STATE.size + 4 * self.message_size)
        row, col, goal_row, goal_col, flags, settling, map_crc, model_crc, seed_crc = _STATE.unpack_from(body)
        if settling >= len(SETTLING_MODES):
            raise ProtocolError("malformed", f"unknown settling mode {settling}")
        message = _read_floats(body, _STATE.size, self.message_size)
        return State(agent, step, self._cell((row, col), "cell"), self._cell((goal_row, goal_col), "goal"), flags, message,
                     Setup(settling, map_crc, model_crc, seed_crc))

    def _decode_proposal(self, agent: int, step: int, body: memoryview) -> Proposal:
        short = _PROPOSAL.size + _POLICY.size  # every mode's part; a fleet settling by value appends the state
        if len(body) < short:
            raise ProtocolError("malformed", "proposal too short")
        action, settling, value, priority = _PROPOSAL.unpack_from(body)
        if settling >= len(SETTLING_MODES):
            raise ProtocolError("malformed", f"unknown settling mode {settling}")
        mode = SETTLING_MODES[settling]
        if self.settling is not None and mode != self.settling:
            raise ProtocolError("settling", f"agent {agent} settles by {mode}, this agent by {self.settling}")
        if action > 4 or not math.isfinite(value) or not math.isfinite(priority):
            raise ProtocolError("malformed", "action, value or priority out of range")
        probabilities = _POLICY.unpack_from(body, _PROPOSAL.size)
        if not all(map(math.isfinite, probabilities)):
            raise ProtocolError("malformed", "non-finite policy")
        if min(probabilities) < 0 or abs(sum(probabilities) - 1.0) > 1e-3:
            raise ProtocolError("malformed", "policy is not a distribution")
        policy = np.array(probabilities)
        if mode != "value":
            _expect(body, short)
            return Proposal(agent, step, int(action), float(value), policy, None, None, None, None, float(priority), mode)
        fixed = short + 4 * (2 * self.lstm_size + self.message_size)
        if len(body) < fixed + _COUNT.size:
            raise ProtocolError("malformed", "proposal too short")
        (count,) = _COUNT.unpack_from(body, fixed)
        if not 1 <= count <= self.buffer_capacity:
            raise ProtocolError("malformed", f"buffer of {count} cells (1..{self.buffer_capacity})")
        _expect(body, fixed + _COUNT.size + 4 * count)
        h, c, fused = np.split(_read_floats(body, short, 2 * self.lstm_size + self.message_size), (self.lstm_size, 2 * self.lstm_size))
        cells = np.frombuffer(body, dtype="<i2", count=2 * count, offset=fixed + _COUNT.size).reshape(count, 2).astype(np.int64)
        if cells.min() < 0 or (cells >= self._bounds).any():
            raise ProtocolError("malformed", "buffer cell off the map")
        return Proposal(agent, step, int(action), float(value), policy, h, c, fused, cells, float(priority), mode)

    def _cell(self, cell: tuple[int, int], what: str) -> tuple[int, int]:
        row, col = int(cell[0]), int(cell[1])
        if not (0 <= row < self.height and 0 <= col < self.width):
            raise ProtocolError("malformed", f"{what} {(row, col)} off the {self.height}x{self.width} map")
        return row, col


def _floats(values: np.ndarray, size: int) -> bytes:
    array = np.asarray(values, dtype="<f4").reshape(-1)
    if array.shape != (size,):
        raise ScrimpError(f"expected {size} floats, got {array.shape}")
    return array.tobytes()


def _read_floats(body: memoryview, offset: int, count: int) -> np.ndarray:
    array = np.frombuffer(body, dtype="<f4", count=count, offset=offset).astype(np.float32)
    if not np.isfinite(array).all():
        raise ProtocolError("malformed", "non-finite numbers")
    return array


def _expect(body: memoryview, size: int) -> None:
    if len(body) != size:
        raise ProtocolError("malformed", f"body of {len(body)} bytes, expected {size}")


def agent_of_key(key: str, prefix: str) -> tuple[int, str] | None:
    """``(agent id, leaf)`` of ``<prefix>/<id>/<leaf>``, or None when the key is not of that shape.

    Agent keys (``<prefix>`` = ``scrimp/<fleet>/agent``, leaf the message) and liveliness tokens
    (``<prefix>`` = ``scrimp/<fleet>/alive``, leaf the session id) have this shape.
    """
    if not key.startswith(prefix + "/"):
        return None
    parts = key[len(prefix) + 1 :].split("/")
    digits = parts[0]
    # ASCII decimal in canonical form ("7", not "07" or a Unicode digit), below GHOST_BASE
    if len(parts) != 2 or not (digits.isascii() and digits.isdigit()) or len(digits) > 10 or digits != str(int(digits)):
        return None
    agent = int(digits)
    return (agent, parts[1]) if agent < GHOST_BASE else None
