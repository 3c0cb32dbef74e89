"""The model contract: what the exporter writes and the runtime loads (docs/architecture.md).

A model package is a folder with ``encoder.onnx``, ``comm.onnx``, ``heads.onnx`` and ``model.json``.
``load_model(path)`` checks the manifest and every graph's own metadata (format version, observation
layout, action order, FOV and sizes, input and output names), runs the three graphs once on a probe
of two agents, and refuses, with the reason, a package it cannot run: a field of the wrong type or out
of its range, or a graph or intrinsic weight that is not finite. ``Model`` wraps the three onnxruntime sessions (one intra-op thread by default; with
``threads`` > 1 each graph also gets a parallel form, used where it measured no slower: a session with
a pool of threads, or, for the encoder, its batch split into chunks run at once on the one-thread
session, beside the comm graph).
"""

from __future__ import annotations

import json
import math
import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from ..errors import MapFormatError, ScrimpError
from ..world.grid import read_text_file
from ..world.observation import NUM_CHANNELS, OBSERVATION_LAYOUT_VERSION, VECTOR_SIZE
from ..world.rules import ACTION_NAMES

MODEL_FORMAT_VERSION = 1
PROBE_ROWS = 64  # the batch (agents) at which Model measures, with threads > 1, whether a graph loses on the pool
# a pooled graph's calls run on its parallel form from this one-thread time on: on two threads the compact
# encoder split for 16 agents (0.6-0.9 ms) made a step slower (0.89x), for 32 no faster, for 64 1.15x faster
POOL_FROM_SECONDS = 1e-3
SHARED_CHUNK_ROWS = 16  # encoder_and_comm cuts the encoder's batch in chunks of about this many agents
ACTION_ORDER = ",".join(ACTION_NAMES)
# The ranges of the manifest's sizes, checked before anything of their size is allocated (a feature_size
# of 1e12 asked the probe for 3.6 TiB). The paper's network has FOV 3 and layers of 512, the compact one
# an index table of 1024 agents.
MANIFEST_SIZES = {"fov": (3, 63), "lstm_size": (1, 8192), "message_size": (1, 8192), "feature_size": (1, 8192),
                  "agent_index_table": (1, 2**20)}
GRAPH_SPECS = {
    "encoder": {"inputs": ("obs", "vec", "h", "c"), "outputs": ("feat", "h_next", "c_next")},
    "comm": {"inputs": ("messages", "agent_index", "mask"), "outputs": ("fused",)},
    "heads": {"inputs": ("feat", "h_next", "fused"), "outputs": ("logits", "value_ex", "value_in", "blocking", "message")},
}


class ModelError(ScrimpError):
    """A model package the runtime cannot run, with the reason."""


def package_metadata(network: dict, training: dict) -> dict[str, str]:
    """The metadata every graph of a package carries (string values, as ONNX metadata_props)."""
    return {
        "scrimp.format_version": str(MODEL_FORMAT_VERSION),
        "scrimp.observation_layout_version": str(OBSERVATION_LAYOUT_VERSION),
        "scrimp.action_order": ACTION_ORDER,
        "scrimp.fov": str(network["fov"]),
        "scrimp.lstm_size": str(network["lstm_size"]),
        "scrimp.message_size": str(network["message_size"]),
        "scrimp.feature_size": str(network["feature_size"]),
        "scrimp.agent_index_table": str(network["agent_index_table"]),
        "scrimp.network": json.dumps(network, sort_keys=True),
        "scrimp.training": json.dumps(training, sort_keys=True, default=str),
    }


@dataclass(frozen=True)
class ModelInfo:
    path: Path
    fov: int
    lstm_size: int
    message_size: int
    feature_size: int
    agent_index_table: int
    network: dict
    training: dict
    intrinsic_weight: float  # the weight of the intrinsic value in the Planner's values (see _intrinsic_weight)


class Model:
    """The three graphs of a model package as onnxruntime sessions."""

    def __init__(self, path: str | os.PathLike, threads: int = 1) -> None:
        import onnxruntime as ort  # the runtime's only heavy dependency, loaded when a model is

        if isinstance(threads, (bool, np.bool_)) or not isinstance(threads, (int, np.integer)) or threads < 1:
            raise ScrimpError(f"threads must be an integer >= 1, got {threads!r}")
        self.info = _check_manifest(Path(path).expanduser())
        self.threads = int(threads)
        self.sessions = self._load(ort, 1)  # one thread: with threads=1, and for the graphs the pool does not speed up
        # With threads > 1 each graph also gets a parallel form, used for the graphs and batches it does
        # not slow down, as measured at load (``pooled``): hand-offs between threads cost more than they
        # save on small work (the compact model's comm and heads graphs gain nothing on two threads at
        # teams of up to 128 agents). The comm and heads graphs get a session with a pool of that many threads
        # (onnxruntime splits each operator). The encoder gets ``SplitBatch``: its batch cut into chunks
        # run at once on the one-thread session. That is about as fast as the pool (the compact encoder
        # of 128 agents: 2.5 ms split, 2.7 ms pooled, 4.4 ms on one thread), and it lets the comm graph
        # run beside the encoder's chunks (``encoder_and_comm``).
        self.parallel: dict = {}  # graph -> its parallel form (a session or a SplitBatch: anything with run(None, feeds))
        self.pooled: dict[str, int] = {}  # graph -> the batch (agents) from which its calls run on the parallel form
        self._check_sizes()
        if self.threads > 1:
            self._workers = ThreadPoolExecutor(self.threads - 1, thread_name_prefix="scrimp-model")
            split = SplitBatch(self.sessions["encoder"], self.threads, self._workers)  # the encoder needs no pooled session
            self.parallel = {"encoder": split} | self._load(ort, self.threads, ("comm", "heads"))
            self.pooled = self._calibrate()

    def _load(self, ort, threads: int, names=tuple(GRAPH_SPECS)) -> dict:
        """A session of each graph of ``names``, with ``threads`` intra-op threads."""
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        # Each session has its own pool of threads - 1 workers. Left spinning after each run
        # (onnxruntime's default), they take the cores from the caller's numpy work and from each
        # other: with threads=2 a 16-agent step of the compact model took 4x as long as with 1.
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        sessions = {}
        for name in names:
            spec = GRAPH_SPECS[name]
            file = self.info.path / f"{name}.onnx"
            try:
                session = ort.InferenceSession(str(file), options, providers=["CPUExecutionProvider"])
            except Exception as error:  # onnxruntime raises its own exception types
                raise ModelError(f"{file}: onnxruntime cannot load it: {error}") from None
            _check_graph(file, name, spec, session, self.info)
            sessions[name] = session
        return sessions

    def _calibrate(self, rows: int = PROBE_ROWS, repeats: int = 7, warm_up: int = 3) -> dict[str, int]:
        """Which graphs run on their parallel form, and from which batch on: measured once at load.

        Each graph runs on a ``rows``-agent batch, on the one-thread session and on its parallel form in
        turn (so that the machine's load weighs on both alike), ``repeats`` times each after ``warm_up``
        turns. The parallel form is dropped for a graph whose fastest run on it is over 10% slower than
        on one thread; for the others it takes the calls whose one-thread time (the probe's per agent,
        times the agents) is at least ``POOL_FROM_SECONDS``: below that its hand-offs cost more than they
        save (the compact encoder on 16 agents). On a machine whose second core comes and goes (a shared
        VM), a graph whose gain is small may land on either side from one load to the next. Both forms
        compute the same outputs bit for bit (onnxruntime's pool splits the work, not the sums; a split
        batch runs each row as the whole batch would), so the choice changes how fast a call is, never
        what it returns.
        """
        feeds, pooled = self._feeds(rows), {}
        for name, single in self.sessions.items():
            fastest = {single: float("inf"), self.parallel[name]: float("inf")}
            for turn in range(warm_up + repeats):
                for form in fastest:
                    start = time.perf_counter()
                    form.run(None, feeds[name])
                    if turn >= warm_up:
                        fastest[form] = min(fastest[form], time.perf_counter() - start)
            one, many = fastest.values()
            if many <= 1.1 * one:
                pooled[name] = max(1, math.ceil(POOL_FROM_SECONDS * rows / one))
        return pooled

    def _feeds(self, rows: int) -> dict[str, dict[str, np.ndarray]]:
        """Inputs of every graph for ``rows`` agents (zeros; everyone hears everyone): the probes of
        ``_check_sizes`` and ``_calibrate``."""
        info = self.info
        state = np.zeros((rows, info.lstm_size), np.float32)
        return {
            "encoder": {"obs": np.zeros((rows, NUM_CHANNELS, info.fov, info.fov), np.float32), "vec": np.zeros((rows, VECTOR_SIZE), np.float32),
                        "h": state, "c": state},
            "comm": {"messages": np.zeros((rows, info.message_size), np.float32), "agent_index": np.arange(rows, dtype=np.int64) % info.agent_index_table,
                     "mask": np.ones((rows, rows), bool)},
            "heads": {"feat": np.zeros((rows, info.feature_size), np.float32), "h_next": state, "fused": np.zeros((rows, info.message_size), np.float32)},
        }

    def _run(self, name: str, feeds: dict, rows: int):
        pooled = rows >= self.pooled.get(name, rows + 1)
        return (self.parallel[name] if pooled else self.sessions[name]).run(None, feeds)

    def _check_sizes(self) -> None:
        """Run the three graphs once on two agents: every size of the manifest must fit the graphs, and
        every output must be finite.

        Catches a manifest whose LSTM, message, feature or agent-index sizes disagree with the graphs
        at load, instead of as an onnxruntime error (or, for the index table, silently other decisions)
        at the first step; and a package whose weights are NaN or overflow, instead of NaN values,
        policies and messages at every step. One agent sees zeros, the other ones; they have the first
        and the last index of the table. (The probe adds about 0.1 ms to a load of the bundled model.)
        """
        info = self.info
        probe = self._feeds(2)
        for key in ("obs", "vec"):
            probe["encoder"][key][1] = 1.0
        expected = {"feat": (2, info.feature_size), "h_next": (2, info.lstm_size), "c_next": (2, info.lstm_size), "fused": (2, info.message_size),
                    "logits": (2, 5), "value_ex": (2,), "value_in": (2,), "blocking": (2,), "message": (2, info.message_size)}
        import onnxruntime as ort

        quiet = ort.RunOptions()
        quiet.log_severity_level = 4  # a failing probe is reported as a ModelError, not also printed by onnxruntime
        run = {name: (lambda feeds, s=session: s.run(None, feeds, quiet)) for name, session in self.sessions.items()}
        try:
            feat, h_next, c_next = run["encoder"](probe["encoder"])
            (fused,) = run["comm"](probe["comm"] | {"agent_index": np.array([0, info.agent_index_table - 1], np.int64)})
            heads = run["heads"]({"feat": feat, "h_next": h_next, "fused": fused})
        except Exception as error:  # onnxruntime's own exception types
            raise ModelError(f"{info.path}: the graphs do not run with the manifest's sizes {_sizes(info)}: {str(error).splitlines()[0]}") from None
        outputs = {"encoder": (feat, h_next, c_next), "comm": (fused,), "heads": heads}
        for graph, arrays in outputs.items():
            for name, array in zip(GRAPH_SPECS[graph]["outputs"], arrays):
                if tuple(array.shape) != expected[name]:
                    raise ModelError(f"{info.path}: output {name} has shape {tuple(array.shape)}, the manifest's sizes {_sizes(info)} say {expected[name]}")
                if not np.all(np.isfinite(array)):
                    what = "nan" if np.isnan(array).any() else "inf"
                    raise ModelError(f"{info.path}: output {name} of the {graph} graph is not finite ({what}) on a probe of two agents: the package cannot plan")
        # the index table must be the graph's own: index agent_index_table must be out of its range
        try:
            run["comm"](probe["comm"] | {"agent_index": np.array([0, info.agent_index_table], np.int64)})
        except Exception:
            return
        raise ModelError(f"{info.path}: agent_index_table {info.agent_index_table} is smaller than the comm graph's table")

    def encoder(self, obs: np.ndarray, vec: np.ndarray, h: np.ndarray, c: np.ndarray):
        return self._run("encoder", {"obs": obs, "vec": vec, "h": h, "c": c}, len(obs))

    def encoder_and_comm(self, obs: np.ndarray, vec: np.ndarray, h: np.ndarray, c: np.ndarray, messages: np.ndarray,
                         agent_index: np.ndarray, mask: np.ndarray):
        """``encoder(obs, vec, h, c)`` and ``comm(messages, agent_index, mask)`` (the two do not depend
        on each other): ``(feat, h_next, c_next), fused``. Where the encoder's calls split the batch
        (with threads > 1, from the batch ``pooled`` names), the comm runs at once with its chunks: of
        ``SHARED_CHUNK_ROWS`` agents, at least twice and at most four times as many as threads, so that
        the threads share the work evenly (the comm takes a tenth to a fifth of a forward pass, which
        the other threads would otherwise wait out). Measured on two threads: the paper-size network's
        encoder and comm for 128 agents took 53.7 ms in 4 chunks and 46.7 ms in 8 (82 ms one after the
        other on one thread); the compact one's for 16 agents 0.57 ms in 4 chunks and 0.78 ms in 8. The
        same outputs as the two calls one after the other, bit for bit."""
        encoder_feeds = {"obs": obs, "vec": vec, "h": h, "c": c}
        comm_feeds = {"messages": messages, "agent_index": agent_index, "mask": mask}
        if len(obs) < self.pooled.get("encoder", len(obs) + 1):
            return self._run("encoder", encoder_feeds, len(obs)), self._run("comm", comm_feeds, len(messages))[0]
        parts = min(4 * self.threads, max(2 * self.threads, len(obs) // SHARED_CHUNK_ROWS))
        chunks = self.parallel["encoder"].calls(None, encoder_feeds, parts)
        comm = self.sessions["comm"]  # on one thread: the other threads take the encoder's chunks meanwhile
        results = run_shared([lambda: comm.run(None, comm_feeds)] + chunks, self._workers, self.threads)
        return joined(results[1:]), results[0][0]

    def comm(self, messages: np.ndarray, agent_index: np.ndarray, mask: np.ndarray) -> np.ndarray:
        return self._run("comm", {"messages": messages, "agent_index": agent_index, "mask": mask}, len(messages))[0]

    def heads(self, feat: np.ndarray, h_next: np.ndarray, fused: np.ndarray):
        return self._run("heads", {"feat": feat, "h_next": h_next, "fused": fused}, len(feat))


class SplitBatch:
    """A row-wise graph's batch cut into ``parts`` chunks run at once on one one-thread session
    (``run_shared``: the caller and ``parts - 1`` workers; onnxruntime lets go of the GIL while it
    runs), the outputs joined in order. Each row's outputs are those of the whole batch bit for bit
    (onnxruntime computes every row of these graphs alike whatever the batch: the Zenoh agent, which
    runs its own row alone, relies on that too)."""

    def __init__(self, session, parts: int, workers: ThreadPoolExecutor) -> None:
        self.session, self.parts, self.workers = session, parts, workers

    def calls(self, outputs, feeds: dict[str, np.ndarray], parts: int) -> list:
        """The batch's chunks (up to ``parts``), each as a call of the session."""
        rows = len(next(iter(feeds.values())))
        bounds = [rows * k // parts for k in range(parts + 1)]
        return [lambda chunk={key: value[lo:hi] for key, value in feeds.items()}: self.session.run(outputs, chunk)
                for lo, hi in zip(bounds, bounds[1:]) if hi > lo]

    def run(self, outputs, feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
        return joined(run_shared(self.calls(outputs, feeds, self.parts), self.workers, self.parts))


def run_shared(calls: list, workers: ThreadPoolExecutor, threads: int) -> list:
    """The results of the zero-argument ``calls``, in order, computed by the caller and ``threads - 1``
    of ``workers`` at once, each thread taking the next call no thread has taken (so that calls of
    unequal length share out evenly). An exception of a call is raised here. A helper that has not
    started when the caller has run out of calls is cancelled, not waited for: a worker busy with
    another caller's calls, or gone (a process forked from one whose pool had started), never holds
    the caller up."""
    results: list = [None] * len(calls)
    untaken = iter(range(len(calls)))  # next() on it is atomic under the GIL

    def drain() -> None:
        for index in untaken:
            results[index] = calls[index]()

    helpers = [workers.submit(drain) for _ in range(min(threads, len(calls)) - 1)]
    try:
        drain()
    finally:
        for helper in helpers:
            if not helper.cancel():  # it started: it is running the last calls it took
                helper.result()
    return results


def joined(parts: list[list[np.ndarray]]) -> list[np.ndarray]:
    """The outputs of a batch's chunks (each a list of arrays), joined output by output."""
    return parts[0] if len(parts) == 1 else [np.concatenate(column) for column in zip(*parts)]


def bundled_model_path() -> Path:
    return Path(str(resources.files("scrimp_runtime").joinpath("models", "default")))


def load_model(path: str | os.PathLike | None = None, threads: int = 1) -> Model:
    """The model package at ``path``, or the bundled default model when ``path`` is None."""
    if path is None:
        path = bundled_model_path()
        if not (path / "model.json").exists():
            raise ModelError(f"no bundled default model in {path} yet: pass the path of a model package (scrimp-export writes one)")
    return Model(path, threads)


def _sizes(info: ModelInfo) -> str:
    return f"(lstm_size {info.lstm_size}, message_size {info.message_size}, feature_size {info.feature_size}, agent_index_table {info.agent_index_table})"


def _check_manifest(path: Path) -> ModelInfo:
    """The manifest's metadata, every field of it that the runtime reads checked for type and range here."""
    manifest_path = path / "model.json"
    if not path.is_dir():
        raise ModelError(f"{path}: a model package is a folder with model.json and three .onnx graphs")
    try:
        manifest = json.loads(read_text_file(manifest_path, "model manifest"))  # a regular file of bounded size, never a FIFO
    except MapFormatError as error:  # it names the file
        raise ModelError(f"cannot read the manifest: {error}") from None
    except json.JSONDecodeError as error:
        raise ModelError(f"{manifest_path}: cannot read the manifest: {error}") from None
    if not isinstance(manifest, dict) or not isinstance(manifest.get("metadata", {}), dict):
        raise ModelError(f"{manifest_path}: the manifest must be a JSON object whose 'metadata' is an object")
    version = manifest.get("format_version")
    if version != MODEL_FORMAT_VERSION:
        raise ModelError(f"{manifest_path}: model format version {version!r}, this runtime reads version {MODEL_FORMAT_VERSION}")
    meta = manifest.get("metadata", {})
    layout = meta.get("scrimp.observation_layout_version")
    if layout != str(OBSERVATION_LAYOUT_VERSION):
        raise ModelError(f"{manifest_path}: observation layout version {layout!r}, this runtime builds version {OBSERVATION_LAYOUT_VERSION}")
    if meta.get("scrimp.action_order") != ACTION_ORDER:
        raise ModelError(f"{manifest_path}: action order {meta.get('scrimp.action_order')!r}, this runtime uses {ACTION_ORDER!r}")
    sizes = {key: _metadata_integer(manifest_path, meta, key) for key in MANIFEST_SIZES}
    low, high = MANIFEST_SIZES["fov"]
    if not low <= sizes["fov"] <= high or sizes["fov"] % 2 == 0:
        raise ModelError(f"{manifest_path}: FOV {sizes['fov']} is not an odd integer in {low}..{high}")
    for key in MANIFEST_SIZES.keys() - {"fov"}:
        low, high = MANIFEST_SIZES[key]
        if not low <= sizes[key] <= high:
            raise ModelError(f"{manifest_path}: {key} {sizes[key]} must be in {low}..{high}")
    network = _metadata_object(manifest_path, meta, "scrimp.network", None)
    training = _metadata_object(manifest_path, meta, "scrimp.training", "{}")
    return ModelInfo(path=path, network=network, training=training, intrinsic_weight=_intrinsic_weight(manifest_path, training), **sizes)


def _metadata_integer(manifest_path: Path, meta: dict, key: str) -> int:
    """``scrimp.<key>`` as an int: written as a string of digits (``package_metadata``), or a JSON integer."""
    if f"scrimp.{key}" not in meta:
        raise ModelError(f"{manifest_path}: metadata lacks scrimp.{key}")
    value = meta[f"scrimp.{key}"]
    try:
        if isinstance(value, (str, int)) and not isinstance(value, bool):
            return int(value)
    except ValueError:
        pass
    raise ModelError(f"{manifest_path}: metadata scrimp.{key} must be an integer, got {value!r:.80}")


def _metadata_object(manifest_path: Path, meta: dict, key: str, default: str | None) -> dict:
    """The JSON object that metadata ``key`` holds as a string (``default`` when it is missing; None: required)."""
    if key not in meta and default is None:
        raise ModelError(f"{manifest_path}: metadata lacks {key}")
    text = meta.get(key, default)
    try:
        value = json.loads(text) if isinstance(text, str) else None
    except json.JSONDecodeError:
        value = None
    if not isinstance(value, dict):
        raise ModelError(f"{manifest_path}: metadata {key} must be a JSON object in a string, got {text!r:.80}")
    return value


def _intrinsic_weight(manifest_path: Path, training: dict) -> float:
    """The weight of the intrinsic value in the Planner's values: the trained ``train_config.intrinsic_weight``
    (default 0.2) once the training's ``state.world_steps`` reached ``train_config.intrinsic_start``
    (default never), else 0. Each field read is checked: a string of digits would fail the comparison at
    the Planner's construction, a NaN weight would make every value NaN."""
    where = f"{manifest_path}: scrimp.training's"
    state, config = training.get("state", {}), training.get("train_config", {})
    for name, section in (("state", state), ("train_config", config)):
        if not isinstance(section, dict):
            raise ModelError(f"{where} {name} must be an object, got {section!r:.80}")
    steps = state.get("world_steps", 0)
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 0:
        raise ModelError(f"{where} state.world_steps must be an integer >= 0, got {steps!r:.80}")
    start, weight = config.get("intrinsic_start", math.inf), config.get("intrinsic_weight", 0.2)
    if _number(start) is None or math.isnan(start):
        raise ModelError(f"{where} train_config.intrinsic_start must be a number, got {start!r:.80}")
    if _number(weight) is None or not math.isfinite(weight):
        raise ModelError(f"{where} train_config.intrinsic_weight must be a finite number, got {weight!r:.80}")
    return float(weight) if steps >= start else 0.0


def _number(value: object) -> float | None:
    """A JSON number as a float (None for anything else, bools and integers past the floats included)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    try:
        return float(value)
    except OverflowError:
        return None


def _check_graph(file: Path, name: str, spec: dict, session, info: ModelInfo) -> None:
    props = session.get_modelmeta().custom_metadata_map
    if props.get("scrimp.graph") != name:
        raise ModelError(f"{file}: graph says it is {props.get('scrimp.graph')!r}, expected {name!r}")
    for key in ("scrimp.format_version", "scrimp.observation_layout_version", "scrimp.fov", "scrimp.lstm_size", "scrimp.message_size"):
        expected = {
            "scrimp.format_version": str(MODEL_FORMAT_VERSION),
            "scrimp.observation_layout_version": str(OBSERVATION_LAYOUT_VERSION),
            "scrimp.fov": str(info.fov),
            "scrimp.lstm_size": str(info.lstm_size),
            "scrimp.message_size": str(info.message_size),
        }[key]
        if props.get(key) != expected:
            raise ModelError(f"{file}: metadata {key} = {props.get(key)!r}, the package says {expected!r}")
    inputs = tuple(i.name for i in session.get_inputs())
    outputs = tuple(o.name for o in session.get_outputs())
    if inputs != spec["inputs"] or outputs != spec["outputs"]:
        raise ModelError(f"{file}: inputs {inputs} / outputs {outputs}, the contract says {spec['inputs']} / {spec['outputs']}")
    if name == "encoder":
        shape = session.get_inputs()[0].shape
        if list(shape[1:]) != [NUM_CHANNELS, info.fov, info.fov] or session.get_inputs()[1].shape[1] != VECTOR_SIZE:
            raise ModelError(f"{file}: obs input shape {shape}, expected (N, {NUM_CHANNELS}, {info.fov}, {info.fov})")
