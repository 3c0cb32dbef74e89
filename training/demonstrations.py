"""A store of the expert's demonstrations, kept across iterations and runs (a folder outside the repository).

Solving crowded instances is the expensive part of an imitation iteration (the expert's ECBS runs up
to its time limit, then falls back). Every plan the trainer gets from the expert is written here, one
``.npz`` file per demonstration (map, starts, goals, joint actions, which solver made it and whether
it solved the instance), so that later imitation iterations, and later runs pointed at the same
folder, can clone stored demonstrations instead of solving again (``TrainConfig.demo_store``,
``demo_replay``). Files are written to a temporary name and renamed, so a reader never sees half a
file; a file that cannot be read is skipped and counted, never fatal.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from scrimp_runtime.errors import ScrimpError
from scrimp_runtime.world.grid import GridMap
from scrimp_runtime.world.scenario import Instance


@dataclass(frozen=True)
class Demonstration:
    instance: Instance
    actions: np.ndarray  # (T, N) int64
    solver: str
    solved: bool


class DemonstrationStore:
    """Demonstrations in ``folder`` (created on first write)."""

    def __init__(self, folder: str | os.PathLike) -> None:
        self.folder = Path(folder).expanduser()
        self.skipped = 0  # files that could not be read

    def add(self, instance: Instance, actions: np.ndarray, solver: str, solved: bool) -> Path:
        actions = np.asarray(actions, dtype=np.int8)
        arrays = {"obstacles": np.packbits(instance.grid.obstacles, axis=None), "shape": np.array(instance.grid.shape),
                  "starts": instance.starts.astype(np.int16), "goals": instance.goals.astype(np.int16), "actions": actions,
                  "solver": np.array(solver), "solved": np.array(bool(solved))}
        digest = hashlib.sha256(b"".join(np.ascontiguousarray(v).tobytes() for v in arrays.values())).hexdigest()[:24]
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            path = self.folder / f"{instance.num_agents:04d}-{digest}.npz"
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
                return Demonstration(instance, actions, str(data["solver"]), bool(data["solved"]))
        except (OSError, ValueError, KeyError, ScrimpError):
            self.skipped += 1
            return None

    def sample(self, count: int, num_agents: int, rng: np.random.Generator, max_shape: tuple[int, int]) -> list[Demonstration] | None:
        """``count`` distinct stored demonstrations of ``num_agents`` agents on maps no larger than
        ``max_shape``, drawn with ``rng``; None when the store does not hold that many."""
        paths = self.paths(num_agents)
        chosen = []
        for k in rng.permutation(len(paths)):
            demo = self.load(paths[k])
            if demo is not None and demo.instance.grid.height <= max_shape[0] and demo.instance.grid.width <= max_shape[1]:
                chosen.append(demo)
                if len(chosen) == count:
                    return chosen
        return None
