"""GridMap: text grids, MovingAI .map files, built-in maps, connected components, and bad inputs."""

from __future__ import annotations

import os
from collections import deque
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from scrimp_runtime.errors import MapFormatError, ScrimpError
from scrimp_runtime.world.grid import GridMap, builtin_map_names, connected_components, load_map


def bfs_components(obstacles: np.ndarray) -> np.ndarray:
    """Reference labelling: plain BFS flood fill, labels numbered in row-major order of first cell."""
    height, width = obstacles.shape
    labels = np.full((height, width), -1, dtype=np.int64)
    next_label = 0
    for row in range(height):
        for col in range(width):
            if obstacles[row, col] or labels[row, col] >= 0:
                continue
            labels[row, col] = next_label
            queue = deque([(row, col)])
            while queue:
                r, c = queue.popleft()
                for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1)):
                    nr, nc = r + dr, c + dc
                    if 0 <= nr < height and 0 <= nc < width and not obstacles[nr, nc] and labels[nr, nc] < 0:
                        labels[nr, nc] = next_label
                        queue.append((nr, nc))
            next_label += 1
    return labels


def write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


# -------------------------------------------------------------------- text grids
def test_from_text_parses_cells_as_row_col_with_true_blocked():
    grid = GridMap.from_text("\n..@.\n#..T\n....\n\n", name="t")
    assert grid.shape == (3, 4)
    assert grid.height == 3 and grid.width == 4
    expected = np.array(
        [
            [False, False, True, False],
            [True, False, False, True],
            [False, False, False, False],
        ]
    )
    assert grid.obstacles.dtype == bool
    assert np.array_equal(grid.obstacles, expected)
    assert grid.num_free == 9
    assert grid.name == "t"
    # (row, col): row 1, col 3 is the 'T'; row 0, col 2 the '@'
    assert grid.obstacles[1, 3] and grid.obstacles[0, 2] and not grid.obstacles[2, 1]


def test_to_text_writes_dots_and_ats_and_round_trips():
    text = "..@.\n#..T\n....\n"
    grid = GridMap.from_text(text)
    assert grid.to_text() == "..@.\n@..@\n....\n"
    again = GridMap.from_text(grid.to_text())
    assert again == grid
    assert np.array_equal(again.obstacles, grid.obstacles)


def test_from_text_ignores_trailing_whitespace():
    grid = GridMap.from_text("..@  \n...\t\n")
    assert np.array_equal(grid.obstacles, [[False, False, True], [False, False, False]])


def test_obstacles_are_read_only_copies():
    source = np.array([[False, True], [False, False]])
    grid = GridMap(source)
    source[0, 0] = True
    assert not grid.obstacles[0, 0]
    assert not grid.obstacles.flags.writeable
    with pytest.raises(ValueError):
        grid.obstacles[0, 0] = True


def test_from_text_unknown_character_names_line_and_column():
    with pytest.raises(MapFormatError) as info:
        GridMap.from_text("...\n.x.\n", name="typed")
    assert "typed:2:2" in str(info.value)
    assert "'x'" in str(info.value)


def test_from_text_line_numbers_count_leading_blank_lines():
    # the bad character is on line 3 of the text as typed (two blank lines come first)
    with pytest.raises(MapFormatError) as info:
        GridMap.from_text("\n\n.x.\n", name="typed")
    assert "typed:3:2" in str(info.value)


def test_from_text_ragged_rows_and_empty_text_raise():
    with pytest.raises(MapFormatError) as info:
        GridMap.from_text("...\n..\n", name="typed")
    assert "typed:2: row has 2 cells, expected 3" in str(info.value)
    with pytest.raises(MapFormatError, match="no rows"):
        GridMap.from_text("\n  \n")


def test_gridmap_rejects_non_2d_or_empty_arrays():
    with pytest.raises(ScrimpError, match="non-empty 2-D"):
        GridMap(np.zeros(4, dtype=bool))
    with pytest.raises(ScrimpError, match="non-empty 2-D"):
        GridMap(np.zeros((0, 3), dtype=bool))


def test_is_free_and_in_bounds_are_vectorized_and_safe_off_map():
    grid = GridMap.from_text(".@\n..\n")
    cells = np.array([[0, 0], [0, 1], [1, 1], [-1, 0], [0, 2], [2, 0]])
    assert grid.in_bounds(cells).tolist() == [True, True, True, False, False, False]
    assert grid.is_free(cells).tolist() == [True, False, True, False, False, False]
    assert grid.free_cells().tolist() == [[0, 0], [1, 0], [1, 1]]


# -------------------------------------------------------------------- MovingAI
def test_movingai_write_then_read_round_trip(tmp_path):
    rng = np.random.default_rng(7)
    obstacles = rng.random((7, 11)) < 0.3
    grid = GridMap(obstacles, name="orig")
    path = tmp_path / "sub" / "round.map"
    text = grid.to_movingai(path)
    assert path.read_text() == text
    assert text.startswith("type octile\nheight 7\nwidth 11\nmap\n")
    assert len(text.splitlines()) == 4 + 7
    loaded = GridMap.from_movingai(path)
    assert loaded == grid
    assert np.array_equal(loaded.obstacles, obstacles)
    assert loaded.name == "round"
    # no temporary file is left beside the map
    assert sorted(p.name for p in path.parent.iterdir()) == ["round.map"]


def test_movingai_letters_free_and_blocked(tmp_path):
    path = write(tmp_path, "letters.map", "type octile\nheight 2\nwidth 4\nmap\n.GS@\nOTW.\n")
    grid = GridMap.from_movingai(path)
    assert np.array_equal(
        grid.obstacles,
        [[False, False, False, True], [True, True, True, False]],
    )


def test_movingai_accepts_crlf_and_trailing_blank_lines(tmp_path):
    path = tmp_path / "crlf.map"
    path.write_bytes(b"type octile\r\nheight 2\r\nwidth 3\r\nmap\r\n..@\r\n@..\r\n\r\n\r\n")
    grid = GridMap.from_movingai(path)
    assert np.array_equal(grid.obstacles, [[False, False, True], [True, False, False]])


def test_movingai_header_fields_in_any_order(tmp_path):
    path = write(tmp_path, "order.map", "width 2\ntype octile\nheight 1\nmap\n.@\n")
    assert np.array_equal(GridMap.from_movingai(path).obstacles, [[False, True]])


# -------------------------------------------------------------------- built-in maps
def test_builtin_map_names_include_warehouse():
    names = builtin_map_names()
    assert "warehouse" in names
    assert names == sorted(names)
    for name in names:
        grid = GridMap.builtin(name)
        assert grid.name == name
        assert grid.num_free > 0


def test_warehouse_has_shelf_rows_aisles_and_one_free_region():
    grid = GridMap.builtin("warehouse")
    obstacles = grid.obstacles
    fully_free_rows = [r for r in range(grid.height) if not obstacles[r].any()]
    shelf_rows = [r for r in range(grid.height) if obstacles[r].any()]
    # horizontal aisles: the top and bottom rows and rows between the shelves are free
    assert 0 in fully_free_rows and grid.height - 1 in fully_free_rows
    assert len(fully_free_rows) >= 3
    assert len(shelf_rows) >= 2
    # every shelf row is crossed by free aisle columns, and is not just obstacle
    for r in shelf_rows:
        assert (~obstacles[r]).sum() >= 2
    # shelves sit between aisles: each shelf row has a free row above or below within 2 rows
    for r in shelf_rows:
        assert any(0 <= q < grid.height and q in fully_free_rows for q in (r - 2, r - 1, r + 1, r + 2))
    assert grid.num_free >= 16 * 2
    labels = grid.components()
    assert labels.shape == grid.shape
    assert np.array_equal(labels == -1, obstacles)
    assert set(np.unique(labels[~obstacles]).tolist()) == {0}


def test_load_map_by_name_path_and_gridmap(tmp_path):
    by_name = load_map("warehouse")
    assert by_name == GridMap.builtin("warehouse")
    assert by_name.name == "warehouse"
    path = tmp_path / "copy.map"
    by_name.to_movingai(path)
    assert load_map(path) == by_name
    assert load_map(str(path)) == by_name
    assert load_map(str(path)).name == "copy"
    assert load_map(by_name) is by_name


def test_unknown_builtin_name_lists_known_names():
    with pytest.raises(ScrimpError) as info:
        load_map("no-such-map")
    message = str(info.value)
    assert "'no-such-map'" in message
    for name in builtin_map_names():
        assert name in message
    with pytest.raises(ScrimpError, match="warehouse"):
        GridMap.builtin("nope")


# -------------------------------------------------------------------- connected components
def test_connected_components_hand_made():
    grid = GridMap.from_text(
        """
        .@.
        .@.
        @@.
        ..@
        """.replace(" ", "")
    )
    expected = np.array(
        [
            [0, -1, 1],
            [0, -1, 1],
            [-1, -1, 1],
            [2, 2, -1],
        ]
    )
    assert np.array_equal(grid.components(), expected)
    assert np.array_equal(connected_components(grid.obstacles), expected)


def test_connected_components_long_snake_corridor_is_one_region():
    # a serpentine corridor: converging needs many propagation steps without pointer jumping
    height, width = 21, 21
    obstacles = np.zeros((height, width), dtype=bool)
    for r in range(1, height, 2):
        obstacles[r, :] = True
        gap = width - 1 if (r // 2) % 2 == 0 else 0
        obstacles[r, gap] = False
    labels = connected_components(obstacles)
    assert set(np.unique(labels[~obstacles]).tolist()) == {0}
    assert np.array_equal(labels, bfs_components(obstacles))


def test_connected_components_edge_cases():
    assert np.array_equal(connected_components(np.ones((3, 4), dtype=bool)), np.full((3, 4), -1))
    assert np.array_equal(connected_components(np.zeros((3, 4), dtype=bool)), np.zeros((3, 4)))
    row = np.array([[False, True, False, False, True, False]])
    assert connected_components(row).tolist() == [[0, -1, 1, 1, -1, 2]]
    assert connected_components(row.T).ravel().tolist() == [0, -1, 1, 1, -1, 2]


@pytest.mark.parametrize(
    ("shape", "density", "seed"),
    [((8, 8), 0.3, 0), ((15, 23), 0.4, 1), ((30, 30), 0.45, 2), ((1, 40), 0.2, 3), ((40, 1), 0.2, 4), ((25, 17), 0.6, 5)],
)
def test_connected_components_matches_bfs_flood_fill(shape, density, seed):
    rng = np.random.default_rng(seed)
    obstacles = rng.random(shape) < density
    labels = connected_components(obstacles)
    assert labels.dtype.kind == "i"
    assert np.array_equal(labels, bfs_components(obstacles))


# -------------------------------------------------------------------- bad MovingAI files
HEADER = "type octile\nheight 3\nwidth 4\nmap\n"


@pytest.mark.parametrize(
    ("text", "where", "what"),
    [
        ("type octile\nheigth 3\nwidth 4\nmap\n....\n....\n....\n", "bad.map:2", "expected a header line"),
        ("type octile\nheight 3 4\nwidth 4\nmap\n....\n....\n....\n", "bad.map:2", "expected a header line"),
        ("type octile\nheight 3\nheight 3\nwidth 4\nmap\n....\n....\n....\n", "bad.map:3", "given twice"),
        ("height 3\nwidth 4\nmap\n....\n....\n....\n", "bad.map:3", "lacks the 'type' line"),
        ("type octile\nwidth 4\nmap\n....\n....\n....\n", "bad.map:3", "lacks the 'height' line"),
        ("type octile\nheight 3\nwidth four\nmap\n....\n....\n....\n", "bad.map:3", "'width' must be a positive integer, got 'four'"),
        ("type octile\nheight 0\nwidth 4\nmap\n", "bad.map:2", "'height' must be a positive integer, got 0"),
        (HEADER + "....\n....\n", "bad.map:7", "header says height 3 but 2 map rows follow"),
        (HEADER + "....\n....\n....\n....\n", "bad.map:8", "header says height 3 but 4 map rows follow"),
        (HEADER + "....\n...\n....\n", "bad.map:6", "row has 3 cells, expected 4"),
        (HEADER + "....\n.....\n....\n", "bad.map:6", "row has 5 cells, expected 4"),
        (HEADER + "....\n..#.\n....\n", "bad.map:6:3", "unknown map character '#'"),
    ],
)
def test_bad_movingai_file_names_file_and_line(tmp_path, text, where, what):
    path = write(tmp_path, "bad.map", text)
    with pytest.raises(MapFormatError) as info:
        GridMap.from_movingai(path)
    message = str(info.value)
    assert f"{where}:" in message, message
    assert what in message, message
    assert isinstance(info.value, ScrimpError)


def test_missing_map_line_names_file(tmp_path):
    path = write(tmp_path, "bad.map", "type octile\nheight 3\nwidth 4\n")
    with pytest.raises(MapFormatError) as info:
        GridMap.from_movingai(path)
    assert str(path) in str(info.value)
    assert "no 'map' line" in str(info.value)
    empty = write(tmp_path, "empty.map", "")
    with pytest.raises(MapFormatError, match="no 'map' line"):
        GridMap.from_movingai(empty)


def test_unreadable_map_path_names_file(tmp_path):
    missing = tmp_path / "missing.map"
    with pytest.raises(MapFormatError) as info:
        GridMap.from_movingai(missing)
    assert f"{missing}: cannot read map file" in str(info.value)
    with pytest.raises(MapFormatError, match="cannot read map file"):
        load_map(missing)
    folder = tmp_path / "folder.map"
    folder.mkdir()
    with pytest.raises(MapFormatError) as info:
        GridMap.from_movingai(folder)
    assert f"{folder}: cannot read map file" in str(info.value)


def test_map_format_error_is_a_scrimp_error_and_value_error():
    assert issubclass(MapFormatError, ScrimpError)
    assert issubclass(ScrimpError, ValueError)


@settings(max_examples=80, deadline=None)
@given(st.integers(1, 14), st.integers(1, 14), st.floats(0.0, 0.7), st.integers(0, 2**32 - 1))
def test_connected_components_match_a_flood_fill(height, width, density, seed):
    obstacles = np.random.default_rng(seed).random((height, width)) < density
    assert np.array_equal(connected_components(obstacles), bfs_components(obstacles))


def test_components_of_a_long_serpentine_are_one_region_and_cached():
    size = 257
    obstacles = np.zeros((size, size), dtype=bool)
    for row in range(1, size, 2):  # one-cell corridors joined at alternating ends: one path of ~33k cells
        obstacles[row, :] = True
        obstacles[row, size - 1 if (row // 2) % 2 == 0 else 0] = False
    grid = GridMap(obstacles)
    labels = grid.components()
    assert set(np.unique(labels).tolist()) == {-1, 0}
    assert grid.components() is labels and not labels.flags.writeable


# -------------------------------------------------------------------- files that are not maps
def _load_in_a_thread(path: Path, seconds: float = 10.0):
    """``GridMap.from_movingai(path)``'s exception (or result), failing the test if it blocks."""
    import threading

    outcome: dict = {}

    def load() -> None:
        try:
            outcome["result"] = GridMap.from_movingai(path)
        except Exception as error:  # handed to the test
            outcome["error"] = error

    thread = threading.Thread(target=load, daemon=True)
    thread.start()
    thread.join(seconds)
    if thread.is_alive():
        os.close(os.open(path, os.O_WRONLY | os.O_NONBLOCK))  # a writer that closes at once lets the blocked reader go
        thread.join(seconds)
        pytest.fail(f"loading {path} blocked")
    return outcome.get("error", outcome.get("result"))


def test_a_symlink_to_a_device_is_refused_naming_the_path(tmp_path):
    link = tmp_path / "null.map"  # (not /dev/zero: a reader without the check would fill the memory)
    link.symlink_to(os.devnull)
    with pytest.raises(MapFormatError) as info:
        GridMap.from_movingai(link)
    assert f"{link}: cannot read map file: {os.devnull} is a character device, not a regular file" in str(info.value)


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="no FIFOs here")
def test_a_fifo_is_refused_without_blocking(tmp_path):
    fifo = tmp_path / "pipe.map"
    os.mkfifo(fifo)
    error = _load_in_a_thread(fifo)
    assert isinstance(error, MapFormatError), error
    assert f"{fifo}: cannot read map file: {fifo} is a FIFO, not a regular file" in str(error)
    link = tmp_path / "link.map"  # a symlink to it: the check is of what the link leads to
    link.symlink_to(fifo)
    error = _load_in_a_thread(link)
    assert isinstance(error, MapFormatError), error
    assert f"{link}: cannot read map file: {fifo} is a FIFO, not a regular file" in str(error)


def test_a_file_over_the_size_bound_is_refused_without_reading_it(tmp_path, monkeypatch):
    import scrimp_runtime.world.grid as grid_module

    monkeypatch.setattr(grid_module, "MAX_TEXT_FILE_BYTES", 64)
    path = write(tmp_path, "big.map", HEADER + "....\n" * 20)
    with pytest.raises(MapFormatError, match=r"big.map: cannot read map file: 133 bytes, over the 64-byte bound of the text files it reads \(maps, scenarios, manifests, records\)"):
        GridMap.from_movingai(path)
    assert grid_module.MAX_TEXT_FILE_BYTES == 64 and GridMap.from_movingai(write(tmp_path, "small.map", HEADER + "....\n" * 3)).shape == (3, 4)


def test_the_size_bound_holds_for_files_whose_size_is_not_known_before_reading(tmp_path, monkeypatch):
    """A regular file that says it is empty (as those of /proc do) is still read no further than the bound."""
    import scrimp_runtime.world.grid as grid_module

    monkeypatch.setattr(grid_module, "MAX_TEXT_FILE_BYTES", 64)
    path = write(tmp_path, "big.map", HEADER + "....\n" * 20)
    real_stat = os.stat
    monkeypatch.setattr(grid_module.os, "stat", lambda p, *a, **k: os.stat_result((*real_stat(p, *a, **k)[:6], 0, 0, 0, 0)))
    with pytest.raises(MapFormatError, match="over the 64-byte bound"):
        GridMap.from_movingai(path)


def test_a_map_over_the_cell_bound_is_refused_before_its_rows_are_read(tmp_path):
    from scrimp_runtime.world.grid import MAX_MAP_CELLS

    path = write(tmp_path, "huge.map", "type octile\nheight 6000\nwidth 6000\nmap\n" + "." * 6000 + "\n")
    with pytest.raises(MapFormatError) as info:
        GridMap.from_movingai(path)
    assert f"huge.map:2: a map of height 6000 and width 6000 (36000000 cells) is over the bound of {MAX_MAP_CELLS} cells" in str(info.value)
    with pytest.raises(ScrimpError, match="a map of height 6000 and width 6000"):
        GridMap.from_text(("." * 6000 + "\n") * 6000)
    with pytest.raises(ScrimpError, match=r"a map of height 1 and width 16777217 \(16777217 cells\) is over the bound"):
        GridMap(np.zeros((1, MAX_MAP_CELLS + 1), dtype=bool))
    assert MAX_MAP_CELLS >= 1024 * 1024 * 4  # the large-map benchmark's 1024x1024 maps, with room


def test_a_map_file_with_a_utf8_bom_is_read(tmp_path):
    text = HEADER + "....\n.@..\n....\n"
    path = tmp_path / "bom.map"
    path.write_bytes(b"\xef\xbb\xbf" + text.encode())
    assert GridMap.from_movingai(path) == GridMap.parse_movingai(text)
    assert load_map(path) == GridMap.parse_movingai(text)
