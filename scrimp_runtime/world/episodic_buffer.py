"""The episodic buffer of SCRIMP's intrinsic reward, for all agents at once.

Per agent, up to ``capacity`` (80) remembered positions. Each step, for an agent off its goal: a
threshold ``tau`` is drawn from {1, 2, 3}; the position is *novel* when every remembered position is at
Euclidean distance ``>= tau``, and the intrinsic reward is ``phi * (beta - delta)`` with ``delta = 0``
when novel and 1 when familiar (so 0.2 or 0). The position is remembered when it is at least ``rho``
(3) from all remembered ones; when the buffer is full it overwrites a random slot. Agents on their goal
get no intrinsic reward and store nothing.

The buffer starts each episode holding the start cell (as the authors' code does; the paper says empty):
that keeps the minimum-distance input of the observation finite from the first step.

The random threshold and slot are inputs (``thresholds``, ``slot_uniforms``), drawn by the caller from
keyed randomness so that separate processes reproduce the same rewards.

``min_distance`` and ``step`` also have a compiled form, the optional extension ``_buffer`` (the same
numbers: the squared distances are of whole cells, exact; ``tests/test_episodic_buffer.py`` holds the
two forms equal).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import ScrimpError

try:
    from . import _buffer
except ImportError:  # built without a C compiler: the numpy form
    _buffer = None


@dataclass(frozen=True)
class EpisodicBufferConfig:
    """The episodic buffer's settings (the paper's values): its capacity, the distance ``rho`` at which a
    position is stored, the intrinsic reward's scale ``phi`` and offset ``beta``, and the thresholds tau
    is drawn from."""

    capacity: int = 80
    rho: float = 3.0  # a position is stored when at least this far from all stored ones
    phi: float = 0.2  # scale of the intrinsic reward
    beta: float = 1.0
    thresholds: tuple[int, ...] = (1, 2, 3)  # tau is drawn uniformly from these

    def __post_init__(self) -> None:
        if self.capacity < 1:
            raise ScrimpError(f"EpisodicBufferConfig.capacity must be >= 1, got {self.capacity}")
        if self.rho <= 0:
            raise ScrimpError(f"EpisodicBufferConfig.rho must be > 0, got {self.rho}")
        if not self.thresholds or min(self.thresholds) <= 0:
            raise ScrimpError(f"EpisodicBufferConfig.thresholds must be positive, got {self.thresholds}")


class EpisodicBuffer:
    """Remembered positions of ``N`` agents: ``positions (N, capacity, 2)``, ``sizes (N,)``."""

    def __init__(self, num_agents: int, config: EpisodicBufferConfig | None = None) -> None:
        self.config = config or EpisodicBufferConfig()
        self.positions = np.zeros((num_agents, self.config.capacity, 2), dtype=np.float64)
        self.sizes = np.zeros(num_agents, dtype=np.int64)
        self._slot_index = np.arange(self.config.capacity)[None, :]
        self._thresholds = np.asarray(self.config.thresholds, dtype=np.float64)  # draw_thresholds' choices

    def __len__(self) -> int:
        return len(self.sizes)

    def copy(self) -> "EpisodicBuffer":
        """A buffer with the same settings and its own copy of the memories."""
        twin = object.__new__(EpisodicBuffer)  # (the settings' arrays are shared: nothing writes them)
        twin.config, twin._slot_index, twin._thresholds = self.config, self._slot_index, self._thresholds
        twin.positions, twin.sizes = self.positions.copy(), self.sizes.copy()
        return twin

    def reset(self, starts: np.ndarray, agents: np.ndarray | None = None) -> None:
        """Start an episode for ``agents`` (default: all) with their start cells as the only memory."""
        index = np.arange(len(self.sizes)) if agents is None else np.asarray(agents, dtype=np.int64)
        self.positions[index] = 0.0
        self.positions[index, 0] = np.asarray(starts, dtype=np.float64).reshape(-1, 2)
        self.sizes[index] = 1

    def min_distance(self, cells: np.ndarray, agents: np.ndarray | None = None) -> np.ndarray:
        """Euclidean distance from each agent's cell to its nearest remembered position.

        ``cells`` is ``(N, 2)``, or ``(len(agents), 2)`` for the agents listed in ``agents``.
        """
        if _buffer is not None:
            rows = self._rows(agents)
            nearest = np.empty(len(rows))
            _buffer.min_distance(self.positions, self.sizes, self.config.capacity, rows, _cells(cells), nearest)
            return nearest
        sizes = self.sizes if agents is None else self.sizes[agents]
        used = int(sizes.max()) if len(sizes) else 0  # the slots past every agent's size hold nothing
        stored = self.positions[:, :used] if agents is None else self.positions[agents, :used]
        delta = stored - np.asarray(cells, dtype=np.float64)[:, None, :]
        squared = np.einsum("nmk,nmk->nm", delta, delta)
        squared[self._slot_index[:, :used] >= sizes[:, None]] = np.inf
        return np.sqrt(squared.min(axis=1, initial=np.inf))

    def score(
        self, cells: np.ndarray, on_goal: np.ndarray, thresholds: np.ndarray, agents: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(intrinsic_reward, min_distance)`` the cells would earn, without storing anything.

        With ``agents``, the arrays are for those agents only (the hypotheses of tie-breaking).
        """
        config = self.config
        nearest = self.min_distance(cells, agents)
        novel = nearest >= np.asarray(thresholds)
        reward = np.where(np.asarray(on_goal, dtype=bool), 0.0, np.where(novel, config.phi * config.beta, config.phi * (config.beta - 1.0)))
        return reward, nearest

    def step(
        self, cells: np.ndarray, on_goal: np.ndarray, thresholds: np.ndarray, slot_uniforms: np.ndarray, agents: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Score and store this step's cells; returns ``(intrinsic_reward (N,), min_distance (N,))``.

        ``thresholds (N,)`` are the drawn ``tau``; ``slot_uniforms (N,)`` in [0, 1) pick the slot to
        overwrite when a buffer is full. ``min_distance`` is measured before the cell is stored. With
        ``agents`` (indices) only their buffers step, and every array, inputs and outputs, is theirs.
        """
        config = self.config
        rows = self._rows(agents)
        if _buffer is not None:
            reward, nearest = np.empty(len(rows)), np.empty(len(rows))
            _buffer.step(self.positions, self.sizes, config.capacity, rows, _cells(cells), np.ascontiguousarray(on_goal, dtype=bool),
                         np.ascontiguousarray(thresholds, dtype=np.float64), np.ascontiguousarray(slot_uniforms, dtype=np.float64),
                         float(config.rho), config.phi * config.beta, config.phi * (config.beta - 1.0), reward, nearest)
            return reward, nearest
        cells = np.asarray(cells, dtype=np.float64)
        reward, nearest = self.score(cells, on_goal, thresholds, None if agents is None else rows)
        store = ~np.asarray(on_goal, dtype=bool) & (nearest >= config.rho)
        sizes = self.sizes[rows]
        slot = np.where(sizes >= config.capacity, np.minimum((np.asarray(slot_uniforms) * config.capacity).astype(np.int64), config.capacity - 1), sizes)
        stored = np.flatnonzero(store)
        self.positions[rows[stored], slot[stored]] = cells[stored]
        self.sizes[rows[stored]] = np.minimum(sizes[stored] + 1, config.capacity)
        return reward, nearest

    def _rows(self, agents: np.ndarray | None) -> np.ndarray:
        """The agents' indices as int64 (all agents for ``None``)."""
        return np.arange(len(self.sizes)) if agents is None else np.ascontiguousarray(agents, dtype=np.int64).reshape(-1)

    def draw_thresholds(self, uniforms: np.ndarray) -> np.ndarray:
        """Map uniforms in [0, 1) to thresholds drawn uniformly from ``config.thresholds``."""
        choices = self._thresholds
        return choices[np.minimum((np.asarray(uniforms) * len(choices)).astype(np.int64), len(choices) - 1)]


def _cells(cells: np.ndarray) -> np.ndarray:
    """Cells as the extension reads them: a contiguous float64 ``(R, 2)``."""
    return np.ascontiguousarray(cells, dtype=np.float64).reshape(-1, 2)
