"""The ONNX exporter: turns a SCRIMP training checkpoint into the model package the runtime loads.

``scrimp-export CHECKPOINT OUT`` (``exporter.export``) writes ``encoder.onnx``, ``comm.onnx``,
``heads.onnx`` and ``model.json``, verified against torch before it is moved into place; the model
contract is in ``scrimp_runtime.planning.model``.
"""
