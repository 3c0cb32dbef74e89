"""Instances: a map with one start and one goal per agent.

- ``load_scenario(path, num_agents)`` reads a MovingAI ``.scen`` file (x is the column, y the row; the
  first N lines make the N-agent instance) and returns ``(starts, goals)`` as ``(N, 2)`` int arrays of
  ``(row, col)``; ``load_instance`` also loads the map the scenario names.
- ``random_instance`` draws instances from the paper's distribution, or with a fixed side, obstacle
  density and team size. Its randomness is keyed (see ``keyed_random``), so an instance is a pure
  function of its seed: the same seed gives the bit-identical instance on any machine and numpy version.
- ``Instance.save(prefix)`` writes ``prefix.map`` and ``prefix.scen``.
"""

from __future__ import annotations

import bisect

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .distance import DistanceCache
from ..errors import InstanceError, MapFormatError, ScrimpError, integer_array
from .grid import GridMap, _write_atomically, check_map_cells, read_text_file
from .keyed_random import Stream, keyed_uniform

# The paper's training distribution.
PAPER_WORLD_SIDES = (10, 25, 40)
PAPER_WORLD_SIDE_PROBABILITIES = (0.5, 0.25, 0.25)
PAPER_DENSITY_TRIANGLE = (0.0, 0.33, 0.5)  # (low, mode, high)
PAPER_NUM_AGENTS = 8


@dataclass(frozen=True, eq=False)
class Instance:
    """A MAPF instance: ``grid``, ``starts (N, 2)`` and ``goals (N, 2)`` as ``(row, col)``.

    ``max_steps`` is the instance's own step limit where it comes with one (a POGEMA config's
    ``max_episode_steps``); ``None``: the evaluation's.
    """

    grid: GridMap
    starts: np.ndarray
    goals: np.ndarray
    name: str = ""
    seed: int | None = field(default=None, compare=False)
    max_steps: int | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        if self.max_steps is not None and (isinstance(self.max_steps, (bool, np.bool_)) or not isinstance(self.max_steps, (int, np.integer))
                                           or self.max_steps < 1):
            raise InstanceError(f"an instance's max_steps must be None or an integer >= 1, got {self.max_steps!r}")
        starts = _as_cells(self.starts, "starts")
        goals = _as_cells(self.goals, "goals")
        if len(starts) != len(goals):
            raise InstanceError(f"{len(starts)} starts but {len(goals)} goals")
        object.__setattr__(self, "starts", starts)
        object.__setattr__(self, "goals", goals)
        validate_agents(self.grid, starts, goals)

    @property
    def num_agents(self) -> int:
        return len(self.starts)

    def save(self, prefix: str | os.PathLike) -> tuple[Path, Path]:
        """Write ``prefix.map`` and ``prefix.scen`` (MovingAI formats); returns both paths."""
        prefix = Path(prefix)
        map_path = prefix.with_name(prefix.name + ".map")
        scen_path = prefix.with_name(prefix.name + ".scen")
        self.grid.to_movingai(map_path)
        lengths = DistanceCache(self.grid).distances(self.goals, self.starts)
        lines = ["version 1"]
        for (s_row, s_col), (g_row, g_col), length in zip(self.starts, self.goals, lengths):
            lines.append(
                f"0\t{map_path.name}\t{self.grid.width}\t{self.grid.height}\t{s_col}\t{s_row}\t{g_col}\t{g_row}\t{float(length):.8f}"
            )
        _write_atomically(scen_path, "\n".join(lines) + "\n")
        return map_path, scen_path

    def __eq__(self, other: object) -> bool:
        return (
            isinstance(other, Instance)
            and self.grid == other.grid
            and np.array_equal(self.starts, other.starts)
            and np.array_equal(self.goals, other.goals)
        )

    __hash__ = None  # type: ignore[assignment]


def validate_agents(grid: GridMap, starts: np.ndarray, goals: np.ndarray, what: str = "agent",
                    error: type[ScrimpError] = InstanceError) -> None:
    """Raise ``error`` (``InstanceError``) naming the first agent whose start or goal makes the instance invalid.

    Checks, in order: inside the map, not on an obstacle, no two starts and no two goals in one cell
    (an instance is solved when every agent stands on its own goal, all at once), and the goal
    reachable from the start.
    """
    for name, cells in (("start", starts), ("goal", goals)):
        inside = grid.in_bounds(cells)
        if not inside.all():
            agent = int(np.argmin(inside))
            raise error(f"{what} {agent}: {name} {_cell(cells[agent])} is outside the {grid.height}x{grid.width} map")
        free = grid.is_free(cells)
        if not free.all():
            agent = int(np.argmin(free))
            raise error(f"{what} {agent}: {name} {_cell(cells[agent])} is on an obstacle")
        flat = cells[:, 0] * grid.width + cells[:, 1]
        _, first, counts = np.unique(flat, return_index=True, return_counts=True)
        if (counts > 1).any():
            cell = flat[first[np.argmax(counts > 1)]]
            agents = np.flatnonzero(flat == cell)
            shared = " (an instance is solved only when every agent stands on its own goal)" if name == "goal" else ""
            raise error(
                f"{what}s {int(agents[0])} and {int(agents[1])}: two {name}s in cell {_cell(cells[agents[0]])}{shared}"
            )
    labels = grid.components()
    reachable = labels[starts[:, 0], starts[:, 1]] == labels[goals[:, 0], goals[:, 1]]
    if not reachable.all():
        agent = int(np.argmin(reachable))
        raise error(f"{what} {agent}: goal {_cell(goals[agent])} is unreachable from start {_cell(starts[agent])}")


# -------------------------------------------------------------------- MovingAI scenarios
def load_scenario(path: str | os.PathLike, num_agents: int, grid: GridMap | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The first ``num_agents`` agents of a MovingAI ``.scen`` file as ``(starts, goals)``, ``(N, 2)`` ``(row, col)``.

    With ``grid`` (or the map the scenario names, found beside the file) every start and goal is
    checked against the map; without either, only against the width and height the file gives.
    """
    return _load_scenario(Path(path).expanduser(), num_agents, grid, "the grid given")


def _load_scenario(path: Path, num_agents: int, grid: GridMap | None, map_source: str) -> tuple[np.ndarray, np.ndarray]:
    """``load_scenario``; ``map_source`` is how its errors name ``grid`` (the map file's path, where there is one)."""
    if not isinstance(num_agents, (int, np.integer)) or isinstance(num_agents, bool) or num_agents < 1:
        raise ScrimpError(f"num_agents must be a positive integer, got {num_agents!r}")
    lines = read_text_file(path, "scenario file").splitlines()
    if not lines or not lines[0].strip().lower().startswith("version"):
        raise MapFormatError(f"{path}:1: expected a 'version 1' header, got {lines[0] if lines else ''!r}")
    version = lines[0].split()
    if len(version) != 2 or version[1] not in ("1", "1.0"):
        raise MapFormatError(f"{path}:1: unsupported scenario version {lines[0]!r} (supported: 'version 1')")
    records: list[tuple[int, str, int, int, int, int, int, int]] = []
    for line_no, raw in enumerate(lines[1:], start=2):
        if not raw.strip():
            continue
        if len(records) == num_agents:
            break
        parts = raw.split("\t") if "\t" in raw else raw.split()
        if len(parts) != 9:
            raise MapFormatError(f"{path}:{line_no}: expected 9 fields (bucket map width height sx sy gx gy length), got {len(parts)}")
        try:
            width, height, sx, sy, gx, gy = (int(parts[i]) for i in (2, 3, 4, 5, 6, 7))
            float(parts[8])
        except ValueError:
            raise MapFormatError(f"{path}:{line_no}: width, height, coordinates must be integers and length a number: {raw!r}") from None
        # checked here, on Python integers: a coordinate of 10**30 would not fit the int64 arrays below
        if width < 1 or height < 1:
            raise MapFormatError(f"{path}:{line_no}: width and height must be >= 1, got {width}x{height}")
        check_map_cells(height, width, f"{path}:{line_no}")
        for name, x, y in (("start", sx, sy), ("goal", gx, gy)):
            if not (0 <= x < width and 0 <= y < height):
                raise MapFormatError(f"{path}:{line_no}: {name} (x={x}, y={y}) is outside the {width}x{height} map")
        records.append((line_no, parts[1], width, height, sx, sy, gx, gy))
    if len(records) < num_agents:
        raise ScrimpError(f"{path}: {num_agents} agents requested but the scenario has only {len(records)}")
    if grid is None:
        beside = path.parent / records[0][1]
        if beside.is_file():
            grid, map_source = _named_map(path, records[0][0], records[0][1]), str(beside)
    starts = np.array([(r[5], r[4]) for r in records], dtype=np.int64)
    goals = np.array([(r[7], r[6]) for r in records], dtype=np.int64)
    for line_no, _, width, height, sx, sy, gx, gy in records:
        if grid is not None and (width, height) != (grid.width, grid.height):
            raise MapFormatError(
                f"{path}:{line_no}: scenario is for a {width}x{height} map, the map is {grid.width}x{grid.height} ({map_source})"
            )
        for name, x, y in (("start", sx, sy), ("goal", gx, gy)):
            if grid is not None and grid.obstacles[y, x]:
                raise MapFormatError(f"{path}:{line_no}: {name} (x={x}, y={y}) is on an obstacle")
    for name, cells in (("start", starts), ("goal", goals)):
        flat = cells[:, 0] * (1 << 32) + cells[:, 1]
        _, first_index, counts = np.unique(flat, return_index=True, return_counts=True)
        if (counts > 1).any():
            duplicate = np.flatnonzero(flat == flat[first_index[np.argmax(counts > 1)]])
            raise MapFormatError(
                f"{path}:{records[duplicate[1]][0]}: duplicate {name} (x={cells[duplicate[1], 1]}, y={cells[duplicate[1], 0]}),"
                f" also on line {records[duplicate[0]][0]}"
            )
    if grid is not None:
        try:
            validate_agents(grid, starts, goals)
        except InstanceError as error:
            raise MapFormatError(f"{path}: {error}") from None
    return starts, goals


def _named_map(scen_path: Path, line_no: int, name: str) -> GridMap:
    """The map a scenario's map field names, beside the scenario. That file was not asked for by whoever
    called, so an error names the paths and quotes nothing of it (a map field of ``../../etc/passwd``
    must not print the first line of that file); the errors of ``read_text_file`` never quote a file."""
    map_path = scen_path.parent / name
    text = read_text_file(map_path, "map file")
    try:
        return GridMap.parse_movingai(text, source=str(map_path), name=map_path.stem)
    except MapFormatError:
        raise MapFormatError(f"{scen_path}:{line_no}: the scenario's map {name!r} ({map_path}) is not a MovingAI map file") from None


def load_instance(scen_path: str | os.PathLike, num_agents: int, map_path: str | os.PathLike | None = None) -> Instance:
    """A MovingAI scenario with its map: ``map_path``, or the map the scenario names, beside it."""
    scen_path = Path(scen_path).expanduser()
    if map_path is None:
        lines = read_text_file(scen_path, "scenario file").splitlines()
        try:
            line_no, first = next((k, line) for k, line in enumerate(lines[1:], start=2) if line.strip())
        except StopIteration:
            raise MapFormatError(f"{scen_path}: no scenario lines to find the map name in") from None
        parts = first.split("\t") if "\t" in first else first.split()
        if len(parts) < 2:
            raise MapFormatError(f"{scen_path}:{line_no}: no map name")
        grid, map_path = _named_map(scen_path, line_no, parts[1]), scen_path.parent / parts[1]
    else:
        grid = GridMap.from_movingai(map_path)
    starts, goals = _load_scenario(scen_path, num_agents, grid, str(Path(map_path).expanduser()))
    return Instance(grid, starts, goals, name=f"{Path(map_path).stem}/{scen_path.stem}/{num_agents}")


# -------------------------------------------------------------------- random instances
class _KeyedStream:
    """Uniform numbers from keyed hashing of ``(seed, INSTANCE, counter)``: a pure function of the seed."""

    def __init__(self, seed: int) -> None:
        self.seed = seed
        self.counter = 0

    def uniform(self, size: int) -> np.ndarray:
        values = keyed_uniform(self.seed, int(Stream.INSTANCE), self.counter + np.arange(size, dtype=np.int64))
        self.counter += size
        return values


def random_instance(
    seed: int,
    num_agents: int = PAPER_NUM_AGENTS,
    size: int | None = None,
    density: float | None = None,
    max_attempts: int = 100,
) -> Instance:
    """A random instance of the paper's distribution, a pure function of its arguments.

    ``size`` (world side) defaults to a draw from {10, 25, 40} with probabilities 0.5/0.25/0.25;
    ``density`` to a draw from the triangular distribution on [0, 0.5] with mode 0.33; each cell is an
    obstacle with probability ``density``. Starts are distinct free cells; each goal is a distinct
    free cell in the connected region of its agent's start, never the start itself. A draw that cannot
    hold the team is redrawn (up to ``max_attempts`` times, then an error).
    """
    if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool):
        raise ScrimpError(f"seed must be an integer, got {seed!r}")
    if not isinstance(num_agents, (int, np.integer)) or num_agents < 1:
        raise ScrimpError(f"num_agents must be a positive integer, got {num_agents!r}")
    if size is not None and (not isinstance(size, (int, np.integer)) or size < 2):
        raise ScrimpError(f"size must be an integer >= 2, got {size!r}")
    if size is not None:
        check_map_cells(int(size), int(size), f"size {size}", ScrimpError)  # before drawing size**2 numbers
    if density is not None and not (0.0 <= density < 1.0):
        raise ScrimpError(f"density must be in [0, 1), got {density!r}")
    stream = _KeyedStream(int(seed))
    for _ in range(max_attempts):
        side = size if size is not None else _draw_side(stream.uniform(1)[0])
        rho = density if density is not None else _draw_triangular(stream.uniform(1)[0], *PAPER_DENSITY_TRIANGLE)
        grid = GridMap((stream.uniform(side * side) < rho).reshape(side, side), name=f"random-{side}-{rho:.3f}")
        placed = _place_agents(grid, num_agents, stream)  # its regions, computed once, serve the Instance's check too
        if placed is not None:
            return Instance(grid, placed[0], placed[1], name=f"random/{side}/{rho:.3f}/{num_agents}/seed{seed}", seed=int(seed))
    raise InstanceError(
        f"could not place {num_agents} agents after {max_attempts} draws (size={size}, density={density}): too many agents for the free space"
    )


def random_instance_on(grid: GridMap, num_agents: int, seed: int) -> Instance:
    """Random starts and goals (the same rules as ``random_instance``) on a given map."""
    placed = _place_agents(grid, num_agents, _KeyedStream(int(seed)))
    if placed is None:
        raise InstanceError(f"cannot place {num_agents} agents with distinct starts and goals on {grid!r}")
    return Instance(grid, placed[0], placed[1], name=f"{grid.name or 'map'}/{num_agents}/seed{seed}", seed=int(seed))


def _draw_side(u: float) -> int:
    cumulative = np.cumsum(PAPER_WORLD_SIDE_PROBABILITIES)
    return PAPER_WORLD_SIDES[int(min(np.searchsorted(cumulative, u, side="right"), len(PAPER_WORLD_SIDES) - 1))]


def _draw_triangular(u: float, low: float, mode: float, high: float) -> float:
    """Inverse CDF of the triangular distribution."""
    cut = (mode - low) / (high - low)
    if u < cut:
        return low + np.sqrt(u * (high - low) * (mode - low))
    return high - np.sqrt((1 - u) * (high - low) * (high - mode))


def _place_agents(grid: GridMap, num_agents: int, stream: _KeyedStream) -> tuple[np.ndarray, np.ndarray] | None:
    """Distinct starts in regions of >= 2 cells, and per agent a distinct goal in its start's region."""
    obstacles, labels = grid.obstacles, grid.components()
    free = np.argwhere(labels >= 0)
    if len(free) == 0:
        return None
    region = labels[free[:, 0], free[:, 1]]
    region_size = np.bincount(region)
    candidates = free[region_size[region] >= 2]
    if len(candidates) < num_agents:
        return None
    order = np.argsort(stream.uniform(len(candidates)), kind="stable")
    starts = candidates[order[:num_agents]]
    # Each agent's goal is the cell at its draw's fraction of the cells of its start's region that are
    # neither its start nor an earlier agent's goal (in row-major order). Found by skipping over those
    # few excluded positions in the region's cell list, not by filtering the region per agent.
    order_in_region = np.argsort(region, kind="stable")  # free cells grouped by region, row-major within
    first_of = np.concatenate([[0], np.cumsum(region_size)])
    position = np.empty(len(free), dtype=np.int64)  # index of each free cell within its region
    position[order_in_region] = np.arange(len(free)) - first_of[region[order_in_region]]
    index_of = np.full(obstacles.shape, -1, dtype=np.int64)
    index_of[free[:, 0], free[:, 1]] = np.arange(len(free))
    taken: dict[int, list[int]] = {}  # region -> sorted positions of goals already given
    goals = np.empty_like(starts)
    draws = stream.uniform(num_agents)
    for agent, (row, col) in enumerate(starts):
        label = int(labels[row, col])
        excluded = taken.setdefault(label, [])
        own = int(position[index_of[row, col]])
        skip = excluded if own in excluded else sorted([*excluded, own])
        allowed = int(region_size[label]) - len(skip)
        if allowed <= 0:
            return None
        pick = min(int(draws[agent] * allowed), allowed - 1)
        for excluded_position in skip:  # ascending: the pick-th cell not excluded
            if excluded_position > pick:
                break
            pick += 1
        goals[agent] = free[order_in_region[first_of[label] + pick]]
        bisect.insort(excluded, pick)
    return starts.astype(np.int64), goals.astype(np.int64)


def _as_cells(cells: object, name: str) -> np.ndarray:
    array = np.asarray(cells)
    if array.ndim != 2 or array.shape[1] != 2:
        raise InstanceError(f"{name} must be an (N, 2) array of (row, col), got shape {array.shape}")
    return np.array(integer_array(array, f"{name} cells", InstanceError), dtype=np.int64, copy=True)


def _cell(cell: np.ndarray) -> str:
    return f"({int(cell[0])}, {int(cell[1])})"


__all__ = [
    "Instance",
    "load_instance",
    "load_scenario",
    "random_instance",
    "random_instance_on",
    "validate_agents",
]
