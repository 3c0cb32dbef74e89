"""Obstacle grids: the map every other part of SCRIMP works on.

A cell is ``(row, col)`` with the row growing downward; ``GridMap.obstacles`` is a 2-D numpy bool array,
``True`` = blocked. Maps load from and write to the MovingAI benchmark format (``.map``) and plain
text grids (``.`` free, ``@``/``#``/``T`` blocked); a few built-in maps are available by name.

Map and scenario files are read only from regular files of at most ``MAX_TEXT_FILE_BYTES``, and a map
has at most ``MAX_MAP_CELLS`` cells: a path to a device or a FIFO, or a file or header of absurd size,
is one clear error instead of a hang or the machine's memory.
"""

from __future__ import annotations

import math
import os
import stat
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from ..errors import MapFormatError, ScrimpError

# MovingAI terrain letters. Ground vehicles may use '.', 'G' and 'S' (swamp); the rest is blocked.
MOVINGAI_FREE = frozenset(".GS")
MOVINGAI_BLOCKED = frozenset("@OTW")
# Plain text grids: what a person types.
TEXT_FREE = frozenset(".")
TEXT_BLOCKED = frozenset("@#T")
# A 4096x4096 map: 16 times the largest this project measures (benchmarks/bench_large_map.py's 1024x1024)
# and the largest MovingAI benchmark maps; its file is 16 MiB of text, its obstacle grid 16 MiB and its
# regions 128 MiB. A header of 6000x6000 or more is refused before anything of that size is built.
MAX_MAP_CELLS = 4096 * 4096
# Map and scenario files: four times the text of the largest map (MovingAI's largest .scen files are a few MiB).
MAX_TEXT_FILE_BYTES = 64 * 2**20


@dataclass(frozen=True, eq=False)
class GridMap:
    """An obstacle grid. ``obstacles[row, col]`` is True where the cell is blocked.

    The array is copied, made read-only and shared by every user of the map, so a map can be hashed
    into caches and handed between threads without anyone changing it underneath.
    """

    obstacles: np.ndarray
    name: str = ""

    def __post_init__(self) -> None:
        grid = np.array(self.obstacles, dtype=bool, copy=True)
        if grid.ndim != 2 or grid.shape[0] < 1 or grid.shape[1] < 1:
            raise ScrimpError(f"GridMap.obstacles must be a non-empty 2-D array, got shape {grid.shape}")
        check_map_cells(grid.shape[0], grid.shape[1], "GridMap.obstacles", ScrimpError)  # before the padded copies and the regions
        grid.setflags(write=False)
        object.__setattr__(self, "obstacles", grid)
        padded = np.ones((grid.shape[0] + 2, grid.shape[1] + 2), dtype=bool)
        padded[1:-1, 1:-1] = grid
        padded.setflags(write=False)
        object.__setattr__(self, "_padded", padded)
        object.__setattr__(self, "_padded_by", {1: padded})
        object.__setattr__(self, "_components", None)

    # ---------------------------------------------------------------- basic queries
    @property
    def height(self) -> int:
        return int(self.obstacles.shape[0])

    @property
    def width(self) -> int:
        return int(self.obstacles.shape[1])

    @property
    def shape(self) -> tuple[int, int]:
        return (self.height, self.width)

    @property
    def num_free(self) -> int:
        return int((~self.obstacles).sum())

    def free_cells(self) -> np.ndarray:
        """All free cells as an ``(K, 2)`` int array of ``(row, col)``, in row-major order."""
        return np.argwhere(~self.obstacles).astype(np.int64)

    def in_bounds(self, cells: np.ndarray) -> np.ndarray:
        """Vectorized: which ``(..., 2)`` cells lie inside the map."""
        cells = np.asarray(cells)
        return (cells[..., 0] >= 0) & (cells[..., 0] < self.height) & (cells[..., 1] >= 0) & (cells[..., 1] < self.width)

    def is_free(self, cells: np.ndarray) -> np.ndarray:
        """Vectorized: which ``(..., 2)`` cells are inside the map and not an obstacle."""
        cells = np.asarray(cells, dtype=np.int64)
        inside = self.in_bounds(cells)
        rows = np.where(inside, cells[..., 0], 0)
        cols = np.where(inside, cells[..., 1], 0)
        return inside & ~self.obstacles[rows, cols]

    def blocked_near(self, cells: np.ndarray) -> np.ndarray:
        """Fast ``~is_free`` for cells at most one step outside the map (moves from map cells)."""
        return self._padded[cells[..., 0] + 1, cells[..., 1] + 1]

    def padded(self, pad: int) -> np.ndarray:
        """The obstacle grid with ``pad`` blocked cells on every side (computed once per ``pad``)."""
        grid = self._padded_by.get(pad)
        if grid is None:
            grid = np.ones((self.height + 2 * pad, self.width + 2 * pad), dtype=bool)
            grid[pad : pad + self.height, pad : pad + self.width] = self.obstacles
            grid.setflags(write=False)
            self._padded_by[pad] = grid
        return grid

    def components(self) -> np.ndarray:
        """Label the 4-connected free regions: ``(H, W)`` int array, -1 on obstacles, 0.. on free cells
        (computed once per map; read-only)."""
        if self._components is None:
            labels = connected_components(self.obstacles)
            labels.setflags(write=False)
            object.__setattr__(self, "_components", labels)
        return self._components

    def __eq__(self, other: object) -> bool:
        return isinstance(other, GridMap) and np.array_equal(self.obstacles, other.obstacles)

    def __hash__(self) -> int:
        return hash((self.shape, self.obstacles.tobytes()))

    def __repr__(self) -> str:
        name = f" {self.name!r}" if self.name else ""
        return f"GridMap{name}({self.height}x{self.width}, {self.num_free} free)"

    # ---------------------------------------------------------------- text grids
    @classmethod
    def from_text(cls, text: str, name: str = "") -> GridMap:
        """Parse a plain text grid: one line per row, ``.`` free, ``@``, ``#`` or ``T`` blocked.

        Blank lines at the start and end and trailing white space are ignored; rows must all have the
        same length. Errors name the line and column.
        """
        lines = [line.rstrip() for line in text.splitlines()]
        leading = 0  # blank lines dropped from the top, so errors still name the line as typed
        while lines and not lines[0]:
            lines.pop(0)
            leading += 1
        while lines and not lines[-1]:
            lines.pop()
        if not lines:
            raise MapFormatError(f"{name or 'text grid'}: no rows")
        check_map_cells(len(lines), len(lines[0]), name or "text grid")
        rows = [_parse_row(line, TEXT_FREE, TEXT_BLOCKED, name or "text grid", leading + i + 1, len(lines[0])) for i, line in enumerate(lines)]
        return cls(np.array(rows, dtype=bool), name=name)

    def to_text(self) -> str:
        """The map as a plain text grid (``.`` free, ``@`` blocked), one line per row."""
        return "\n".join("".join("@" if cell else "." for cell in row) for row in self.obstacles) + "\n"

    # ---------------------------------------------------------------- MovingAI
    @classmethod
    def from_movingai(cls, path: str | os.PathLike) -> GridMap:
        """Read a MovingAI ``.map`` file (``type``, ``height``, ``width``, ``map`` header, then the rows)."""
        path = Path(path).expanduser()
        text = read_text_file(path, "map file")
        return cls.parse_movingai(text, source=str(path), name=path.stem)

    @classmethod
    def parse_movingai(cls, text: str, source: str = "<movingai map>", name: str = "") -> GridMap:
        lines = text.splitlines()
        header: dict[str, str] = {}
        header_line: dict[str, int] = {}
        line_no = 0
        for line_no, raw in enumerate(lines, start=1):
            line = raw.strip()
            if not line:
                continue
            if line == "map":
                break
            parts = line.split()
            if len(parts) != 2 or parts[0] not in ("type", "height", "width"):
                raise MapFormatError(f"{source}:{line_no}: expected a header line 'type|height|width VALUE' or 'map', got {raw!r}")
            if parts[0] in header:
                raise MapFormatError(f"{source}:{line_no}: header field {parts[0]!r} given twice")
            header[parts[0]] = parts[1]
            header_line[parts[0]] = line_no
        else:
            raise MapFormatError(f"{source}: no 'map' line: not a MovingAI map file")
        for field in ("type", "height", "width"):
            if field not in header:
                raise MapFormatError(f"{source}:{line_no}: header lacks the {field!r} line")
        height = _parse_positive_int(header["height"], f"{source}:{header_line['height']}", "height")
        width = _parse_positive_int(header["width"], f"{source}:{header_line['width']}", "width")
        check_map_cells(height, width, f"{source}:{header_line['height']}")
        body = [raw.rstrip("\r\n") for raw in lines[line_no:]]
        while body and not body[-1].strip():
            body.pop()
        if len(body) != height:
            # the first surplus row, or the line where the first missing row should be
            bad_line = line_no + min(len(body), height) + 1
            raise MapFormatError(f"{source}:{bad_line}: header says height {height} but {len(body)} map rows follow")
        rows = [
            _parse_row(row.rstrip(), MOVINGAI_FREE, MOVINGAI_BLOCKED, source, line_no + i + 1, width)
            for i, row in enumerate(body)
        ]
        return cls(np.array(rows, dtype=bool), name=name)

    def to_movingai(self, path: str | os.PathLike | None = None) -> str:
        """The map in MovingAI ``.map`` format; written to ``path`` too when one is given."""
        text = f"type octile\nheight {self.height}\nwidth {self.width}\nmap\n" + self.to_text()
        if path is not None:
            _write_atomically(Path(path), text)
        return text

    # ---------------------------------------------------------------- built-in maps
    @classmethod
    def builtin(cls, name: str) -> GridMap:
        """A map shipped with the package, by name (see ``builtin_map_names()``)."""
        names = builtin_map_names()
        if name not in names:
            raise ScrimpError(f"unknown built-in map {name!r}; known: {', '.join(names)}")
        text = resources.files("scrimp_runtime").joinpath("maps", f"{name}.map").read_text()
        return cls.parse_movingai(text, source=f"built-in map {name!r}", name=name)


def builtin_map_names() -> list[str]:
    """Names of the maps shipped in ``scrimp_runtime/maps``."""
    folder = resources.files("scrimp_runtime").joinpath("maps")
    return sorted(entry.name[: -len(".map")] for entry in folder.iterdir() if entry.name.endswith(".map"))


def read_text_file(path: Path, what: str) -> str:
    """The text of a map, scenario, manifest or record file; a missing, unreadable, non-regular, oversized or non-text file
    is a ``MapFormatError`` naming the path. A UTF-8 byte order mark is dropped.

    Only regular files are read: ``os.stat`` (which follows symlinks) is checked before anything is
    opened, since opening a FIFO blocks until a writer comes and ``/dev/zero`` never ends. The file is
    then opened without blocking and checked again (it may have been swapped in between), and read up
    to one byte past ``MAX_TEXT_FILE_BYTES``: a file that says it is small (those of /proc say 0) is
    still never read further.
    """
    path = Path(path).expanduser()
    try:
        _check_regular(path, os.stat(path), what)
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_BINARY", 0))
        with os.fdopen(fd, "rb") as file:
            _check_regular(path, os.fstat(file.fileno()), what)
            data = file.read(MAX_TEXT_FILE_BYTES + 1)
    except OSError as error:
        raise MapFormatError(f"{path}: cannot read {what}: {error.strerror or error}") from error
    if len(data) > MAX_TEXT_FILE_BYTES:
        raise MapFormatError(f"{path}: cannot read {what}: over the {MAX_TEXT_FILE_BYTES}-byte bound of the text files it reads (maps, scenarios, manifests, records)")
    try:
        return data.decode("utf-8-sig")  # (the "-sig" drops a leading byte order mark, which some editors write)
    except UnicodeDecodeError as error:
        raise MapFormatError(f"{path}: not a text {what} (byte {error.start} is not UTF-8)") from None


def _check_regular(path: Path, info: os.stat_result, what: str) -> None:
    """Refuse what is not a regular file, or is one over ``MAX_TEXT_FILE_BYTES``, naming both the path
    given and what it leads to."""
    if not stat.S_ISREG(info.st_mode):
        kinds = ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"),
                 (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"))
        kind = next((name for test, name in kinds if test(info.st_mode)), "not a file")
        raise MapFormatError(f"{path}: cannot read {what}: {os.path.realpath(path)} is {kind}, not a regular file")
    if info.st_size > MAX_TEXT_FILE_BYTES:
        raise MapFormatError(f"{path}: cannot read {what}: {info.st_size} bytes, over the {MAX_TEXT_FILE_BYTES}-byte bound of the text files it reads (maps, scenarios, manifests, records)")


def check_map_cells(height: int, width: int, source: str, error: type[ScrimpError] = MapFormatError) -> None:
    """Refuse a map of more than ``MAX_MAP_CELLS`` cells, before anything of its size is built."""
    if height * width > MAX_MAP_CELLS:
        side = math.isqrt(MAX_MAP_CELLS)
        raise error(f"{source}: a map of height {height} and width {width} ({height * width} cells) is over the bound of {MAX_MAP_CELLS} cells ({side}x{side})")


def load_map(spec: str | os.PathLike | GridMap) -> GridMap:
    """A map from a built-in name, a ``.map`` file path (``~`` expanded), or a ``GridMap`` (returned as it is)."""
    if isinstance(spec, GridMap):
        return spec
    path = Path(spec).expanduser()
    if path.suffix == ".map" or path.exists():
        return GridMap.from_movingai(path)
    return GridMap.builtin(str(spec))


def connected_components(obstacles: np.ndarray) -> np.ndarray:
    """4-connected labelling of the free cells of a bool obstacle grid (-1 on obstacles).

    Regions are numbered 0.. in the row-major order of their first cell. Union-find, vectorized over
    all edges between free neighbours: every round hooks the larger root of each edge that still joins
    two trees under the smaller one, then shortcuts every cell to its root by pointer doubling. The
    number of rounds grows with the logarithm of the region sizes, not with corridor lengths (a
    1024x1024 serpentine: well under a second).
    """
    height, width = obstacles.shape
    free = ~np.asarray(obstacles, dtype=bool)
    flat_free = np.flatnonzero(free.ravel())
    out = np.full(height * width, -1, dtype=np.int64)
    if len(flat_free) == 0:
        return out.reshape(height, width)
    ids = np.full((height, width), -1, dtype=np.int64)
    ids[free] = np.arange(len(flat_free))  # compact ids in row-major order
    right = free[:, :-1] & free[:, 1:]
    down = free[:-1, :] & free[1:, :]
    u = np.concatenate([ids[:, :-1][right], ids[:-1, :][down]])
    v = np.concatenate([ids[:, 1:][right], ids[1:, :][down]])
    parent = np.arange(len(flat_free), dtype=np.int64)
    while len(u):
        root_u, root_v = parent[u], parent[v]
        joins = root_u != root_v
        if not joins.any():
            break
        u, v, root_u, root_v = u[joins], v[joins], root_u[joins], root_v[joins]
        np.minimum.at(parent, np.maximum(root_u, root_v), np.minimum(root_u, root_v))
        while True:
            grand = parent[parent]
            if np.array_equal(grand, parent):
                break
            parent = grand
    # every root is its region's smallest compact id, so this numbers regions by their first cell
    _, dense = np.unique(parent, return_inverse=True)
    out[flat_free] = dense
    return out.reshape(height, width)


def _parse_row(row: str, free: frozenset[str], blocked: frozenset[str], source: str, line_no: int, width: int) -> list[bool]:
    if len(row) != width:
        raise MapFormatError(f"{source}:{line_no}: row has {len(row)} cells, expected {width}")
    cells = []
    for col, char in enumerate(row, start=1):
        if char in free:
            cells.append(False)
        elif char in blocked:
            cells.append(True)
        else:
            allowed = "".join(sorted(free | blocked))
            raise MapFormatError(f"{source}:{line_no}:{col}: unknown map character {char!r} (allowed: {allowed!r})")
    return cells


def _parse_positive_int(value: str, source: str, field: str) -> int:
    try:
        number = int(value)
    except ValueError:
        raise MapFormatError(f"{source}: header field {field!r} must be a positive integer, got {value!r}") from None
    if number < 1:
        raise MapFormatError(f"{source}: header field {field!r} must be a positive integer, got {number}")
    return number


def _write_atomically(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file, so no half-written file is ever left."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
