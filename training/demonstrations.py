"""A store of the expert's demonstrations, kept across iterations and runs (a folder outside the repository).

Solving crowded instances is the expensive part of an imitation iteration (the expert's ECBS runs up
to its time limit, then falls back). Every plan the trainer gets from the expert is written here, one
``.npz`` file per demonstration (map, starts, goals, joint actions, which solver made it and whether
it solved the instance), so that later imitation iterations, and later runs pointed at the same
folder, can clone stored demonstrations instead of solving again (``TrainConfig.demo_store``,
``demo_replay``). Files are written to a temporary name and renamed, so a reader never sees half a
file; a file that cannot be read is skipped and counted, never fatal.

Each demonstration has a kind, ``fresh`` (the expert solving an instance from its starts) or ``relabelled``
(the expert's plan from a state the policy reached where it fell behind: ``training.relabel``), and the
family of its map (``maze``, ``rooms``, ``warehouse``, ``city``, ``random``; ``""`` unknown). Both are in
the file's name, ``NNNN-KIND-FAMILY-DIGEST.npz`` (files of the older form ``NNNN-DIGEST.npz`` read as
fresh of an unknown family), so ``sample`` can draw a chosen mix of them without opening every file.
"""

from __future__ import annotations

import hashlib
import os
import re
from dataclasses import dataclass
from pathlib import Path

import math

import numpy as np

from scrimp_runtime.errors import ScrimpError
from scrimp_runtime.world.families import FAMILIES
from scrimp_runtime.world.grid import GridMap
from scrimp_runtime.world.scenario import Instance


KINDS = ("fresh", "relabelled")
DEMO_FAMILIES = (*FAMILIES, "random")
_NAME = re.compile(r"^(\d{4})-(?:(fresh|relabelled)-([a-z]*)-)?([0-9a-f]{24})\.npz$")


@dataclass(frozen=True)
class Demonstration:
    instance: Instance
    actions: np.ndarray  # (T, N) int64
    solver: str
    solved: bool
    kind: str = "fresh"
    family: str = ""


def family_of(grid: GridMap) -> str:
    """The family a map was generated from, by its name (``maze-24-7``, ``random-10-0.300``), else ``""``."""
    head = (grid.name or "").split("-")[0]
    return head if head in DEMO_FAMILIES else ""


def parse_mix(text: str) -> dict[str, float]:
    """``"maze=2,warehouse=1"`` -> ``{"maze": 2.0, "warehouse": 1.0}`` (relative weights, ``""`` -> ``{}``)."""
    weights = {}
    for item in filter(None, (part.strip() for part in text.split(","))):
        name, sep, raw = item.partition("=")
        try:
            weight = float(raw) if sep else math.nan
        except ValueError:
            weight = math.nan
        if not re.fullmatch(r"[a-z]+", name) or not (weight >= 0 and math.isfinite(weight)):
            raise ScrimpError(f"a mix is NAME=WEIGHT,... with weights >= 0 (for example maze=2,warehouse=1), got {item!r} in {text!r}")
        weights[name] = weight
    if weights and not sum(weights.values()) > 0:
        raise ScrimpError(f"a mix needs a weight > 0, got {text!r}")
    return weights


class DemonstrationStore:
    """Demonstrations in ``folder`` (created on first write)."""

    def __init__(self, folder: str | os.PathLike) -> None:
        self.folder = Path(folder).expanduser()
        self.skipped = 0  # files that could not be read

    def add(self, instance: Instance, actions: np.ndarray, solver: str, solved: bool, kind: str = "fresh", family: str = "") -> Path:
        if kind not in KINDS or not re.fullmatch(r"[a-z]*", family):
            raise ScrimpError(f"a demonstration's kind is one of {', '.join(KINDS)} and its family lower-case letters, got {kind!r}, {family!r}")
        actions = np.asarray(actions, dtype=np.int8)
        arrays = {"obstacles": np.packbits(instance.grid.obstacles, axis=None), "shape": np.array(instance.grid.shape),
                  "starts": instance.starts.astype(np.int16), "goals": instance.goals.astype(np.int16), "actions": actions,
                  "solver": np.array(solver), "solved": np.array(bool(solved))}
        digest = hashlib.sha256(b"".join(np.ascontiguousarray(v).tobytes() for v in arrays.values())).hexdigest()[:24]
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            path = self.folder / f"{instance.num_agents:04d}-{kind}-{family}-{digest}.npz"
            if not path.exists():
                partial = self.folder / f".{digest}.{os.getpid()}.tmp.npz"
                np.savez_compressed(partial, **arrays)
                partial.replace(path)
        except OSError as error:
            raise ScrimpError(f"cannot write a demonstration into {str(self.folder)!r}: {error}") from None
        return path

    def paths(self, num_agents: int) -> list[Path]:
        """Stored demonstrations of teams of ``num_agents``, in a fixed order."""
        if not self.folder.is_dir():
            return []
        return sorted(self.folder.glob(f"{num_agents:04d}-*.npz"))

    def load(self, path: Path) -> Demonstration | None:
        try:
            with np.load(path, allow_pickle=False) as data:
                shape = tuple(int(v) for v in data["shape"])
                obstacles = np.unpackbits(data["obstacles"], count=shape[0] * shape[1]).reshape(shape).astype(bool)
                instance = Instance(GridMap(obstacles), data["starts"].astype(np.int64), data["goals"].astype(np.int64))
                actions = data["actions"].astype(np.int64)
                if actions.ndim != 2 or actions.shape[1] != instance.num_agents or actions.min(initial=0) < 0 or actions.max(initial=0) > 4:
                    raise ValueError(f"actions of shape {actions.shape}")
                match = _NAME.match(path.name)
                kind, family = (match.group(2) or "fresh", match.group(3) or "") if match else ("fresh", "")
                return Demonstration(instance, actions, str(data["solver"]), bool(data["solved"]), kind, family)
        except (OSError, ValueError, KeyError, ScrimpError):
            self.skipped += 1
            return None

    def sample(self, count: int, num_agents: int, rng: np.random.Generator, max_shape: tuple[int, int],
               relabelled: float | None = None, families: dict[str, float] | None = None) -> list[Demonstration] | None:
        """``count`` distinct stored demonstrations of ``num_agents`` agents on maps no larger than
        ``max_shape``, drawn with ``rng``; None when the store does not hold that many.

        The mix, when asked for: ``relabelled`` the share of relabelled windows (each draw is one with
        that probability, else a fresh demonstration), ``families`` relative weights of the families
        (``parse_mix``); a draw whose group is used up falls back to the rest. Without either, every
        stored demonstration is as likely (the order of one permutation)."""
        paths = self.paths(num_agents)
        if relabelled is None and not families:
            order = [paths[k] for k in rng.permutation(len(paths))]
        else:
            order = self._mixed(paths, rng, relabelled, families or {})
        chosen = []
        for path in order:
            demo = self.load(path)
            if demo is not None and demo.instance.grid.height <= max_shape[0] and demo.instance.grid.width <= max_shape[1]:
                chosen.append(demo)
                if len(chosen) == count:
                    return chosen
        return None

    @staticmethod
    def _mixed(paths: list[Path], rng: np.random.Generator, relabelled: float | None, families: dict[str, float]) -> list[Path]:
        """Every path once, in the order of draws from the mix (groups by kind and family)."""
        groups: dict[tuple[str, str], list[Path]] = {}
        for path in paths:
            match = _NAME.match(path.name)
            key = (match.group(2) or "fresh", match.group(3) or "") if match else ("fresh", "")
            groups.setdefault(key, []).append(path)
        for key in groups:
            groups[key] = [groups[key][k] for k in rng.permutation(len(groups[key]))]
        order = []
        while any(groups.values()):
            left = [key for key, items in groups.items() if items]
            kinds = {kind for kind, _ in left}
            if relabelled is not None and len(kinds) == 2:  # relabelled with probability ``relabelled``
                kind = "relabelled" if float(rng.random()) < relabelled else "fresh"
                left = [key for key in left if key[0] == kind]
            sizes = np.array([float(len(groups[key])) for key in left])
            weights = sizes
            if families:  # each family by its weight, the groups of one family by their sizes
                totals = {}
                for key, size in zip(left, sizes):
                    totals[key[1]] = totals.get(key[1], 0.0) + size
                weights = np.array([families.get(family, 0.0) * size / totals[family] for (_, family), size in zip(left, sizes)])
                if not weights.sum() > 0:
                    weights = sizes  # only families outside the mix are left: as they come
            key = left[int(rng.choice(len(left), p=weights / weights.sum()))]
            order.append(groups[key].pop())
        return order
