"""ONNX exporter: turns a SCRIMP training checkpoint into the model package the runtime loads.

Not built yet: it arrives with the issue "ONNX exporter and the runtime Planner".
"""
