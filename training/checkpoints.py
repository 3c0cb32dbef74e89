"""Checkpoints (weights, Adam's state, configs, counters; written atomically) and weights-only files."""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import torch

from scrimp_runtime.errors import ScrimpError

from .config import TrainConfig


def save_checkpoint(path: Path, net, optimizer, config: TrainConfig, state: dict) -> None:
    """Weights, optimizer, configs and counters, written atomically."""
    payload = {
        "format": 1,
        "train_config": dataclasses.asdict(config),
        "network_config": net.config.as_dict(),
        "model": net.state_dict(),
        "optimizer": optimizer.state_dict(),
        "state": state,
    }
    _save_atomically(payload, path)


def _save_atomically(payload: dict, path: Path) -> None:
    """torch.save to a temporary file in the same folder, then an atomic rename: never a half file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        torch.save(payload, tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def save_weights(checkpoint: str | Path, out: str | Path) -> Path:
    """A small file to fine-tune from: the weights, configs and counters of a checkpoint, no optimizer."""
    payload = torch.load(Path(checkpoint), map_location="cpu", weights_only=False)
    if not isinstance(payload, dict) or payload.get("format") != 1:
        raise ScrimpError(f"{checkpoint}: not a SCRIMP training checkpoint")
    light = {key: payload[key] for key in ("format", "train_config", "network_config", "model", "state")}
    light["optimizer"] = None
    out = Path(out)
    _save_atomically(light, out)
    return out


def load_checkpoint(path: Path, net, optimizer) -> dict:
    try:
        payload = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as error:  # torch raises many kinds on a damaged file
        raise ScrimpError(f"{path}: not a readable checkpoint ({type(error).__name__}: {error})") from None
    if not isinstance(payload, dict) or payload.get("format") != 1:
        raise ScrimpError(f"{path}: not a SCRIMP training checkpoint (format {payload.get('format') if isinstance(payload, dict) else None})")
    if payload["network_config"] != net.config.as_dict():
        raise ScrimpError(f"{path}: checkpoint of another network config {payload['network_config']} (this run: {net.config.as_dict()})")
    net.load_state_dict(payload["model"])
    if optimizer is not None:
        if payload.get("optimizer") is None:
            raise ScrimpError(f"{path}: a weights file without optimizer state cannot be resumed; use init_weights")
        try:
            optimizer.load_state_dict(payload["optimizer"])
        except ValueError as error:  # another set of learned parameters (TrainConfig.trainable)
            raise ScrimpError(f"{path}: its optimizer state learns other parameters than this run ({error}); "
                              "start a new run with init_weights to change trainable") from None
    return payload["state"]
