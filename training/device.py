"""The learner's torch device; rollouts, demonstrations and evaluations always act with a CPU copy."""

from __future__ import annotations

import torch

from scrimp_runtime.errors import ScrimpError


def learner_device(name: str) -> torch.device:
    """The learner's device for ``TrainConfig.device`` ("auto": the GPU when torch sees one)."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(name)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ScrimpError(f"TrainConfig.device {name!r}: torch sees no CUDA GPU (device=auto picks the CPU then)")
    return device


def needs_policy_copy(device: torch.device) -> bool:
    """Whether the rollouts need a CPU copy of the learner's network (they do when it lives elsewhere)."""
    return device.type != "cpu"
