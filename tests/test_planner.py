"""The exporter's package, the runtime's model loader, and Planner."""

from __future__ import annotations

import json
import re
import shutil

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from scrimp_runtime import GridMap, random_instance
from scrimp_runtime.world.scenario import random_instance_on
from scrimp_runtime.errors import ScrimpError
import scrimp_runtime.planning.planner as planner_module
from scrimp_runtime.planning.model import ModelError, load_model
from scrimp_runtime.planning.planner import AgentObservation, Planner, PlannerInputError
from scrimp_runtime.world.rewards import blocking_counts
from scrimp_runtime.world.rules import check_joint_move, rotation_cycles

from .forms import reference_form

torch = pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")
from exporter.export import export_package  # noqa: E402
from training.network import SCRIMPNet, network_config  # noqa: E402


@pytest.fixture(scope="session")
def package(tmp_path_factory):
    torch.manual_seed(0)
    folder = tmp_path_factory.mktemp("models") / "compact"
    report = export_package(SCRIMPNet(network_config("compact")), folder, {"note": "test"})
    assert report["sizes"] == [1, 2, 8, 128]
    assert all(error <= 1e-5 for error in report["max_abs_error"].values())
    return folder


@pytest.fixture(scope="session")
def model(package):
    return load_model(package)


def observations(instance, cells=None):
    cells = instance.starts if cells is None else cells
    return {k: (tuple(int(v) for v in cells[k]), tuple(int(v) for v in instance.goals[k])) for k in range(instance.num_agents)}


def test_export_mismatch_fails_and_leaves_nothing(tmp_path):
    net = SCRIMPNet(network_config("compact"))
    with pytest.raises(ScrimpError, match="differs from torch"):
        export_package(net, tmp_path / "out", tolerance=0.0)
    assert not (tmp_path / "out").exists()
    assert [p.name for p in tmp_path.iterdir()] == []


def test_package_graphs_pass_the_checker_and_carry_metadata(package):
    for name in ("encoder", "comm", "heads"):
        graph = onnx.load(str(package / f"{name}.onnx"))
        onnx.checker.check_model(graph)
        props = {p.key: p.value for p in graph.metadata_props}
        assert props["scrimp.graph"] == name and props["scrimp.fov"] == "3" and props["scrimp.action_order"] == "stay,up,down,left,right"


def edited_copy(package, tmp_path, edit):
    """A copy of the package whose manifest ``edit(manifest)`` changed in place."""
    copy = tmp_path / "m"
    shutil.copytree(package, copy)
    manifest = json.loads((copy / "model.json").read_text())
    edit(manifest)
    (copy / "model.json").write_text(json.dumps(manifest))
    return copy


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("format_version", 2, "format version 2"),
        ("scrimp.observation_layout_version", "9", "observation layout version '9'"),
        ("scrimp.action_order", "up,down,left,right,stay", "action order"),
        ("scrimp.fov", "4", "FOV 4"),
    ],
)
def test_loader_refuses_what_it_cannot_run(package, tmp_path, field, value, message):
    def edit(manifest):
        if field == "format_version":
            manifest["format_version"] = value
        else:
            manifest["metadata"][field] = value

    copy = edited_copy(package, tmp_path, edit)
    with pytest.raises(ModelError, match=message):
        load_model(copy)


def test_loader_refuses_a_graph_whose_metadata_disagrees(package, tmp_path):
    copy = tmp_path / "m"
    shutil.copytree(package, copy)
    graph = onnx.load(str(copy / "heads.onnx"))
    for prop in graph.metadata_props:
        if prop.key == "scrimp.message_size":
            prop.value = "999"
    onnx.save(graph, str(copy / "heads.onnx"))
    with pytest.raises(ModelError, match="scrimp.message_size"):
        load_model(copy)
    with pytest.raises(ModelError, match="folder"):
        load_model(tmp_path / "nothing")


@pytest.mark.parametrize(
    "content, message",
    [(b"\xff\xfe\x00 not text", "cannot read the manifest"), (b"[1, 2]", "must be a JSON object"), (None, "must be a JSON object")],
)
def test_loader_refuses_a_broken_manifest(package, tmp_path, content, message):
    copy = edited_copy(package, tmp_path, lambda manifest: manifest.__setitem__("metadata", "x"))  # not an object
    if content is not None:
        (copy / "model.json").write_bytes(content)
    with pytest.raises(ModelError, match=message):
        load_model(copy)


@pytest.mark.parametrize(
    "key, value, message",
    [
        ("scrimp.agent_index_table", "400", "agent_index_table 400 is smaller than the comm graph's table"),
        ("scrimp.agent_index_table", "0", "agent_index_table 0 must be in 1..1048576"),
        ("scrimp.agent_index_table", "2000", "do not run with the manifest's sizes"),
        ("scrimp.lstm_size", "32", "do not run with the manifest's sizes"),
        ("scrimp.message_size", "16", "do not run with the manifest's sizes"),
        ("scrimp.feature_size", "7", "output feat has shape"),
    ],
)
def test_loader_checks_every_size_against_the_graphs(package, tmp_path, key, value, message):
    """The manifest and the graphs' metadata both lie about a size: running the graphs at load finds out."""
    copy = edited_copy(package, tmp_path, lambda manifest: manifest["metadata"].__setitem__(key, value))
    for name in ("encoder", "comm", "heads"):
        graph = onnx.load(str(copy / f"{name}.onnx"))
        for prop in graph.metadata_props:
            if prop.key == key:
                prop.value = value
        onnx.save(graph, str(copy / f"{name}.onnx"))
    with pytest.raises(ModelError, match=message):
        load_model(copy)


def test_step_returns_a_decision_per_agent(model):
    instance = random_instance(1, 12, 12, 0.2)
    planner = Planner(instance.grid, model, seed=3)
    decisions = planner.step(observations(instance))
    assert sorted(decisions) == list(range(12))
    for k, decision in decisions.items():
        assert decision.probabilities.shape == (5,) and abs(decision.probabilities.sum() - 1) < 1e-6
        assert decision.conflict in ("none", "won", "lost: took an alternative", "lost: stayed", "stopped")
        assert abs(decision.next_cell[0] - instance.starts[k][0]) + abs(decision.next_cell[1] - instance.starts[k][1]) <= 1


def test_decisions_are_frozen_dataclasses_like_those_built_by_their_constructor_and_compare(model):
    import dataclasses

    from scrimp_runtime.planning.planner import Decision

    instance = random_instance(1, 12, 12, 0.2)
    for k, decision in Planner(instance.grid, model, seed=3).step(observations(instance)).items():
        assert type(decision) is Decision
        fields = {f.name: getattr(decision, f.name) for f in dataclasses.fields(Decision)}
        built = Decision(**fields)
        assert repr(built) == repr(decision) and vars(built).keys() == vars(decision).keys()
        assert dataclasses.asdict(decision).keys() == fields.keys()
        with pytest.raises(dataclasses.FrozenInstanceError):
            decision.action = 0
        assert decision == built and not decision != built  # equal field by field, the policy array included
        assert decision != dataclasses.replace(built, probabilities=built.probabilities + 0.1)
        assert decision != dataclasses.replace(built, value=built.value + 1.0) and decision != "a decision"
        with pytest.raises(TypeError):
            hash(decision)
        assert isinstance(decision.action, int) and isinstance(decision.value, float) and isinstance(decision.next_cell, tuple)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 5000), agents=st.integers(2, 40), size=st.integers(6, 14), density=st.sampled_from([0.0, 0.15, 0.3]), mode=st.sampled_from(["pibt", "value", "random", "stop", "lacam"]))
def test_no_returned_joint_move_ever_conflicts(model, seed, agents, size, density, mode):
    try:
        instance = random_instance(seed, agents, size, density)
    except ScrimpError:
        return
    planner = Planner(instance.grid, model, seed=seed, tie_break=mode)
    cells = instance.starts.copy()
    for _ in range(6):
        decisions = planner.step(observations(instance, cells))
        actions = np.array([decisions[k].action for k in range(agents)])
        report = check_joint_move(instance.grid, cells, actions)
        assert report.conflict_free
        targets = np.array([decisions[k].next_cell for k in range(agents)])
        assert np.array_equal(targets, report.targets)
        assert not instance.grid.obstacles[targets[:, 0], targets[:, 1]].any()
        if mode in ("pibt", "lacam"):
            assert not rotation_cycles(instance.grid, cells, actions).any()  # executable by robots that wait for the cell ahead
        cells = targets


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 5000), agents=st.integers(2, 30), size=st.integers(6, 12), density=st.sampled_from([0.0, 0.2]),
       mode=st.sampled_from(["auto", "pibt", "value", "random", "lacam"]), share=st.sampled_from([0.1, 0.3, 0.6]))
def test_held_agents_stay_and_the_others_settle_around_them(model, seed, agents, size, density, mode, share):
    """``Planner.step(held=...)``: the held agents stay, every step, whatever the mode (and after goal changes,
    the lifelong settling of "auto"); the joint move stays conflict-free, so nobody enters a held agent's cell."""
    try:
        instance = random_instance(seed, agents, size, density)
    except ScrimpError:
        return
    rng = np.random.default_rng(seed)
    planner = Planner(instance.grid, model, seed=seed, tie_break=mode)
    cells, goals = instance.starts.copy(), instance.goals.copy()
    for step in range(6):
        held = [int(k) for k in np.flatnonzero(rng.random(agents) < share)]
        decisions = planner.step({k: (tuple(cells[k].tolist()), tuple(goals[k].tolist())) for k in range(agents)}, held=held)
        actions = np.array([decisions[k].action for k in range(agents)])
        assert (actions[held] == 0).all()
        report = check_joint_move(instance.grid, cells, actions)
        assert report.conflict_free
        cells = np.array([decisions[k].next_cell for k in range(agents)])
        if step == 2 and density == 0.0:  # new goals, one another's cells (the lifelong settling from here)
            goals = np.roll(cells, 1, axis=0)


def test_a_held_agent_is_gone_round_and_bad_holds_are_refused(model):
    grid = GridMap.builtin("empty-10")
    planner = Planner(grid, model, seed=0, tie_break="pibt")
    team = {0: ((5, 3), (5, 3)), 1: ((5, 2), (5, 8))}  # 1 wants through 0's cell
    assert planner.step(team, held=[0])[0].next_cell == (5, 3)
    for bad, message in [(5, "held must be a collection of agent ids"), ([7], "held: agent 7 is not among the reported agents"),
                         (["0"], "held: '0' is not an agent id"), ([True], "held: True is not an agent id")]:
        snapshot = (planner.step_count, planner.h.copy())
        with pytest.raises(PlannerInputError, match=re.escape(message)):
            planner.step(team, held=bad)
        assert planner.step_count == snapshot[0] and np.array_equal(planner.h, snapshot[1])


def test_batched_tie_breaking_decides_like_the_naive_one(model):
    for seed in range(4):
        instance = random_instance(seed, 40, 12, 0.2)
        fast = Planner(instance.grid, model, seed=seed, tie_break="value").solve(instance.starts, instance.goals, max_steps=12)
        naive = Planner(instance.grid, model, seed=seed, tie_break="value", naive_tie_break=True).solve(instance.starts, instance.goals, max_steps=12)
        assert np.array_equal(fast.actions, naive.actions)


def test_rows_the_tie_breaking_encoded_are_taken_at_the_next_step_with_the_same_decisions(model, monkeypatch):
    """``Planner.step`` takes rows of its forward pass from the last step's hypotheses (``EncodedRows``)
    and decides exactly as without them, values and policies included, while agents leave, join and
    change goals (their recurrent state then differs from the one encoded, and the row is encoded again)."""
    instance = random_instance(3, 48, 14, 0.2)
    reused = Planner(instance.grid, model, seed=2, tie_break="value")
    plain = Planner(instance.grid, model, seed=2, tie_break="value")
    cells, goals, found = instance.starts.copy(), instance.goals.copy(), 0
    for step in range(16):
        team = [k for k in range(len(cells)) if not (step in (5, 6) and k % 7 == 0)]  # some leave for two steps
        if step == 9:
            goals[::5] = goals[::-1][::5]  # some change goals
        request = {k: (tuple(cells[k].tolist()), tuple(goals[k].tolist())) for k in team}
        with_rows = reused.step(request)
        found += reused.last_encoded_rows
        monkeypatch.setattr(planner_module.EncodedRows, "find", lambda *args: None)
        without = plain.step(request)
        monkeypatch.undo()
        assert with_rows == without
        assert plain.last_encoded_rows == 0
        for k in team:
            cells[k] = with_rows[k].next_cell
    assert found > 100  # most steps find some (about a third of the rows a step here)


def test_encoded_rows_are_found_only_with_the_same_bytes_of_all_four_inputs():
    rng = np.random.default_rng(0)
    obs, vec = rng.random((4, 8, 3, 3)).astype(np.float32), rng.random((4, 7)).astype(np.float32)
    h, c = rng.random((4, 6)).astype(np.float32), rng.random((4, 6)).astype(np.float32)
    feat, h_next, c_next = (rng.random((4, 5)).astype(np.float32) for _ in range(3))
    rows = planner_module.EncodedRows()
    assert not rows and rows.find(obs, vec, h, c) is None
    rows.add(obs[:2], vec[:2], h[:2], c[:2], feat[:2], h_next[:2], c_next[:2])
    rows.add(obs[2:3], vec[2:3], h[2:3], c[2:3], feat[2:3], h_next[2:3], c_next[2:3])
    assert len(rows) == 3
    asked_h, asked_c = h[[2, 3, 0, 1]].copy(), c[[2, 3, 0, 1]].copy()
    asked_c[3, 0] += 1e-7  # row 1 with another cell state
    found, (f, hn, cn) = rows.find(obs[[2, 3, 0, 1]], vec[[2, 3, 0, 1]], asked_h, asked_c)
    assert found.tolist() == [True, False, True, False]
    np.testing.assert_array_equal(f, feat[[2, 0]])
    np.testing.assert_array_equal(hn, h_next[[2, 0]])
    np.testing.assert_array_equal(cn, c_next[[2, 0]])
    zero = np.zeros((1, 6), np.float32)
    rows.add(obs[3:], vec[3:], zero, zero, feat[3:], h_next[3:], c_next[3:])
    assert rows.find(obs[3:], vec[3:], zero, zero)[0].tolist() == [True]
    assert rows.find(obs[3:], vec[3:], -zero, zero)[0].tolist() == [False]  # -0.0 is other bytes: encoded again
    assert rows.find(obs[3:], vec[3:] + 1, zero, zero) is None


def test_seeded_reproducibility(model):
    instance = random_instance(2, 10, 10, 0.1)
    a = Planner(instance.grid, model, seed=5).solve(instance.starts, instance.goals, max_steps=20)
    b = Planner(instance.grid, model, seed=5).solve(instance.starts, instance.goals, max_steps=20)
    c = Planner(instance.grid, model, seed=6).solve(instance.starts, instance.goals, max_steps=20)
    assert np.array_equal(a.actions, b.actions)
    assert not np.array_equal(a.actions, c.actions)


def test_join_leave_and_goal_change(model):
    grid = GridMap.builtin("empty-10")
    planner = Planner(grid, model, seed=0)
    planner.step({1: ((0, 0), (9, 9)), 2: ((5, 5), (0, 9))})
    h_of_two = planner.h[1].copy()
    assert np.any(h_of_two != 0)
    planner.step({2: ((5, 5), (0, 9)), 7: AgentObservation(cell=(3, 3), goal=(3, 8))})  # 1 leaves, 7 joins
    assert planner.ids.tolist() == [2, 7]
    # agent 7 started fresh: its state equals a lone first step from zero state
    lone = Planner(grid, model, seed=0)
    lone.step_count = 1
    lone.step({7: ((3, 3), (3, 8)), 2: ((5, 5), (0, 9))})
    assert np.allclose(planner.h[1], lone.h[1], atol=1e-6)
    planner.buffer.sizes[0] = 5  # pretend agent 2 had explored
    planner.step({2: ((5, 5), (9, 0)), 7: ((3, 3), (3, 8))})  # agent 2 gets a new goal: its episode restarts
    assert planner.buffer.sizes[0] <= 2  # the start cell, and at most this step's cell
    assert planner.buffer.sizes[1] >= 1


@pytest.mark.parametrize(
    "bad, message",
    [
        ({-1: ((0, 0), (1, 1))}, "ids must be integers in 0..2"),
        ({"a": ((0, 0), (1, 1))}, "ids must be integers in 0..2"),
        ({2**63: ((0, 0), (1, 1))}, "ids must be integers in 0..2"),
        ({np.uint64(2**64 - 1): ((0, 0), (1, 1))}, "ids must be integers in 0..2"),
        ({True: ((0, 0), (1, 1))}, "ids must be integers in 0..2"),
        ({0: (("1", "2"), (1, 1))}, "agent 0: cell must be a (row, col) pair"),
        ({0: ((True, False), (1, 1))}, "agent 0: cell must be a (row, col) pair"),
        ({0: ((1, 0), (True, 1))}, "agent 0: goal must be a (row, col) pair"),
        ({0: ((0, 0), (1, 1)), 1: ((0, 0), (2, 2))}, "agents 0 and 1: both report cell"),
        ({7: ((3, 3), (1, 1)), 2: ((3, 3), (2, 2)), 5: ((1, 1), (2, 2)), 9: ((1, 1), (4, 4))}, "agents 5 and 9: both report cell (1, 1)"),
        ({0: ((10, 0), (1, 1))}, "agent 0: cell (10, 0) is outside"),
        ({3: ((0, 0), (0, 2))}, "agent 3: goal (0, 2) is on an obstacle"),
        ({3: ((0, 2), (0, 0))}, "agent 3: cell (0, 2) is on an obstacle"),
        ({0: ((0, 0), (9, 9))}, "agent 0: goal (9, 9) is unreachable"),
        ({0: ((0, float("nan")), (1, 1))}, "agent 0: cell must be a (row, col) pair"),
        ({0: ((0.5, 0), (1, 1))}, "agent 0: cell must be a (row, col) pair"),
        ({0: ((1e300, 4), (1, 1))}, "agent 0: cell must be a (row, col) pair of integers, got (1e+300, 4)"),  # not (-9223372036854775808, 4)
        ({0: ((1, 0), (np.array([2.0**63, 1.0])))}, "agent 0: goal must be a (row, col) pair of integers, got array([9.22337204e+18"),
        ({0: "nowhere"}, "agent 0: expected AgentObservation"),
        ([((0, 0), (1, 1))], "observations must map"),
    ],
)
def test_bad_input_is_refused_and_changes_nothing(model, bad, message):
    text = ["..@......."] + [".........."] * 7 + ["@@@@@@@@@@", ".........."]
    grid = GridMap.from_text("\n".join(text))
    planner = Planner(grid, model, seed=0)
    planner.step({0: ((1, 0), (1, 5)), 4: ((2, 2), (5, 5))})
    snapshot = (planner.ids.copy(), planner.h.copy(), planner.messages.copy(), planner.step_count, planner.last_actions.copy())
    with pytest.raises(PlannerInputError, match=re.escape(message)):
        planner.step(bad)
    assert np.array_equal(planner.ids, snapshot[0]) and np.array_equal(planner.h, snapshot[1])
    assert np.array_equal(planner.messages, snapshot[2]) and planner.step_count == snapshot[3]
    assert np.array_equal(planner.last_actions, snapshot[4])


def test_the_fast_input_path_reads_what_the_checks_item_by_item_read(model, monkeypatch):
    """``step`` reads plain inputs (Python or numpy ints; tuples, lists or AgentObservations) at numpy
    speed; the arrays must equal those of the item-by-item checks, whatever the id order."""
    grid = GridMap.builtin("warehouse")
    planner = Planner(grid, model, seed=0)
    instance = random_instance_on(grid, 40, seed=4)
    rng = np.random.default_rng(1)
    ids = rng.choice(10**6, size=40, replace=False)
    forms = [
        lambda c: tuple(int(v) for v in c), lambda c: tuple(c), lambda c: [int(v) for v in c], lambda c: tuple(np.int32(v) for v in c),
    ]
    observations = {}
    for k, agent in enumerate(ids):
        form = forms[k % len(forms)]
        key = int(agent) if k % 2 else np.int64(agent)
        cell, goal = form(instance.starts[k]), form(instance.goals[k])
        observations[key] = AgentObservation(cell, goal) if k % 3 == 0 else (cell, goal)
    assert planner._plain_arrays(observations) is not None  # the fast path reads these
    fast = planner._validate(observations)
    monkeypatch.setattr(Planner, "_plain_arrays", lambda self, observations: None)
    slow = planner._validate(observations)
    for a, b in zip(fast, slow):
        assert a.dtype == b.dtype == np.int64 and np.array_equal(a, b)


_COORDINATES = st.one_of(
    st.integers(-2, 12), st.integers(2**63 - 2, 2**64 + 1), st.sampled_from([np.int64(3), np.int32(4), np.uint8(5), np.uint64(6), True,
                                                                            np.bool_(False), 2.0, np.float64(1.0), "3", None]))
_CELLS = st.one_of(st.tuples(_COORDINATES, _COORDINATES), st.lists(_COORDINATES, min_size=1, max_size=3),
                   st.tuples(_COORDINATES, _COORDINATES).map(np.array), st.just((1, 2, 3)), st.just(None))
_ITEMS = st.one_of(st.tuples(_CELLS, _CELLS), st.lists(_CELLS, min_size=1, max_size=3), st.builds(AgentObservation, _CELLS, _CELLS),
                   st.just("cell"), st.builds(lambda c, g: {"cell": c, "goal": g}, _CELLS, _CELLS))
_IDS = st.one_of(st.integers(-3, 2**64), st.sampled_from([np.int64(7), np.int16(8), np.uint32(9), np.uint64(10), False, 1.0, "4"]))


@settings(max_examples=300, deadline=None)
@given(observations=st.dictionaries(_IDS, _ITEMS, max_size=6), plain=st.dictionaries(st.integers(0, 50), st.tuples(
    st.tuples(st.integers(0, 9), st.integers(0, 9)), st.tuples(st.integers(0, 9), st.integers(0, 9))), max_size=6))
def test_the_compiled_input_reading_reads_exactly_what_the_python_one_reads(model, observations, plain):
    """``_plain_arrays``' compiled form (``_inputs.plain_table``) accepts exactly the inputs its Python
    form accepts, and reads the same arrays from them: hostile ids, items and coordinates included."""
    import scrimp_runtime.planning.planner as planner_module

    if planner_module._inputs is None:
        pytest.skip("the compiled extension is not built")
    planner = Planner(GridMap.from_text("\n".join(["..........", ".#........"] + [".........."] * 8)), model, seed=0)
    for case in (observations, plain, {**plain, **observations}):
        compiled = planner._plain_arrays(case)
        python = reference_form(planner_module, "_inputs", planner._plain_arrays, case)
        assert (compiled is None) == (python is None), case
        if python is not None:
            assert compiled.dtype == python.dtype == np.int64 and np.array_equal(compiled, python), case


@settings(max_examples=300, deadline=None)
@given(team=st.dictionaries(st.integers(0, 12), st.tuples(st.tuples(st.integers(0, 4), st.integers(0, 5)), st.tuples(st.integers(0, 4), st.integers(0, 5))),
                            min_size=1, max_size=8), ascending=st.booleans())
def test_the_compiled_team_checks_decide_as_the_numpy_ones(model, team, ascending):
    """``_validate`` with the compiled team checks (``_inputs.ordered_team``) returns the same arrays, or
    refuses with the same message, as with the numpy ones: ids in any order, shared cells, goals in
    another region of the map, cells on its obstacles."""
    import scrimp_runtime.planning.planner as planner_module

    if planner_module._inputs is None:
        pytest.skip("the compiled extension is not built")
    planner = Planner(GridMap.from_text("......\n.#....\n######\n......\n..#..."), model, seed=0)  # two regions
    case = dict(sorted(team.items())) if ascending else team

    def outcome(validate):
        try:
            return validate(case)
        except PlannerInputError as error:
            return str(error)

    compiled, numpy_form = outcome(planner._validate), outcome(lambda c: reference_form(planner_module, "_inputs", planner._validate, c))
    if isinstance(numpy_form, str):
        assert compiled == numpy_form
    else:
        assert all(a.dtype == b.dtype == np.int64 and a.flags.c_contiguous and np.array_equal(a, b) for a, b in zip(compiled, numpy_form))


def test_the_compiled_team_checks_refuse_what_the_planner_sorts_or_refuses():
    import scrimp_runtime.planning.planner as planner_module

    if planner_module._inputs is None:
        pytest.skip("the compiled extension is not built")
    labels = np.array([[0, 0, 0], [-1, -1, -1], [1, 1, 1]], np.int64)
    check = lambda *rows: planner_module._inputs.ordered_team(np.array(rows, np.int64).reshape(-1, 5), labels, 3)  # noqa: E731
    assert check([1, 0, 0, 0, 2], [4, 2, 0, 2, 1])
    assert check()  # no agent
    assert not check([4, 0, 0, 0, 2], [1, 2, 0, 2, 1])  # ids descending: the planner sorts them
    assert not check([1, 0, 0, 0, 2], [1, 2, 0, 2, 1])  # one id twice
    assert not check([1, 0, 0, 0, 2], [4, 0, 0, 0, 1])  # one cell twice
    assert not check([1, 0, 0, 2, 2], [4, 2, 0, 2, 1])  # a goal in the other region
    assert not check([1, 0, 0, 0, 3], [4, 2, 0, 2, 1])  # a goal off the map
    with pytest.raises(ValueError, match="N \\* 5 int64"):
        planner_module._inputs.ordered_team(np.zeros(4, np.int64), labels, 3)
    with pytest.raises(ValueError, match="height \\* width int64"):
        planner_module._inputs.ordered_team(np.zeros(5, np.int64), labels, 4)


def test_the_compiled_input_reading_refuses_a_wrong_output_buffer():
    import scrimp_runtime.planning.planner as planner_module

    if planner_module._inputs is None:
        pytest.skip("the compiled extension is not built")
    with pytest.raises(ValueError, match="len\\(observations\\) \\* 5"):
        planner_module._inputs.plain_table({1: ((0, 0), (1, 1))}, planner_module._PLAIN_INTS, planner_module._PAIRS, AgentObservation,
                                           np.empty(4, dtype=np.int64))
    table, obstacles = np.array([[0, 1, 1, 0, 0]], np.int64), np.zeros((2, 3), np.uint8)
    assert planner_module._inputs.on_free_cells(table, obstacles, 2, 3)
    assert not planner_module._inputs.on_free_cells(table, obstacles, 1, 6)  # the same bytes, another shape: row 1 is off the map
    with pytest.raises(ValueError, match="N \\* 5 int64"):
        planner_module._inputs.on_free_cells(table[:, :4], obstacles, 2, 3)
    with pytest.raises(ValueError, match="height \\* width bytes"):
        planner_module._inputs.on_free_cells(table, obstacles, 3, 3)


@pytest.mark.parametrize(
    "starts, goals, max_steps, message",
    [
        ([[0.5, 0.9]], [[1, 1]], 10, "starts must be integers"),
        ([[float("nan"), 0]], [[1, 1]], 10, "starts must be integers"),
        ([["a", "b"]], [[1, 1]], 10, "starts must be integers"),
        ([[0, 0]], [[True, 1]], 10, "goals must be integers"),
        ([[0, 0]], [[1, 1]], 2.5, "max_steps must be a non-negative integer"),
        ([[0, 0]], [[1, 1]], -1, "max_steps must be a non-negative integer"),
        ([[0, 0]], [[1, 1]], True, "max_steps must be a non-negative integer"),
        ([[0, 0, 0]], [[1, 1, 1]], 10, "must be \\(N, 2\\) arrays"),
    ],
)
def test_solve_refuses_what_it_would_truncate(model, starts, goals, max_steps, message):
    planner = Planner(GridMap.builtin("empty-10"), model, seed=0)
    with pytest.raises(PlannerInputError, match=message):
        planner.solve(starts, goals, max_steps=max_steps)
    assert planner.solve([[0, 0]], [[9.0, 9.0]], max_steps=3).paths.shape == (4, 1, 2)  # integral floats are fine (18 cells away)


def test_seeds_are_64_bit_words_and_model_paths_expand_home(model, package, monkeypatch, tmp_path):
    grid = GridMap.builtin("empty-10")
    for seed in (-1, 2**64, True, 1.5):
        with pytest.raises(ScrimpError, match="seed must be an integer in 0..2"):
            Planner(grid, model, seed=seed)
    Planner(grid, model, seed=2**64 - 1)
    home = tmp_path / "home"
    shutil.copytree(package, home / "models" / "m")
    monkeypatch.setenv("HOME", str(home))
    assert Planner(grid, "~/models/m", seed=0).model.info.path == home / "models" / "m"


def test_planner_configuration_errors(model):
    grid = GridMap.builtin("empty-10")
    with pytest.raises(ScrimpError, match="tie_break"):
        Planner(grid, model, tie_break="coin")
    with pytest.raises(ScrimpError, match="comm_radius"):
        Planner(grid, model, comm_radius=-1)
    with pytest.raises(ScrimpError, match="grid must be a GridMap"):
        Planner("empty-10", model)


def test_solve_reports_paths_and_metrics(model):
    instance = random_instance(4, 6, 8, 0.0)
    result = Planner(instance.grid, model, seed=0, comm_radius=3.0).solve(instance.starts, instance.goals, max_steps=15)
    assert result.paths.shape[1:] == (6, 2) and np.array_equal(result.paths[0], instance.starts)
    assert result.paths.shape[0] == result.actions.shape[0] + 1
    assert result.metrics.num_agents == 6 and result.metrics.episode_length <= 15


@pytest.mark.parametrize("precision, tolerance", [("fp16", 1e-2), ("int8", 1e-1)])
def test_reduced_precision_packages_are_verified_and_run(tmp_path, precision, tolerance):
    torch.manual_seed(1)
    net = SCRIMPNet(network_config("compact"))
    report = export_package(net, tmp_path / precision, precision=precision)
    assert report["precision"] == precision and report["tolerance"] == tolerance
    assert all(error <= tolerance for error in report["max_abs_error"].values())
    assert report["argmax_agreement"] >= 0.95
    instance = random_instance(0, 6, 8, 0.1)
    decisions = Planner(instance.grid, load_model(tmp_path / precision), seed=0).step(observations(instance))
    assert len(decisions) == 6
    with pytest.raises(ScrimpError, match="agrees with torch"):
        export_package(net, tmp_path / "strict", precision=precision, min_agreement=1.01)
    assert not (tmp_path / "strict").exists()
    with pytest.raises(ScrimpError, match="precision must be one of"):
        export_package(net, tmp_path / "x", precision="bf16")


@pytest.mark.parametrize("tie_break", ["value", "pibt"])
def test_trainer_and_planner_take_the_same_steps(package, tie_break, monkeypatch):
    """The torch trainer's decision step and the ONNX Planner agree move for move (same ids, same seed), the
    shield's settling again where a joint move would return the team to a configuration (9x9 mazes) included."""
    from scrimp_runtime.env.environment import VectorScrimpEnv
    from scrimp_runtime.planning import pibt
    from scrimp_runtime.world.families import family_map
    from scrimp_runtime.world.scenario import random_instance_on
    from training.agents import Agents
    from training.config import make_config

    returned = []
    returns = pibt.Revisits.returns
    monkeypatch.setattr(pibt.Revisits, "returns", lambda self, cells: returned.append(returns(self, cells)) or returned[-1])
    torch.manual_seed(0)
    net = SCRIMPNet(network_config("compact")).eval()  # the weights of the session's package
    model = load_model(package)
    cases = [(seed, random_instance(seed, 8, 10, 0.15), 10) for seed in range(3)]
    cases += [(seed, random_instance_on(family_map("maze", 9, seed), 4, seed), 9) for seed in (113, 184)]
    for seed, instance, side in cases:
        n = instance.num_agents
        config = make_config("compact", None, [f"num_agents={n}", f"world_size={side}", f"tie_break={tie_break}"])
        env = VectorScrimpEnv(1, config.env_config(intrinsic=False))
        agents = Agents(net, config, 1)
        observation, _ = env.reset(seed=seed, instances=[instance])
        planner = Planner(instance.grid, model, seed=seed, tie_break=tie_break)
        cells = instance.starts.copy()
        for t in range(40):
            actions, *_ = agents.act(env, observation, seed, t, False)
            decisions = planner.step(observations(instance, cells))
            assert actions.tolist() == [decisions[k].action for k in range(n)], (seed, t)
            observation, _, terminated, _, _ = env.step(actions)
            cells = np.array([decisions[k].next_cell for k in range(n)])
            if terminated[0]:
                break
    assert (sum(bool(r.any()) for r in returned) > 0) == (tie_break == "pibt")  # (the value mode keeps no configurations)


def test_world_demo_runs_the_planner_with_a_model(package, capsys):
    from scrimp_runtime.cli import main

    assert main(["demo", "--model", str(package), "--agents", "4", "--map", "empty-10", "--max-steps", "20", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["policy"].startswith("SCRIMP") and result["steps"] <= 20
    assert main(["demo", "--model", str(package) + "-missing", "--policy", "scrimp"]) == 2


def test_an_agent_held_back_by_its_executor_counts_as_having_stayed(model):
    grid = GridMap.builtin("empty-10")
    agents = {0: ((5, 5), (0, 0)), 1: ((9, 9), (9, 0))}
    seed = next(s for s in range(50) if Planner(grid, model, seed=s).step(agents)[0].next_cell != agents[0][0])

    def after_first_step():
        planner = Planner(grid, model, seed=seed)
        first = planner.step(agents)
        return planner, {0: agents[0], 1: (first[1].next_cell, agents[1][1])}  # agent 0 was held in place

    held_planner, held = after_first_step()
    held_planner.step(held)
    told, _ = after_first_step()  # the same, but told outright that agent 0 stayed
    told.last_actions[0], told.expected_cells[0] = 0, agents[0][0]
    told.step(held)
    unaware, _ = after_first_step()  # believes agent 0 moved (its last-action input is the move)
    unaware.expected_cells[0] = agents[0][0]
    unaware.step(held)
    assert np.array_equal(held_planner.h, told.h) and np.array_equal(held_planner.last_actions, told.last_actions)
    assert not np.array_equal(held_planner.h[0], unaware.h[0])


def test_carrying_the_same_team_equals_the_general_carry(model, monkeypatch):
    """``_carry_everyone`` (the team and goals of the last step) carries what the general rule carries,
    agents held back by their executors included (their last action reads "stay")."""
    instance = random_instance(5, 20, 10, 0.2)
    planner = Planner(instance.grid, model, seed=5)
    n, ids, rng = instance.num_agents, np.arange(instance.num_agents), np.random.default_rng(5)
    cells, held_back = instance.starts.copy(), 0
    for step in range(10):
        planner.step({k: (tuple(cells[k]), tuple(instance.goals[k])) for k in range(n)})
        previous, cells = cells, planner.expected_cells.copy()
        for k in np.flatnonzero(rng.random(n) < 0.3):  # held back, where no one else enters its cell
            if not any(np.array_equal(previous[k], cells[j]) for j in range(n) if j != k):
                cells[k], held_back = previous[k], held_back + 1
        assert planner._same_team(ids, instance.goals)
        fast = planner._carry_state(ids, cells, instance.goals)
        with monkeypatch.context() as patch:
            patch.setattr(planner, "_same_team", lambda ids, goals: False)
            general = planner._carry_state(ids, cells, instance.goals)
        h, c, messages, buffer, histories, (counters, waits) = fast
        h2, c2, messages2, buffer2, histories2, (counters2, waits2) = general
        for a, b in [(h, h2), (c, c2), (messages, messages2), (buffer.positions, buffer2.positions), (buffer.sizes, buffer2.sizes),
                     (counters, counters2), (waits, waits2), *zip(histories, histories2)]:
            assert a.dtype == b.dtype and np.array_equal(a, b), step
        assert buffer.positions is not planner.buffer.positions  # the step steps its buffer in place: a copy
    assert held_back > 0 and np.any(planner.last_actions != 0)


@pytest.mark.parametrize("tie_break", ["pibt", "value"])
def test_a_step_writes_nothing_into_the_state_it_carried(model, tie_break):
    """The step shares the last step's state arrays it only reads (recurrent state, messages, rewards,
    counters) instead of copying them: after a step, and after a step that fails, every array the
    planner held before holds what it held."""
    instance = random_instance(7, 16, 12, 0.2)
    planner = Planner(instance.grid, model, seed=7, tie_break=tie_break)
    n, cells = instance.num_agents, instance.starts.copy()
    names = ["h", "c", "messages", "reward_ex", "reward_in", "buffer_distance", "last_actions", "expected_cells", "counters", "waits", "ids", "goals"]
    for step in range(6):
        held = {name: getattr(planner, name) for name in names} | {"positions": planner.buffer.positions, "sizes": planner.buffer.sizes}
        before = {name: array.copy() for name, array in held.items()}
        if step == 5:  # a step that fails half way (after the forward pass) changes nothing either
            with pytest.MonkeyPatch.context() as patch:
                patch.setattr(planner, "settle", lambda *args, **kwargs: (_ for _ in ()).throw(RuntimeError("executor lost")))
                with pytest.raises(RuntimeError):
                    planner.step({k: (tuple(cells[k]), tuple(instance.goals[k])) for k in range(n)})
            assert all(getattr(planner, name) is held[name] for name in names)
        else:
            decisions = planner.step({k: (tuple(cells[k]), tuple(instance.goals[k])) for k in range(n)})
            cells = np.array([decisions[k].next_cell for k in range(n)])
        for name, array in held.items():
            np.testing.assert_array_equal(array, before[name], err_msg=f"{name} at step {step}")


@pytest.mark.parametrize("tie_break", ["pibt", "value"])
def test_settling_one_row_gives_that_row_of_settling_the_team(model, tie_break):
    """A Zenoh agent settles the team's joint move but asks for its own rewards and buffer only
    (``settle(rows=[me])``): they must be that row of the team's, blocking and intrinsic terms included."""
    from scrimp_runtime.planning.planner import Team

    instance = random_instance(3, 24, 8, 0.2)
    planner = Planner(instance.grid, model, seed=3, tie_break=tie_break)
    planner.intrinsic_weight = 0.2  # the intrinsic reward in play (the random model was not trained for it)
    cells, n, blocked = instance.starts.copy(), instance.num_agents, 0
    for step in range(12):
        ids = np.arange(n)
        h, c, messages, buffer, histories, (counters, waits) = planner._carry_state(ids, cells, instance.goals)
        out = planner.forward(ids, cells, instance.goals, messages, h, c, histories, ids, step)
        priorities = planner.own_priorities(cells, instance.goals, out.values, counters, waits)

        def settle(rows=None):
            team_buffer = buffer.copy()
            team = Team(out.proposed, out.policies, out.values, out.h_next, out.c_next, out.fused, team_buffer, priorities)
            return planner.settle(ids, cells, instance.goals, team, step, rows=rows), team_buffer

        everyone, everyone_buffer = settle()
        for k in range(n):
            mine, my_buffer = settle(np.array([k]))
            assert np.array_equal(mine.actions, everyone.actions) and np.array_equal(mine.targets, everyone.targets)
            for name in ("reward_ex", "reward_in", "buffer_distance"):
                assert getattr(mine, name).tolist() == [getattr(everyone, name)[k]], (step, k, name)
            assert np.array_equal(my_buffer.positions[k], everyone_buffer.positions[k]) and my_buffer.sizes[k] == everyone_buffer.sizes[k]
        on_goal = np.all(everyone.targets == instance.goals, axis=1)
        blocked += int(blocking_counts(planner.distances, everyone.targets, instance.goals, on_goal).sum())
        planner.step({k: (tuple(cells[k]), tuple(instance.goals[k])) for k in range(n)})
        cells = planner.expected_cells.copy()
    assert blocked > 0  # some agent on its goal was blocking, so the blocking term was compared too


def test_decision_conflict_is_false_only_when_there_was_none():
    """``if decision.conflict:`` must mean "was in a conflict" (the plain string "none" was always true)."""
    import json

    from scrimp_runtime import Conflict

    assert not Conflict.NONE and all(Conflict(name) for name in ("won", "lost: took an alternative", "lost: stayed", "stopped", "pushed aside"))
    assert Conflict.NONE == "none" and Conflict.LOST_STAYED.startswith("lost") and str(Conflict.WON) == "won"
    assert f"{Conflict.PUSHED}" == "pushed aside" and json.dumps({"c": Conflict.NONE}) == '{"c": "none"}'
    grid = GridMap.from_text(".....")
    planner = Planner(grid, seed=0)
    decisions = planner.step({0: ((0, 1), (0, 4)), 1: ((0, 2), (0, 0))})  # face to face in a corridor
    kinds = {k: d.conflict for k, d in decisions.items()}
    assert all(isinstance(c, Conflict) for c in kinds.values())
    assert all(bool(c) == (c != "none") for c in kinds.values())
    assert any(kinds.values()), kinds  # they meet: one of them is in a conflict


def test_the_model_sessions_do_not_spin_between_runs():
    """Spinning pools (onnxruntime's default) made threads=2 up to 4x slower than 1 (bench_planner --threads 1,2)."""
    from scrimp_runtime import load_model
    from scrimp_runtime.planning.model import SplitBatch

    model = load_model(None, threads=2)
    assert set(model.sessions) == set(model.parallel) == {"encoder", "comm", "heads"}
    assert set(model.pooled) <= set(model.parallel) and all(isinstance(rows, int) and rows >= 1 for rows in model.pooled.values())
    split = model.parallel["encoder"]  # the encoder's batch is split over the one-thread session
    assert isinstance(split, SplitBatch) and split.session is model.sessions["encoder"] and split.parts == 2
    for sessions, threads in ((model.sessions, 1), ({name: model.parallel[name] for name in ("comm", "heads")}, 2)):
        for session in sessions.values():
            options = session.get_session_options()
            assert options.intra_op_num_threads == threads
            assert options.get_session_config_entry("session.intra_op.allow_spinning") == "0"
    assert load_model(None).parallel == {} == load_model(None).pooled  # one thread: one session per graph


def everything_at_once(model):
    """``model`` with every call on its parallel form, whatever was measured at load."""
    model.pooled = {name: 1 for name in model.parallel}
    return model


def test_two_threads_decide_what_one_does_whichever_session_runs_a_call(model, package):
    """With threads > 1 each graph runs on the one-thread session or on its parallel form (the pool's
    session; for the encoder its batch split into chunks, beside the comm graph), as measured at load
    (``pooled``); all give the same outputs bit for bit, so decisions never depend on it."""
    from scrimp_runtime import load_model

    two = load_model(package, threads=2)
    everything = everything_at_once(load_model(package, threads=2))
    assert set(two.pooled) <= {"encoder", "comm", "heads"}
    rng = np.random.default_rng(0)
    for rows in (1, 7, 64, 200):
        feeds = {name: {k: (rng.standard_normal(v.shape).astype(v.dtype) if v.dtype == np.float32 else v) for k, v in graph.items()}
                 for name, graph in two._feeds(rows).items()}
        for name in ("encoder", "comm", "heads"):
            one = two.sessions[name].run(None, feeds[name])
            pool = two.parallel[name].run(None, feeds[name])
            assert all(np.array_equal(a, b) for a, b in zip(one, pool)), (name, rows)
        # the encoder's chunks with the comm graph beside them (every batch, whatever was measured)
        (feat, h_next, c_next), fused = everything.encoder_and_comm(*feeds["encoder"].values(), *feeds["comm"].values())
        alone = two.sessions["encoder"].run(None, feeds["encoder"]) + two.sessions["comm"].run(None, feeds["comm"])
        assert all(np.array_equal(a, b) for a, b in zip((feat, h_next, c_next, fused), alone)), rows
    instance = random_instance(2, 40, 14, 0.2)
    runs = []
    for chosen in (two, everything, model):  # two threads as calibrated, all on the parallel forms, one thread
        planner = Planner(instance.grid, chosen, seed=2, tie_break="value")
        cells, steps = instance.starts.copy(), []
        for _ in range(8):
            decisions = planner.step(observations(instance, cells))
            cells = np.array([decisions[k].next_cell for k in range(instance.num_agents)])
            steps.append(decisions)
        runs.append(steps)
    assert runs[0] == runs[2] and runs[1] == runs[2]  # every decision, its policy and values included


def test_shared_calls_run_at_once_in_order_and_raise_what_a_call_raised():
    """``run_shared``: the caller and the workers take the calls in turn; results come back in the calls'
    order whichever thread ran them; a call's exception reaches the caller once no call runs any more;
    and a worker that is busy elsewhere never holds the caller up."""
    import threading
    from concurrent.futures import ThreadPoolExecutor

    from scrimp_runtime.planning.model import run_shared

    workers = ThreadPoolExecutor(1, thread_name_prefix="test-shared")
    started = threading.Event()

    def waits_for_the_other():  # returns only if another thread runs the next call meanwhile
        assert started.wait(10), "the calls did not run at once"
        return "first", threading.current_thread().name

    def lets_the_first_end():
        started.set()
        return "second", threading.current_thread().name

    calls = [waits_for_the_other, lets_the_first_end] + [lambda k=k: (k, threading.current_thread().name) for k in range(6)]
    results = run_shared(calls, workers, 2)
    assert [r[0] for r in results] == ["first", "second", *range(6)]
    assert {results[0][1], results[1][1]} == {threading.current_thread().name, "test-shared_0"}
    assert run_shared([lambda: 1], workers, 2) == [1]  # one call: the caller alone

    def fails():
        raise ValueError("a bad chunk")

    ran = []
    with pytest.raises(ValueError, match="a bad chunk"):
        run_shared([fails] + [lambda k=k: ran.append(k) for k in range(4)], workers, 2)
    done = sorted(ran)
    threading.Event().wait(0.05)
    assert sorted(ran) == done and set(done) <= set(range(4))  # no call runs after the error came back

    # a worker that never comes (busy elsewhere; or gone, in a forked process): the caller runs every call
    release = threading.Event()
    busy = workers.submit(release.wait, 30)
    try:
        assert run_shared([lambda k=k: (k, threading.current_thread().name) for k in range(5)], workers, 2) == [
            (k, threading.current_thread().name) for k in range(5)]
    finally:
        release.set()
    assert busy.result() is True
    workers.shutdown()


def _leaves_of_goals(hold_goals, tie_break="pibt", candidate_order=None):
    """Steps where an agent on its goal moved: (whether stay was its most likely action, its conflict)."""
    bundled = load_model(None)
    leaves = []
    for seed in range(3):
        instance = random_instance(seed, 32, 20, 0.3)
        planner = Planner(instance.grid, bundled, seed=seed, tie_break=tie_break, hold_goals=hold_goals, candidate_order=candidate_order)
        cells = instance.starts.copy()
        for _ in range(60):
            decisions = planner.step(observations(instance, cells))
            for k, d in decisions.items():
                if tuple(cells[k]) == tuple(instance.goals[k]) and d.action != 0:
                    leaves.append((int(np.argmax(d.probabilities)) == 0, str(d.conflict)))
            cells = np.array([decisions[k].next_cell for k in range(32)])
    return leaves


def test_agents_hold_their_goals_under_the_shield():
    """With the shield (hold_goals by default) an agent whose policy prefers to stay on its goal leaves
    it only when pushed aside; under the candidate order "policy", sampling (hold_goals=False) lets such
    agents wander off now and then, and under the shield's own order ("closer": a proposal that moves
    away from the goal is not put first) it does not."""
    held = [conflict for prefers_stay, conflict in _leaves_of_goals(None) if prefers_stay]
    assert held and set(held) == {"pushed aside"}
    sampled = [conflict for prefers_stay, conflict in _leaves_of_goals(False, candidate_order="policy") if prefers_stay]
    assert "none" in sampled
    assert {conflict for prefers_stay, conflict in _leaves_of_goals(False) if prefers_stay} <= {"pushed aside"}
    warehouse = GridMap.builtin("warehouse")
    assert Planner(warehouse, tie_break="pibt").hold_goals and not Planner(warehouse, tie_break="value").hold_goals
    assert Planner(warehouse, tie_break="value", hold_goals=True).hold_goals
    with pytest.raises(ScrimpError, match="hold_goals must be True, False or None"):
        Planner(warehouse, hold_goals="yes")


def test_the_same_seed_gives_equal_decisions_in_two_planners(model):
    instance = random_instance(4, 10, 10, 0.2)
    first, second = (Planner(instance.grid, model, seed=9).step(observations(instance)) for _ in range(2))
    assert first == second  # Decision == Decision compares the policies too
    assert first != Planner(instance.grid, model, seed=10).step(observations(instance))


@pytest.mark.parametrize("threads", [0, -1, 2.5, True, "2", None])
def test_a_bad_thread_count_is_refused_with_the_reason(package, threads):
    from scrimp_runtime import load_model

    with pytest.raises(ScrimpError, match="threads must be an integer >= 1"):
        load_model(package, threads=threads)
    with pytest.raises(ScrimpError, match="threads must be an integer >= 1"):
        Planner(GridMap.builtin("empty-10"), package, threads=threads)


def test_the_pool_is_kept_for_the_graphs_it_does_not_slow_down_from_the_batch_of_a_millisecond(package):
    """``Model._calibrate`` with sessions of known speed: a graph over 10% slower on the pool never uses
    it; the others use it from the batch whose one-thread time reaches ``POOL_FROM_SECONDS`` (1 ms)."""
    import time as clock

    from scrimp_runtime import load_model
    from scrimp_runtime.planning import model as model_module

    class Timed:
        def __init__(self, seconds):
            self.seconds = seconds

        def run(self, outputs, feeds):
            end = clock.perf_counter() + self.seconds
            while clock.perf_counter() < end:
                pass
            return []

    two = load_model(package, threads=2)
    rows = model_module.PROBE_ROWS
    # encoder: 2 ms on one thread, 1 ms on the pool; comm: 0.4 ms against 0.6 ms; heads: 0.4 ms on both (no gain, no loss)
    two.sessions = {"encoder": Timed(2e-3), "comm": Timed(0.4e-3), "heads": Timed(0.4e-3)}
    two.parallel = {"encoder": Timed(1e-3), "comm": Timed(0.6e-3), "heads": Timed(0.4e-3)}
    pooled = two._calibrate()
    assert set(pooled) == {"encoder", "heads"}
    start = model_module.POOL_FROM_SECONDS
    assert abs(pooled["encoder"] - start * rows / 2e-3) <= 1  # 32 agents: 1 ms at 2 ms per 64
    assert abs(pooled["heads"] - start * rows / 0.4e-3) <= 4  # 160 agents
    two.pooled = pooled
    calls = []
    two.parallel["encoder"].run = lambda outputs, feeds: calls.append("pool") or []
    two.sessions["encoder"].run = lambda outputs, feeds: calls.append("one") or []
    two._run("encoder", {}, pooled["encoder"] - 1)
    two._run("encoder", {}, pooled["encoder"])
    assert calls == ["one", "pool"]


def test_the_tiled_comm_block_equals_the_masked_whole_team_block(monkeypatch):
    """With a comm radius and a large team the comm block runs tile by tile (no (N, N) mask): each row as
    the whole team's masked block gives it, up to float rounding, whatever the agents' spread over tiles."""
    from scrimp_runtime.world.families import family_map

    grid = family_map("warehouse", 60, 1)
    instance = random_instance_on(grid, 300, seed=1)
    for radius in (2.5, 5, 9):
        planner = Planner(grid, seed=0, comm_radius=radius)
        messages = np.random.default_rng(int(radius * 2)).normal(size=(300, planner.model.info.message_size)).astype(np.float32)
        rank = np.arange(300) % planner.model.info.agent_index_table
        whole = planner.model.comm(messages, rank, planner._comm_mask(instance.starts))
        assert np.abs(planner._tiled_comm(instance.starts, messages, rank) - whole).max() < 1e-5
    monkeypatch.setattr(planner_module, "TILED_COMM_AGENTS", 1)  # the step itself on the tiled path
    tiled, masked = Planner(grid, seed=0, comm_radius=5), Planner(grid, seed=0, comm_radius=5)
    monkeypatch.setattr(masked, "_tiled_comm", None)  # (never called by a planner below the threshold)
    cells = instance.starts
    for _ in range(3):
        request = {k: (tuple(cells[k]), tuple(instance.goals[k])) for k in range(300)}
        got = tiled.step(request)
        monkeypatch.setattr(planner_module, "TILED_COMM_AGENTS", 10**9)
        want = masked.step(request)
        monkeypatch.setattr(planner_module, "TILED_COMM_AGENTS", 1)
        assert max(float(np.abs(np.asarray(got[k].probabilities) - np.asarray(want[k].probabilities)).max()) for k in range(300)) < 1e-4
        cells = np.array([got[k].next_cell for k in range(300)])


def test_a_shared_goal_is_refused_by_solve_before_any_step_and_accepted_by_step(model):
    """Two robots with one goal: ``solve`` can never end (it ran to max_steps, solved=False), so it refuses the
    instance at once, the planner's agents kept; ``step`` takes it (a lifelong pick station) and stays conflict-free."""
    planner = Planner(GridMap.builtin("empty-10"), model, seed=0)
    planner.step({4: ((2, 2), (7, 7))})
    with pytest.raises(PlannerInputError, match=r"^agents 0 and 1: two goals in cell \(5, 5\) \(an instance is solved only when every agent"):
        planner.solve([[0, 0], [9, 9]], [[5, 5], [5, 5]], max_steps=64)
    assert planner.ids.tolist() == [4]  # nothing lost
    with pytest.raises(PlannerInputError, match=r"agent 1: start \(1, 1\) is on an obstacle"):
        Planner(GridMap.from_text("...\n.@."), model, seed=0).solve([[0, 0], [1, 1]], [[0, 2], [1, 2]])
    cells = {0: (0, 0), 1: (9, 9)}
    for _ in range(25):
        decisions = planner.step({k: (cell, (5, 5)) for k, cell in cells.items()})
        cells = {k: decisions[k].next_cell for k in cells}
        assert cells[0] != cells[1]
    assert (5, 5) in cells.values()
