"""The training environment: batched worlds with rewards, episodic-buffer bonuses and resets, in the
Gymnasium / PettingZoo style (``ScrimpEnv``, ``VectorScrimpEnv``), on top of the world.

May import: ``scrimp_runtime.world``, ``scrimp_runtime.errors`` and numpy. Never the deployment path,
the fleet, onnxruntime, zenoh or torch.
"""
