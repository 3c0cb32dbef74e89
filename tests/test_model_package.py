"""The model loader's refusals, on copies of the bundled package: manifest metadata of the wrong type
or out of range, and graphs or weights that are not finite (no torch needed)."""

from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest

from scrimp_runtime import GridMap
from scrimp_runtime.planning.model import MANIFEST_SIZES, ModelError, bundled_model_path, load_model
from scrimp_runtime.planning.planner import Planner


def edited_copy(tmp_path, edit):
    """A copy of the bundled package whose manifest ``edit(metadata, training)`` changed in place
    (``training`` is the decoded ``scrimp.training``, written back as JSON unless ``edit`` replaced it)."""
    copy = tmp_path / "m"
    shutil.copytree(bundled_model_path(), copy)
    manifest = json.loads((copy / "model.json").read_text())
    meta = manifest["metadata"]
    original = meta["scrimp.training"]
    training = json.loads(original)
    edit(meta, training)
    if meta.get("scrimp.training") == original:
        meta["scrimp.training"] = json.dumps(training)  # a NaN is written as NaN, which json reads back
    (copy / "model.json").write_text(json.dumps(manifest))
    return copy


def setter(key, value):
    return lambda meta, training: meta.__setitem__(key, value)


def train_config(key, value):
    return lambda meta, training: training["train_config"].__setitem__(key, value)


@pytest.mark.parametrize(
    "edit, message",
    [
        (setter("scrimp.fov", [3]), "metadata scrimp.fov must be an integer, got [3]"),
        (setter("scrimp.fov", 3.0), "metadata scrimp.fov must be an integer, got 3.0"),
        (setter("scrimp.fov", True), "metadata scrimp.fov must be an integer, got True"),
        (setter("scrimp.fov", "65"), "FOV 65 is not an odd integer in 3..63"),
        (setter("scrimp.feature_size", 1e12), "metadata scrimp.feature_size must be an integer, got 1000000000000.0"),
        (setter("scrimp.feature_size", "1000000000000"), "feature_size 1000000000000 must be in 1..8192"),  # 3.6 TiB for the probe
        (setter("scrimp.lstm_size", "-64"), "lstm_size -64 must be in 1..8192"),
        (setter("scrimp.agent_index_table", "1e3"), "metadata scrimp.agent_index_table must be an integer, got '1e3'"),
        (lambda meta, training: meta.pop("scrimp.message_size"), "metadata lacks scrimp.message_size"),
        (setter("scrimp.network", 5), "metadata scrimp.network must be a JSON object in a string, got 5"),
        (setter("scrimp.network", "[1, 2]"), "metadata scrimp.network must be a JSON object in a string, got '[1, 2]'"),
        (setter("scrimp.network", "{not json"), "metadata scrimp.network must be a JSON object in a string, got '{not json'"),
        (setter("scrimp.training", {"state": {}}), "metadata scrimp.training must be a JSON object in a string, got {'state': {}}"),
        (lambda meta, training: training.__setitem__("state", []), "scrimp.training's state must be an object, got []"),
        (lambda meta, training: training.__setitem__("train_config", "x"), "scrimp.training's train_config must be an object, got 'x'"),
        (lambda meta, training: training["state"].__setitem__("world_steps", "10"),
         "scrimp.training's state.world_steps must be an integer >= 0, got '10'"),
        (lambda meta, training: training["state"].__setitem__("world_steps", -1), "state.world_steps must be an integer >= 0, got -1"),
        (train_config("intrinsic_weight", "abc"), "scrimp.training's train_config.intrinsic_weight must be a finite number, got 'abc'"),
        (train_config("intrinsic_weight", float("nan")), "scrimp.training's train_config.intrinsic_weight must be a finite number, got nan"),
        (train_config("intrinsic_weight", float("inf")), "train_config.intrinsic_weight must be a finite number, got inf"),
        (train_config("intrinsic_weight", 10**400), "train_config.intrinsic_weight must be a finite number, got 1000"),
        (train_config("intrinsic_start", None), "scrimp.training's train_config.intrinsic_start must be a number, got None"),
    ],
)
def test_manifest_metadata_of_the_wrong_type_or_range_is_one_error_naming_the_field(tmp_path, edit, message):
    copy = edited_copy(tmp_path, edit)
    with pytest.raises(ModelError) as info:
        load_model(copy)
    assert str(info.value).startswith(f"{copy / 'model.json'}: "), str(info.value)
    assert message in str(info.value), str(info.value)


def test_the_sizes_are_bounded_before_anything_of_their_size_is_allocated():
    assert MANIFEST_SIZES["feature_size"][1] * 4 * 64 < 2**30  # the calibration's 64-agent probe of the largest layer: under 1 GiB
    assert all(low >= 1 for low, _ in MANIFEST_SIZES.values())


def test_the_effective_intrinsic_weight_is_the_manifests_once_its_start_is_reached(tmp_path):
    bundled = load_model()
    assert bundled.info.intrinsic_weight == 0.0  # the bundled model stopped before intrinsic_start
    started = load_model(edited_copy(tmp_path, train_config("intrinsic_start", 0)))
    assert started.info.intrinsic_weight == 0.2
    planner = Planner(GridMap.builtin("empty-10"), started, seed=0)
    assert planner.intrinsic_weight == 0.2


def _nan_output(graph_file, output: str) -> None:
    """Make ``output`` of an ONNX graph NaN: the node that computed it now feeds ``output * NaN``."""
    onnx = pytest.importorskip("onnx")
    from onnx import helper, numpy_helper

    model = onnx.load(str(graph_file))
    graph = model.graph
    for node in graph.node:
        node.output[:] = [f"{output}_finite" if name == output else name for name in node.output]
        node.input[:] = [f"{output}_finite" if name == output else name for name in node.input]
    graph.initializer.append(numpy_helper.from_array(np.array(math.nan, np.float32), "not_a_number"))
    graph.node.append(helper.make_node("Mul", [f"{output}_finite", "not_a_number"], [output]))
    onnx.save(model, str(graph_file))


@pytest.mark.parametrize("graph, output", [("heads", "logits"), ("heads", "value_in"), ("encoder", "c_next"), ("comm", "fused")])
def test_a_package_whose_graphs_compute_nan_is_refused_at_load(tmp_path, graph, output):
    copy = tmp_path / "m"
    shutil.copytree(bundled_model_path(), copy)
    _nan_output(copy / f"{graph}.onnx", output)
    with pytest.raises(ModelError) as info:
        load_model(copy)
    assert f"{copy}: output {output} of the {graph} graph is not finite (nan)" in str(info.value), str(info.value)


def test_a_manifest_that_is_a_fifo_or_a_device_is_refused_at_once(tmp_path):
    import os
    import shutil

    from scrimp_runtime.planning.model import ModelError, bundled_model_path, load_model

    for name, make in (("fifo", lambda p: os.mkfifo(p)), ("zero", lambda p: os.symlink("/dev/zero", p))):
        copy = tmp_path / name
        shutil.copytree(bundled_model_path(), copy)
        (copy / "model.json").unlink()
        make(copy / "model.json")
        with pytest.raises(ModelError, match="model.json.*not a regular file"):
            load_model(copy)
