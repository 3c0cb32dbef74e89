"""What each agent did, in its own words, and the judgement of a fleet's safety from it (no zenoh here).

The manager's view of a run is what it heard; a step it did not hear (the router was down, a message was
lost) it cannot judge. So every agent can keep a record of its own (``scrimp-agent --record FILE``):
one JSON object a line, written and flushed before the robot is told to move, so a record read after a
crash (even ``kill -9``) has every move the agent made:

- ``{"agent": 3, "start": 12, "time": 1735000000.25, "cell": [4, 10]}``: the agent begins stepping at
  step 12 on cell (4, 10) (a restarted agent appends another ``start``);
- ``{"agent": 3, "step": 12, "time": ..., "from": [4, 10], "to": [4, 11]}``: at step 12 it moved;
- ``{"agent": 3, "end": 40, "time": ..., "cell": [4, 11], "reason": "stopped"}``: it stopped.

``time`` is the wall clock (``time.time()``) of the moment the agent decided: a move's line is written
before the agent tells anyone it has left (its next ``State``), and a follower decides to enter only once
it has that ``State``. So on one clock the leader's move always comes first, and two agents held a cell at
once exactly when their time intervals on it overlap (``judge``). Across machines the judgement is as good
as their clocks agree.

A robot stays on the last cell of its record (it has stopped, or its agent died on it) until a later
``start`` of the same agent, which places it where that start says.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections import defaultdict
from pathlib import Path

from ..errors import MapFormatError, ScrimpError
from ..world.grid import read_text_file


class Recorder:
    """Appends an agent's lines to its record file, each flushed at once (the file is opened on creation)."""

    def __init__(self, path: str | os.PathLike, agent: int) -> None:
        self.path, self.agent = Path(path).expanduser(), agent
        try:
            self._file = open(self.path, "a", encoding="utf-8")
        except OSError as error:
            raise ScrimpError(f"cannot write the agent's record {self.path}: {error.strerror}") from None

    def _write(self, **fields) -> None:
        self._file.write(json.dumps({"agent": self.agent, **fields}) + "\n")
        self._file.flush()

    def start(self, step: int, cell) -> None:
        self._write(start=int(step), time=time.time(), cell=[int(cell[0]), int(cell[1])])

    def move(self, step: int, origin, target) -> None:
        self._write(step=int(step), time=time.time(), **{"from": [int(origin[0]), int(origin[1])], "to": [int(target[0]), int(target[1])]})

    def end(self, step: int, cell, reason: str) -> None:
        self._write(end=int(step), time=time.time(), cell=[int(cell[0]), int(cell[1])], reason=reason)

    def close(self) -> None:
        self._file.close()


def read_records(paths) -> list[dict]:
    """Every line of the record files ``paths``, checked (a ``ScrimpError`` names the file and line). Each is
    read whole, as maps are: a regular file of at most ``world.grid.MAX_TEXT_FILE_BYTES`` (64 MiB: some
    600,000 moves)."""
    lines = []
    for path in map(Path, paths):
        try:
            text = read_text_file(path, "agent record")  # a regular file of bounded size, never a FIFO
        except MapFormatError as error:
            raise ScrimpError(str(error)) from None
        for number, line in enumerate(text.splitlines(), 1):
            if not line.strip():
                continue
            try:
                entry = json.loads(line)
                _check(entry)
            except (ValueError, TypeError, KeyError) as error:
                if number == len(text.splitlines()) and not text.endswith("\n"):
                    continue  # the last line, cut short by a crash mid-write: the move it began was not made
                raise ScrimpError(f"{path}, line {number}: not a record line ({error})") from None
            lines.append(entry)
    return lines


def _check(entry) -> None:
    if not isinstance(entry, dict) or not isinstance(entry.get("agent"), int):
        raise ValueError("no agent id")
    if not isinstance(entry.get("time"), (int, float)) or not math.isfinite(entry["time"]):
        raise ValueError("no time")
    for name in ("cell", "from", "to"):
        if name in entry and not (isinstance(entry[name], list) and len(entry[name]) == 2 and all(isinstance(v, int) for v in entry[name])):
            raise ValueError(f"{name} is not [row, col]")
    if not any(name in entry for name in ("start", "step", "end")):
        raise ValueError("neither start, step nor end")


def occupancy(lines: list[dict]) -> dict[int, list[tuple[tuple[int, int], float, float]]]:
    """Per agent, the cells it held as ``(cell, since, until)`` time intervals (``until`` is +inf for the
    cell it stays on at the end)."""
    by_agent: dict[int, list[dict]] = defaultdict(list)
    for entry in lines:
        by_agent[entry["agent"]].append(entry)
    held: dict[int, list] = {}
    for agent, entries in by_agent.items():
        entries.sort(key=lambda e: e["time"])
        intervals, cell, since = [], None, None
        for entry in entries:
            if "start" in entry:
                new = tuple(entry["cell"])
                if cell is not None and new != cell:  # placed elsewhere between two runs
                    intervals.append((cell, since, entry["time"]))
                    cell, since = new, entry["time"]
                elif cell is None:
                    cell, since = new, entry["time"]
            elif "to" in entry:
                if cell is None:
                    cell, since = tuple(entry["from"]), -math.inf
                intervals.append((cell, since, entry["time"]))
                cell, since = tuple(entry["to"]), entry["time"]
        if cell is not None:
            intervals.append((cell, since, math.inf))
        held[agent] = intervals
    return held


def judge(lines: list[dict]) -> dict:
    """The fleet's safety from its agents' records: ``overlaps``, the times two agents held one cell at
    once (each with the cell, the agents and when), their count, and how many agents and moves were judged."""
    by_cell: dict[tuple[int, int], list] = defaultdict(list)
    for agent, intervals in occupancy(lines).items():
        for cell, since, until in intervals:
            by_cell[cell].append((since, until, agent))
    overlaps = []
    for cell, intervals in by_cell.items():
        intervals.sort()
        for i, (since, until, agent) in enumerate(intervals):
            for other_since, other_until, other in intervals[i + 1 :]:
                if other_since >= until:
                    break  # sorted by start: no later interval begins before this one ends
                if other != agent and other_since < until and since < other_until:
                    end = min(until, other_until)
                    overlaps.append({"cell": list(cell), "agents": sorted((agent, other)), "from": max(since, other_since),
                                     "until": None if end == math.inf else end})
    moves = sum(1 for entry in lines if "to" in entry)
    return {"overlaps": len(overlaps), "agents": len({e["agent"] for e in lines}), "moves": moves, "where": overlaps[:20]}


__all__ = ["Recorder", "judge", "occupancy", "read_records"]
