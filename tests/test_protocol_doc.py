"""docs/protocol.md against the code: the byte layouts, sizes, key expressions, constants, drop and hold
reasons, the worked example and the test vectors it states (the tables are found by their HTML markers)."""

from __future__ import annotations

import ast
import dataclasses
import json
import re
from pathlib import Path

import numpy as np
import pytest

from scrimp_runtime.fleet import agent as agent_module
from scrimp_runtime.fleet import protocol
from scrimp_runtime.fleet.access import FleetCredentials
from scrimp_runtime.fleet.agent import AgentConfig, ZenohOptions
from scrimp_runtime.fleet.protocol import (
    CONTROL_TICK,
    FLAG_ON_GOAL,
    HEADER,
    KIND_COMMIT,
    KIND_CONTROL,
    KIND_GOAL,
    KIND_PROPOSAL,
    KIND_REQUEST,
    KIND_STATE,
    SETTLING_MODES,
    Codec,
    Commit,
    Control,
    GoalAssignment,
    Proposal,
    Request,
    Setup,
    State,
    fingerprint,
    keys,
)
from scrimp_runtime.planning import pibt
from scrimp_runtime.planning.model import bundled_model_path
from scrimp_runtime.world import distance
from scrimp_runtime.world.episodic_buffer import EpisodicBufferConfig
from scrimp_runtime.world.grid import GridMap
from scrimp_runtime.world.keyed_random import Stream, keyed_hash, keyed_uniform, keyed_uniforms, sequence_key

ROOT = Path(__file__).resolve().parents[1]
DOC = (ROOT / "docs" / "protocol.md").read_text()
FLEET, ZID = "docfleet", "0a1b2c3d"
_META = json.loads((bundled_model_path() / "model.json").read_text())["metadata"]
BUNDLED_H, BUNDLED_M = int(_META["scrimp.lstm_size"]), int(_META["scrimp.message_size"])
CAPACITY = EpisodicBufferConfig().capacity
CODECS = {  # a small one, so that an offset that is right only for the bundled sizes fails, and the bundled one
    "small": Codec(FLEET, 10, 12, lstm_size=4, message_size=3, buffer_capacity=8),
    "bundled": Codec(FLEET, 21, 42, BUNDLED_H, BUNDLED_M, CAPACITY),
}
TYPES = {"u8": "<u1", "i16": "<i2", "u16": "<u2", "u32": "<u4", "i32": "<i4", "u64": "<u8", "f32": "<f4", "f64": "<f8"}


# ---------------------------------------------------------------------------- reading the doc
def _cells(line: str) -> list[str]:
    return [cell.strip() for cell in line.strip().strip("|").split("|")]


def _plain(cell: str) -> str:
    return cell.strip().strip("`")


def after(marker: str) -> str:
    parts = DOC.split(f"<!-- {marker} -->", 1)
    assert len(parts) == 2, f"docs/protocol.md has no <!-- {marker} --> marker"
    return parts[1].lstrip("\n")


def table(marker: str) -> list[dict[str, str]]:
    """The markdown table right after ``<!-- marker -->``, one ``{column: cell}`` per row."""
    lines = []
    for line in after(marker).splitlines():
        if not line.startswith("|"):
            break
        lines.append(line)
    assert len(lines) >= 3, f"no table after <!-- {marker} -->"
    header = _cells(lines[0])
    return [dict(zip(header, _cells(line))) for line in lines[2:]]


def block(marker: str) -> str:
    """The fenced code block right after ``<!-- marker -->``."""
    match = re.match(r"```\w*\n(.*?)\n```", after(marker), re.S)
    assert match, f"no code block after <!-- {marker} -->"
    return match.group(1)


def evaluate(expression: str, H: int = 0, M: int = 0, B: int = 0) -> int:
    """An offset or size of the doc: integers, H, M, B, ``+`` and implicit products (``73 + 8H + 4M``)."""
    text = _plain(expression)
    assert re.fullmatch(r"[\d\sHMB+]+", text), f"not an offset expression: {expression!r}"
    return int(eval(re.sub(r"(\d)\s*([HMB])", r"\1*\2", text), {"__builtins__": {}}, {"H": H, "M": M, "B": B}))


def resolve(message, path: str):
    """``cell[0]``, ``message[2:]``, ``flags``: that part of a decoded message."""
    match = re.fullmatch(r"([\w.]+)(?:\[(\d*)(:?)\])?", path)
    assert match, f"not a field path: {path!r}"
    value = message
    for name in match.group(1).split("."):
        value = getattr(value, name)
    if match.group(3):
        return np.asarray(value)[int(match.group(2) or 0):]
    if match.group(2):
        return value[int(match.group(2))]
    return value


# ---------------------------------------------------------------------------- layouts and sizes
def samples(codec: Codec, buffer_cells: int = 3) -> dict[str, tuple[int, object, bytes]]:
    """One message of each kind with distinct, non-zero values: ``marker -> (kind, message, payload)``."""
    H, M = codec.lstm_size, codec.message_size
    state = State(3, 7, (1, 2), (9, 8), FLAG_ON_GOAL, (np.arange(M) * 0.5 - 1).astype(np.float32), Setup(2, 0xDEADBEEF, 0x01234567, 0x89ABCDEF))
    proposal = Proposal(3, 7, 4, -0.25, np.array([0.1, 0.2, 0.3, 0.15, 0.25]), np.arange(H, dtype=np.float32) + 1,
                        -np.arange(H, dtype=np.float32) - 2, np.arange(M, dtype=np.float32) + 0.5,
                        np.array([[1 + k % 5, 2 + k % 7] for k in range(buffer_cells)]), priority=12.625, settling="value")
    shield = Proposal(3, 7, 2, 0.75, np.array([0.05, 0.6, 0.1, 0.15, 0.1]), None, None, None, None, priority=-3.5, settling="pibt")
    commit, goal = Commit(3, 7, (5, 6)), GoalAssignment(3, 9, (7, 1), 1_766_000_000_123)
    control, request = Control(0, 4, CONTROL_TICK), Request(3, 7, KIND_PROPOSAL, 5, lost=True)
    return {
        "state": (KIND_STATE, state, codec.state(state)),
        "proposal": (KIND_PROPOSAL, shield, codec.proposal(shield)),
        "proposal-value": (KIND_PROPOSAL, proposal, codec.proposal(proposal)),
        "commit": (KIND_COMMIT, commit, codec.commit(commit)),
        "goal": (KIND_GOAL, goal, codec.goal(goal)),
        "control": (KIND_CONTROL, control, codec.control(control)),
        "request": (KIND_REQUEST, request, codec.request(request)),
    }


def read(payload: bytes, row: dict[str, str], H: int, M: int, B: int):
    """The value at the row's offset, read as the row's type; checks that the size column agrees."""
    offset, size = evaluate(row["offset"], H, M, B), evaluate(row["size"], H, M, B)
    kind = _plain(row["type"])
    match = re.fullmatch(r"(\w+)(?:\[([^\]]+)\])?", kind)
    assert match, f"unknown type {kind!r}"
    base, dims = match.group(1), [evaluate(d, H, M, B) for d in (match.group(2) or "1").split(",")]
    if base == "char":
        assert size == dims[0]
        return payload[offset : offset + size]
    dtype = np.dtype(TYPES[base])
    count = int(np.prod(dims))
    assert size == dtype.itemsize * count, f"{row['field']}: size {row['size']} is not {count} x {base}"
    values = np.frombuffer(payload, dtype=dtype, count=count, offset=offset)
    return values[0] if match.group(2) is None else values.reshape(dims if len(dims) > 1 else (count,))


def expected_body_value(message, field: str):
    if field == "count":
        return len(message.buffer)
    if field == "settling":
        return SETTLING_MODES.index(message.settling)
    return resolve(message, field)


@pytest.mark.parametrize("codec_name", list(CODECS))
def test_the_header_table_is_where_the_code_puts_each_field(codec_name):
    codec = CODECS[codec_name]
    rows = table("layout: header")
    assert [_plain(r["field"]) for r in rows] == ["magic", "version", "kind", "tag", "agent", "step"]
    assert evaluate(rows[-1]["offset"]) + evaluate(rows[-1]["size"]) == HEADER.size
    for name, (kind, message, payload) in samples(codec).items():
        expected = {"magic": protocol.MAGIC, "version": protocol.VERSION, "kind": kind, "tag": codec.tag,
                    "agent": message.agent if kind != KIND_CONTROL else 0, "step": message.step}
        for row in rows:
            field = _plain(row["field"])
            assert read(payload, row, 0, 0, 0) == expected[field], f"{name}: header field {field}"
            assert evaluate(row["bundled"]) == evaluate(row["offset"])


@pytest.mark.parametrize("codec_name", list(CODECS))
@pytest.mark.parametrize("name", ["state", "proposal", "proposal-value", "commit", "goal", "control", "request"])
def test_each_body_table_matches_the_encoded_bytes(codec_name, name):
    """Each table in turn from the header on (a proposal settling by value: the proposal's, then the state's)."""
    codec = CODECS[codec_name]
    kind, message, payload = samples(codec)[name]
    rows = table("layout: proposal") + table("layout: proposal-state") if name == "proposal-value" else table(f"layout: {name}")
    H, M = codec.lstm_size, codec.message_size
    B = len(message.buffer) if name == "proposal-value" else 0
    position = HEADER.size
    for row in rows:
        field = _plain(row["field"])
        assert evaluate(row["offset"], H, M, B) == position, f"{name}.{field}: the rows must follow each other"
        assert evaluate(row["bundled"]) == evaluate(row["offset"], BUNDLED_H, BUNDLED_M, B), f"{name}.{field}: bundled offset"
        value = read(payload, row, H, M, B)
        assert np.array_equal(np.asarray(value), np.asarray(expected_body_value(message, field))), f"{name}.{field}"
        position += evaluate(row["size"], H, M, B)
    assert position == len(payload), f"{name}: the table ends at {position}, the message at {len(payload)}"
    decoded = codec.decode(payload, key_agent=None if kind == KIND_CONTROL else message.agent)
    for row in rows:  # and the decoder reads what the table says
        field = _plain(row["field"])
        if field != "count":
            assert np.array_equal(np.asarray(resolve(decoded, field)), np.asarray(resolve(message, field)))


def test_the_sizes_table_gives_every_message_size():
    rows = {r["message"]: r for r in table("sizes")}
    by_value = "Proposal, settling by value"
    kinds = {"State": KIND_STATE, "Proposal": KIND_PROPOSAL, by_value: KIND_PROPOSAL, "Commit": KIND_COMMIT, "GoalAssignment": KIND_GOAL,
             "Control": KIND_CONTROL, "Request": KIND_REQUEST}
    assert set(rows) == set(kinds)
    markers = {"State": "state", "Proposal": "proposal", by_value: "proposal-value", "Commit": "commit", "GoalAssignment": "goal",
               "Control": "control", "Request": "request"}
    for codec in CODECS.values():
        for label, marker in markers.items():
            kind, message, payload = samples(codec)[marker]
            B = len(message.buffer) if label == by_value else 0
            assert int(rows[label]["kind"]) == kind
            assert evaluate(rows[label]["size in bytes"], codec.lstm_size, codec.message_size, B) == len(payload), label
    bundled = CODECS["bundled"]
    for label, marker in markers.items():
        stated = re.findall(r"(\d+)(?: \(B = (\d+)\))?", rows[label]["bundled model"])
        assert stated, label
        for size, cells in stated:
            payload = samples(bundled, int(cells) if cells else 3)[marker][2]
            assert int(size) == len(payload), f"{label} with the bundled model"
    assert any(int(c) == CAPACITY for _, c in re.findall(r"(\d+) \(B = (\d+)\)", rows[by_value]["bundled model"]))


# ---------------------------------------------------------------------------- constants and reasons
def _default(cls, name: str):
    return {f.name: f.default for f in dataclasses.fields(cls)}[name]


def test_every_constant_of_the_doc_has_its_value_in_the_code():
    where = {"protocol": lambda n: getattr(protocol, n), "agent": lambda n: getattr(agent_module, n),
             "pibt": lambda n: getattr(pibt, n),
             "distance": lambda n: getattr(distance, n), "Stream": lambda n: int(Stream[n]),
             "AgentConfig": lambda n: _default(AgentConfig, n), "ZenohOptions": lambda n: _default(ZenohOptions, n),
             "EpisodicBufferConfig": lambda n: _default(EpisodicBufferConfig, n)}
    rows = table("constants")
    assert len(rows) > 20
    for row in rows:
        owner, _, name = _plain(row["name"]).partition(".")
        assert owner in where, f"the test does not know where {row['name']} lives"
        assert where[owner](name) == ast.literal_eval(_plain(row["value"])), row["name"]


def _literals(pattern: str, source: str) -> set[str]:
    return {literal for inner in re.findall(pattern, source) for literal in re.findall(r'"([^"]+)"', inner)}


def test_the_drop_and_hold_tables_name_exactly_the_reasons_the_code_counts():
    agent_source = Path(agent_module.__file__).read_text()
    protocol_source = Path(protocol.__file__).read_text()
    drops = _literals(r"drops\[([^\]]+)\]", agent_source) | _literals(r"ProtocolError\(([^,)]+)", protocol_source)
    assert {"stale", "future", "non-member", "oversized", "conflicting"} <= drops  # the patterns still find them
    assert {_plain(r["reason"]) for r in table("drops")} == drops
    held = _literals(r"held\[([^\]]+)\]", agent_source)
    assert {"rotation", "leader did not leave"} <= held
    assert {_plain(r["reason"]) for r in table("held")} == held


# ---------------------------------------------------------------------------- key expressions
def normal(key: str) -> str:
    """A key the code built for fleet FLEET, with its ids and session id as the doc's placeholders."""
    parts = key.replace(FLEET, "<fleet>").split("/")
    return "/".join("<n>" if p.isdigit() else "<zid>" if p == ZID else p for p in parts)


def doc_normal(key: str) -> str:
    return "/".join("<n>" if p in ("<id>", "<asker>", "<k>") else p for p in _plain(key).split("/"))


def table_keys() -> dict[str, str]:
    """The key table: normalized key -> the payload cells of its rows (``<id>`` and ``<k>`` rows fall together)."""
    out: dict[str, str] = {}
    for row in table("keys"):
        key = doc_normal(row["key expression"])
        out[key] = f"{out.get(key, '')} {row['payload']}"
    return out


def protocol_keys() -> set[str]:
    """``protocol.keys``, less the three prefixes that the code extends (``alive``, ``agent``, ``request``)."""
    return {normal(v) for k, v in keys(FLEET).items() if k not in ("alive", "agent", "request")}


def test_every_key_the_doc_mentions_is_in_its_key_table():
    mentioned = {doc_normal(k) for k in re.findall(r"`(scrimp/[^`]+)`", DOC)}
    assert mentioned and mentioned <= set(table_keys()), mentioned - set(table_keys())


def test_the_key_table_has_the_protocol_keys_and_the_router_rules():
    rules = FleetCredentials.generate(FLEET, [7]).access_control()["rules"]
    built = protocol_keys() | {normal(k) for rule in rules for k in rule["key_exprs"]}
    assert built <= set(table_keys()), built - set(table_keys())


class FakeSession:
    """A Zenoh session that records every key declared, queried or put (liveliness included)."""

    def __init__(self) -> None:
        self.keys: list[str] = []
        self.puts: list[tuple[str, bytes]] = []

    def zid(self) -> str:
        return ZID

    def liveliness(self):
        return self

    def _declare(self, key: str, *args, **kwargs):
        self.keys.append(key)
        session = self

        class Declared:
            def put(self, payload: bytes) -> None:
                session.puts.append((key, bytes(payload)))

            def undeclare(self) -> None:
                pass

        return Declared()

    declare_token = declare_subscriber = declare_queryable = declare_publisher = _declare

    def get(self, key: str, *args, **kwargs) -> list:
        self.keys.append(key)
        return []

    def put(self, key: str, payload: bytes, **kwargs) -> None:
        self.keys.append(key)
        self.puts.append((key, bytes(payload)))


def test_every_key_an_agent_and_the_manager_use_is_in_the_doc_with_its_message():
    pytest.importorskip("zenoh")  # Agent.run reads zenoh's congestion-control and locality settings
    from scrimp_runtime.fleet.agent import Agent
    from scrimp_runtime.fleet.manager import FleetManager

    session = FakeSession()
    agent = Agent(AgentConfig(agent_id=7, start=(4, 10), fleet=FLEET, goal=(10, 2)))
    agent.stop()  # it declares everything, finds itself stopped before the first step, and undeclares
    agent.run(session=session)
    info = agent.planner.model.info
    agent._send(KIND_STATE, 0, agent._state_payload(0, joining=False))
    H, M = info.lstm_size, info.message_size
    proposal = Proposal(7, 0, 0, 0.0, np.eye(5)[0], np.zeros(H), np.zeros(H), np.zeros(M), np.array([[4, 10]]), 0.0, agent.planner.tie_break)
    agent._send(KIND_PROPOSAL, 0, agent.codec.proposal(proposal))
    agent._send(KIND_COMMIT, 0, agent.codec.commit(Commit(7, 0, (4, 10))))
    agent._ask(KIND_STATE, 0, {5})
    manager = FleetManager(session, FLEET, agent.grid, agent.planner.model)
    manager.assign({7: (10, 2)})
    manager.start()
    manager.tick(4)
    manager.stop()

    documented = table_keys()
    used = {normal(k) for k in session.keys}
    assert {"scrimp/<fleet>/alive/<n>/<zid>", "scrimp/<fleet>/request/<n>/<n>", "scrimp/<fleet>/agent/*/goal"} <= used
    assert used <= set(documented), used - set(documented)
    rules = FleetCredentials.generate(FLEET, [7]).access_control()["rules"]
    built = used | protocol_keys() | {normal(k) for rule in rules for k in rule["key_exprs"]}
    assert set(documented) <= built, f"the doc lists keys no code builds: {set(documented) - built}"
    seen = set()
    for key, payload in session.puts:
        message = agent.codec.decode(payload)
        kind = type(message).__name__
        assert re.search(rf"\b{kind}\b", documented[normal(key)]), f"{key}: the doc does not say it carries {kind}"
        seen.add(kind)
    assert seen == {"State", "Proposal", "Commit", "Request", "GoalAssignment", "Control"}


# ---------------------------------------------------------------------------- the worked example and the vectors
def example_payload() -> bytes:
    payload = b""
    for line in block("example-hex").splitlines():
        match = re.fullmatch(r"([0-9a-f]{4}): ((?:[0-9a-f]{2} ?)+)", line.strip())
        assert match, f"not a hex line: {line!r}"
        assert int(match.group(1), 16) == len(payload)
        payload += bytes.fromhex(match.group(2))
    return payload


def test_the_worked_example_decodes_to_the_values_the_doc_states():
    payload = example_payload()
    fields = {_plain(r["field"]): ast.literal_eval(_plain(r["value"])) for r in table("example-fields")}
    grid = GridMap.builtin("warehouse")
    codec = Codec(fields.pop("fleet"), grid.height, grid.width, BUNDLED_H, BUNDLED_M, CAPACITY)
    assert codec.tag == fields.pop("tag") and payload[3] == fields.pop("kind") == KIND_STATE
    state = codec.decode(payload, key_agent=fields["agent"])
    assert isinstance(state, State)
    for path, value in fields.items():
        assert np.all(np.asarray(resolve(state, path)) == value), path
    assert len(state.message) == BUNDLED_M
    assert codec.state(State(state.agent, state.step, state.cell, state.goal, state.flags, state.message, state.setup)) == payload
    # the setup of the example is that of seed 0 on the warehouse map settling by the shield (the model's CRC is the bundled one's when written)
    expected = fingerprint("pibt", grid.obstacles, [], 0)
    assert (state.setup.settling, state.setup.map, state.setup.seed) == (expected.settling, expected.map, expected.seed)
    commit = re.search(r"The Commit of the same agent and step to cell `\((\d+), (\d+)\)` is `([0-9a-f ]+)`", DOC)
    assert commit, "the commit line of the worked example"
    target = (int(commit.group(1)), int(commit.group(2)))
    assert codec.commit(Commit(state.agent, state.step, target)) == bytes.fromhex(commit.group(3))


def test_the_keyed_random_vectors_are_what_the_code_computes():
    vectors = json.loads(block("keyed-vectors"))
    assert len(vectors) >= 6
    for vector in vectors:
        fn = vector["fn"]
        if fn == "keyed_hash":
            assert int(keyed_hash(*vector["key"])[0]) == int(vector["out"], 16), vector
        elif fn == "keyed_uniform":
            assert float(keyed_uniform(*vector["key"])[0]) == vector["out"], vector
        elif fn == "keyed_uniforms":
            assert keyed_uniforms(vector["count"], *vector["key"])[0].tolist() == vector["out"], vector
        elif fn == "sequence_key":
            assert sequence_key(vector["values"]) == int(vector["out"], 16), vector
        else:
            raise AssertionError(f"unknown vector function {fn!r}")


def test_the_shield_vector_is_what_settle_with_shield_returns():
    vector = json.loads(block("shield-vector"))
    grid = GridMap.builtin(vector["map"])
    distances = distance.DistanceCache(grid)
    ids = np.array(vector["ids"], dtype=np.int64)
    priorities = np.array(vector["priorities"])
    assert (priorities + pibt.priority_fractions(vector["seed"], ids)).tolist() == vector["order"]
    outcomes = set()
    for step, expected in vector["steps"].items():
        actions, outcome = pibt.settle_with_shield(
            distances, np.array(vector["cells"]), np.array(vector["goals"]), np.array(vector["policies"]),
            np.array(vector["proposed"]), priorities, seed=vector["seed"], step=int(step), agent_ids=ids,
        )
        assert actions.tolist() == expected["actions"] and outcome.tolist() == expected["outcome"], f"step {step}"
        outcomes |= set(outcome.tolist())
    assert {pibt.NO_CONFLICT, pibt.PUSHED, pibt.LOST_STAYED, pibt.LOST_ALTERNATIVE} <= outcomes  # the vector shows every case
