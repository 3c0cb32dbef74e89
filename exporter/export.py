"""scrimp-export: a training checkpoint -> the ONNX model package the runtime loads.

    scrimp-export runs/compact/checkpoint.pt models/compact
    scrimp-export --random --preset compact models/random-compact   # an untrained model, for tests

The package is a folder with the three graphs of the model contract (docs/architecture.md), each with a
dynamic agent axis ``N`` and the package metadata in its ``metadata_props``, and ``model.json``:

- ``encoder.onnx``: ``obs (N,8,F,F), vec (N,7), h (N,H), c (N,H) -> feat (N,D), h_next, c_next``
- ``comm.onnx``: ``messages (N,M), agent_index (N,) int64, mask (N,N) bool -> fused (N,M)``
  (pass an all-true mask for global communication)
- ``heads.onnx``: ``feat, h_next, fused -> logits (N,5), value_ex (N,), value_in (N,), blocking (N,),
  message (N,M)``

After writing, the export is verified: onnxruntime's outputs must match torch's within ``tolerance``
(1e-5) for N = 1, 2, 8 and 128 on random inputs, and every graph must pass ``onnx.checker``. The
package is written to a temporary folder and moved into place only when it passed, so a failed export
leaves nothing behind.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import warnings
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import torch
from torch import nn

from scrimp_runtime.console import ArgumentParser
from scrimp_runtime.errors import ScrimpError
from scrimp_runtime.planning.model import MODEL_FORMAT_VERSION, GRAPH_SPECS, package_metadata
from scrimp_runtime.world.observation import NUM_CHANNELS, VECTOR_SIZE
from training.network import PRESETS, NetworkConfig, SCRIMPNet, network_config

VERIFY_SIZES = (1, 2, 8, 128)


class CommWithMask(nn.Module):
    """The comm block with its mask as a required input (all true = global communication)."""

    def __init__(self, comm: nn.Module) -> None:
        super().__init__()
        self.comm = comm

    def forward(self, messages, agent_index, mask):
        return self.comm(messages, agent_index, mask)


def graph_modules(net: SCRIMPNet) -> dict[str, nn.Module]:
    return {"encoder": net.encoder, "comm": CommWithMask(net.comm), "heads": net.heads}


def example_inputs(config: NetworkConfig, n: int, rng: np.random.Generator) -> dict[str, dict[str, np.ndarray]]:
    """Random inputs of every graph for ``n`` agents (binary observation maps, as the world makes them)."""
    f = config.fov
    mask = rng.random((n, n)) < 0.6
    np.fill_diagonal(mask, True)
    return {
        "encoder": {
            "obs": (rng.random((n, NUM_CHANNELS, f, f)) < 0.3).astype(np.float32),
            "vec": rng.normal(size=(n, VECTOR_SIZE)).astype(np.float32),
            "h": rng.normal(size=(n, config.lstm_size)).astype(np.float32) * 0.5,
            "c": rng.normal(size=(n, config.lstm_size)).astype(np.float32) * 0.5,
        },
        "comm": {
            "messages": rng.normal(size=(n, config.message_size)).astype(np.float32),
            "agent_index": rng.integers(0, config.agent_index_table, n).astype(np.int64),
            "mask": mask,
        },
        "heads": {
            "feat": np.abs(rng.normal(size=(n, config.feature_size))).astype(np.float32),
            "h_next": np.tanh(rng.normal(size=(n, config.lstm_size))).astype(np.float32),
            "fused": rng.normal(size=(n, config.message_size)).astype(np.float32),
        },
    }


PRECISIONS = {"fp32": 1e-5, "fp16": 1e-2, "int8": 1e-1}  # the default tolerance of each precision
MIN_ARGMAX_AGREEMENT = 0.95


def export_package(
    net: SCRIMPNet,
    out: str | os.PathLike,
    training: dict | None = None,
    tolerance: float | None = None,
    seed: int = 0,
    precision: str = "fp32",
    min_agreement: float = MIN_ARGMAX_AGREEMENT,
) -> dict:
    """Write and verify the model package of ``net`` at ``out``; returns the verification report.

    ``precision`` fp16 or int8 stores the weights that way (fp16 keeps float32 inputs and outputs;
    int8 is onnxruntime's dynamic quantization, with 7-bit weights so that CPUs without VNNI do not
    saturate); the package is then verified against torch with the
    precision's tolerance and must agree on the argmax action for ``min_agreement`` of random inputs
    run through all three graphs.
    """
    if precision not in PRECISIONS:
        raise ScrimpError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    tolerance = PRECISIONS[precision] if tolerance is None else tolerance
    out = Path(out)
    net = net.eval()
    config = net.config
    metadata = package_metadata(config.as_dict(), training or {}) | {"scrimp.precision": precision}
    rng = np.random.default_rng(seed)
    staging = Path(tempfile.mkdtemp(prefix=".scrimp-export-", dir=out.parent if out.parent.exists() else None))
    staging.chmod(0o755)  # mkdtemp makes it private; a model package is meant to be read by anyone
    try:
        for name, module in graph_modules(net).items():
            spec = GRAPH_SPECS[name]
            inputs = example_inputs(config, 3, rng)[name]
            args = tuple(torch.as_tensor(inputs[key]) for key in spec["inputs"])
            dynamic = {key: {0: "N"} for key in (*spec["inputs"], *spec["outputs"])}
            dynamic["mask"] = {0: "N", 1: "N"} if name == "comm" else None
            dynamic = {k: v for k, v in dynamic.items() if v is not None}
            path = staging / f"{name}.onnx"
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                torch.onnx.export(
                    module, args, str(path), input_names=list(spec["inputs"]), output_names=list(spec["outputs"]),
                    dynamic_axes=dynamic, opset_version=17, dynamo=False,
                )
            model = onnx.load(str(path))
            for key, value in (metadata | {"scrimp.graph": name}).items():
                entry = model.metadata_props.add()
                entry.key, entry.value = key, value
            onnx.checker.check_model(model, full_check=True)
            onnx.save(model, str(path))
        report = verify_package(net, staging, min(tolerance, PRECISIONS["fp32"]), seed)
        if precision != "fp32":
            for name in GRAPH_SPECS:
                _convert(staging / f"{name}.onnx", precision, metadata | {"scrimp.graph": name})
            report = verify_package(net, staging, tolerance, seed) | {"fp32_max_abs_error": report["max_abs_error"]}
            report["argmax_agreement"] = argmax_agreement(net, staging, seed)
            if report["argmax_agreement"] < min_agreement:
                raise ScrimpError(f"export check failed: {precision} agrees with torch on {report['argmax_agreement']:.3f} of actions (< {min_agreement})")
        report["precision"] = precision
        manifest = {"format_version": MODEL_FORMAT_VERSION, "graphs": {n: f"{n}.onnx" for n in GRAPH_SPECS}, "metadata": metadata, "verification": report}
        (staging / "model.json").write_text(json.dumps(manifest, indent=2))
        if out.exists():
            shutil.rmtree(out)
        out.parent.mkdir(parents=True, exist_ok=True)
        os.replace(staging, out)
    finally:
        if staging.exists():
            shutil.rmtree(staging)
    return report


def _convert(path: Path, precision: str, metadata: dict) -> None:
    """Store a graph's weights in fp16 or int8, keeping its metadata."""
    if precision == "fp16":
        from onnxruntime.transformers.float16 import convert_float_to_float16

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            model = convert_float_to_float16(onnx.load(str(path)), keep_io_types=True)
        _sort_topologically(model.graph)  # the converter appends its input casts at the end
    else:
        from onnxruntime.quantization import QuantType, quantize_dynamic

        quantized = path.with_name(path.stem + ".int8.onnx")
        # 7-bit weights (reduce_range): on x86 CPUs without VNNI (AVX2 only) onnxruntime's u8 x s8 kernels
        # add pairs of products in saturating 16-bit lanes, and full 8-bit weights overflowed there (the
        # compact encoder differed from torch by 0.63); with 7 bits no pair can, so every CPU computes alike
        quantize_dynamic(str(path), str(quantized), weight_type=QuantType.QInt8, reduce_range=True)
        model = onnx.load(str(quantized))
        quantized.unlink()
    del model.metadata_props[:]
    for key, value in metadata.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.checker.check_model(model)
    onnx.save(model, str(path))


def _sort_topologically(graph) -> None:
    """Reorder ``graph.node`` so that every node comes after the producers of its inputs."""
    ready = {i.name for i in graph.input} | {t.name for t in graph.initializer} | {""}
    pending, ordered = list(graph.node), []
    while pending:
        remaining = []
        for node in pending:
            if all(name in ready for name in node.input):
                ordered.append(node)
                ready.update(node.output)
            else:
                remaining.append(node)
        if len(remaining) == len(pending):
            raise ScrimpError("export failed: the fp16 graph has a cycle or a missing input")
        pending = remaining
    del graph.node[:]
    graph.node.extend(ordered)


@torch.no_grad()
def argmax_agreement(net: SCRIMPNet, folder: Path, seed: int = 0, n: int = 256) -> float:
    """Fraction of random agents whose argmax action is the same through the package and through torch."""
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    run = {name: ort.InferenceSession(str(folder / f"{name}.onnx"), options, providers=["CPUExecutionProvider"]).run for name in GRAPH_SPECS}
    inputs = example_inputs(net.config, n, np.random.default_rng(seed + 2))
    enc, com = inputs["encoder"], inputs["comm"]
    feat, h_next, _ = run["encoder"](None, enc)
    fused = run["comm"](None, com)[0]
    logits = run["heads"](None, {"feat": feat, "h_next": h_next, "fused": fused})[0]
    t_feat, t_h, _ = net.encoder(*(torch.as_tensor(enc[k]) for k in ("obs", "vec", "h", "c")))
    t_fused = net.comm(*(torch.as_tensor(com[k]) for k in ("messages", "agent_index", "mask")))
    t_logits = net.heads(t_feat, t_h, t_fused)[0].numpy()
    return float(np.mean(np.argmax(logits, axis=1) == np.argmax(t_logits, axis=1)))


@torch.no_grad()
def verify_package(net: SCRIMPNet, folder: Path, tolerance: float, seed: int = 0) -> dict:
    """Largest |onnxruntime - torch| per graph over N = 1, 2, 8, 128; raises when above ``tolerance``."""
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    sessions = {name: ort.InferenceSession(str(folder / f"{name}.onnx"), options, providers=["CPUExecutionProvider"]) for name in GRAPH_SPECS}
    modules = graph_modules(net)
    rng = np.random.default_rng(seed + 1)
    worst = {name: 0.0 for name in GRAPH_SPECS}
    for n in VERIFY_SIZES:
        inputs = example_inputs(net.config, n, rng)
        for name, session in sessions.items():
            spec = GRAPH_SPECS[name]
            got = session.run(list(spec["outputs"]), inputs[name])
            expected = modules[name](*(torch.as_tensor(inputs[name][key]) for key in spec["inputs"]))
            expected = expected if isinstance(expected, tuple) else (expected,)
            for output, value, reference in zip(spec["outputs"], got, expected):
                if value.shape != tuple(reference.shape):
                    raise ScrimpError(f"export check failed: {name}.{output} has shape {value.shape} for N={n}, torch {tuple(reference.shape)}")
                worst[name] = max(worst[name], float(np.abs(value - reference.numpy()).max()))
    bad = {name: error for name, error in worst.items() if error > tolerance}
    if bad:
        raise ScrimpError(f"export check failed: onnxruntime differs from torch by {bad} (tolerance {tolerance:g})")
    return {"sizes": list(VERIFY_SIZES), "tolerance": tolerance, "max_abs_error": worst}


def load_network(checkpoint: str | os.PathLike) -> tuple[SCRIMPNet, dict]:
    """SCRIMPNet and its training summary from a ``scrimp-train`` checkpoint (weights only are used)."""
    path = Path(checkpoint)
    try:
        payload = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as error:
        raise ScrimpError(f"{path}: not a readable checkpoint ({type(error).__name__}: {error})") from None
    if not isinstance(payload, dict) or "network_config" not in payload or "model" not in payload:
        raise ScrimpError(f"{path}: not a SCRIMP checkpoint (no network_config / model)")
    try:
        net = SCRIMPNet(NetworkConfig(**payload["network_config"]))
        net.load_state_dict(payload["model"])
    except (TypeError, RuntimeError) as error:
        raise ScrimpError(f"{path}: weights do not fit the network config: {error}") from None
    training = {"train_config": payload.get("train_config", {}), "state": payload.get("state", {})}
    return net, training


def main(argv: list[str] | None = None) -> int:
    parser = ArgumentParser(prog="scrimp-export", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint", nargs="?", help="a scrimp-train checkpoint.pt (or a weights file with the same keys)")
    parser.add_argument("out", help="model package folder to write")
    parser.add_argument("--random", action="store_true", help="export a randomly initialised network instead of a checkpoint")
    parser.add_argument("--preset", default="compact", choices=sorted(PRESETS), help="network preset for --random")
    parser.add_argument("--seed", type=int, default=0, help="seed of --random weights and of the verification inputs")
    parser.add_argument("--precision", default="fp32", choices=sorted(PRECISIONS), help="weight precision (fp16/int8 are verified with a looser tolerance and argmax agreement)")
    parser.add_argument("--tolerance", type=float, help=f"largest allowed |onnxruntime - torch| (default per precision: {PRECISIONS})")
    parser.add_argument("--min-agreement", type=float, default=MIN_ARGMAX_AGREEMENT, help="least argmax agreement for fp16/int8")
    parser.add_argument("--json", action="store_true", help="print the verification report as JSON")
    args = parser.parse_args(argv)
    try:
        if args.random:
            torch.manual_seed(args.seed)
            net, training = SCRIMPNet(network_config(args.preset)), {"note": f"random weights, seed {args.seed}"}
        elif args.checkpoint:
            net, training = load_network(args.checkpoint)
        else:
            raise ScrimpError("give a checkpoint, or --random")
        report = export_package(net, args.out, training, args.tolerance, args.seed, args.precision, args.min_agreement)
    except ScrimpError as error:
        print(f"scrimp-export: error: {error}", file=sys.stderr)
        return 2
    print(json.dumps(report) if args.json else f"wrote {args.out}: max |onnxruntime - torch| {report['max_abs_error']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
