"""Pictures of a run for a person to look at: an animated GIF, or a PNG of the last frame with trails.

Obstacles are dark, free cells light; each vehicle is a disc in its own colour (to scale; 20 colours far
apart), its goal a square outline of that colour, its trail the path its centre drove from its start (a
dot), and a thin grey line joins a vehicle to the waypoint it is heading for. A strip under the map holds
a legend of those marks and a scale bar in metres; the title line above it says the time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from scrimp_runtime.world.grid import GridMap

from .config import FleetSimError, SimConfig
from .sim import Frame

# The vehicles' colours, vehicle k the k-th (mod 20): picked one after the other from the sRGB cube (steps of 15,
# CIELAB lightness 30..85) as the colour farthest in CIELAB (CIE76) from those before it and from the picture's own
# colours below, so that the first vehicles differ most: no two of them closer than a distance of 40, none closer
# than 39 to a colour of the map, legend or lines (the palette before had two pinks at 7).
_PALETTE = [
    (0, 0, 255), (0, 240, 0), (255, 0, 0), (255, 30, 180), (240, 195, 0), (0, 135, 255), (30, 120, 15),
    (150, 0, 45), (0, 240, 180), (240, 165, 240), (135, 90, 0), (120, 30, 180), (0, 180, 225), (255, 150, 135),
    (195, 210, 120), (240, 0, 255), (120, 45, 105), (255, 135, 30), (150, 210, 15), (60, 150, 120),
]
_FREE, _OBSTACLE, _GRID = (245, 245, 240), (60, 60, 66), (225, 225, 218)
_INK, _WAYPOINT_LINE, _PAPER = (20, 20, 20), (90, 90, 90), (255, 255, 255)
_TITLE_FONT = ImageFont.load_default(size=18)
_FONT = ImageFont.load_default(size=16)  # the legend's labels
_TOP = 30  # the title line above the map
_PAD, _GAP, _SPACING = 8, 6, 18  # legend: margin, mark to label, between entries
MAX_GIF_FRAMES = 400


def _scale(grid: GridMap) -> int:
    """Pixels per cell: 20, smaller for large maps so the picture stays under about 1000 pixels wide."""
    return int(max(4, min(20, 1000 // max(grid.width, 1))))


# ---------------------------------------------------------------------------- the marks (map and legend)
def _goal_box(draw: ImageDraw.ImageDraw, left: float, top: float, px: int, colour) -> None:
    """The goal mark of the cell whose top-left pixel is (left, top)."""
    inset = max(1, px // 6)
    draw.rectangle([left + inset, top + inset, left + px - 1 - inset, top + px - 1 - inset], outline=colour, width=2)


def _vehicle_disc(draw: ImageDraw.ImageDraw, cx: float, cy: float, radius: float, colour) -> None:
    draw.ellipse([cx - radius, cy - radius, cx + radius, cy + radius], fill=colour, outline=_INK)


def _start_dot(draw: ImageDraw.ImageDraw, x: float, y: float, colour) -> None:
    draw.ellipse([x - 2, y - 2, x + 2, y + 2], fill=colour)


def _trail_width(px: int) -> int:
    return max(1, px // 8)


# ---------------------------------------------------------------------------- legend and scale bar
@dataclass(frozen=True)
class ScaleBar:
    """The scale bar under the map: ``metres`` long, ``length`` pixels from x = ``left`` to ``left + length`` at row ``y``."""

    metres: float
    length: int
    left: int
    y: int


def _bar(grid: GridMap, config: SimConfig, px: int) -> tuple[float, int]:
    """The scale bar's metres (1, 2 or 5 times a power of ten, as long as fits a third of the map or 150
    pixels) and its length in pixels."""
    per_metre = px / config.cell_size
    longest = min(150, grid.width * px / 3)
    nice = [float(f"{m}e{e}") for e in range(-3, 7) for m in (1, 2, 5)]
    metres = ([m for m in nice if m * per_metre <= longest] or nice[:1])[-1]
    return metres, round(metres * per_metre)


def _legend_layout(grid: GridMap, config: SimConfig, px: int) -> tuple[list[tuple[str, int, int, int, str]], int, int]:
    """The legend's entries placed in the strip under the map: [(mark, x, y, mark width, label)], then the
    picture's width (the map's, or wider if a label needs it) and the strip's height."""
    radius = config.vehicle.radius * px / config.cell_size
    metres, length = _bar(grid, config, px)
    entries = [
        ("scale", length, f"{metres:g} m"),
        ("vehicle", 2 * math.ceil(radius), "vehicle, to scale (own colour)"),
        ("goal", px, "its goal"),
        ("trail", 3 * px, "trail from its start (dot)"),
        ("waypoint", 2 * px, "line to current waypoint"),
    ]
    sizes = [mark + _GAP + math.ceil(_FONT.getlength(label)) for _, mark, label in entries]
    width = max(grid.width * px, max(sizes) + 2 * _PAD)
    row = max(px, 2 * math.ceil(radius), _FONT.size + 4) + 6
    top = _TOP + grid.height * px
    x, y = _PAD, top + _PAD // 2 + row // 2
    placed = []
    for (kind, mark, label), size in zip(entries, sizes):
        if x > _PAD and x + size > width - _PAD:
            x, y = _PAD, y + row
        placed.append((kind, x, y, mark, label))
        x += size + _SPACING
    return placed, width, y + row - row // 2 + _PAD // 2 - top


def scale_bar(grid: GridMap, config: SimConfig) -> ScaleBar:
    """Where the scale bar of ``grid``'s pictures is drawn, and how many metres it stands for."""
    px = _scale(grid)
    metres, length = _bar(grid, config, px)
    (_, left, y, _, _), *_ = _legend_layout(grid, config, px)[0]
    return ScaleBar(metres, length, left, y)


def _draw_legend(draw: ImageDraw.ImageDraw, grid: GridMap, config: SimConfig, px: int) -> None:
    colour = _PALETTE[0]
    for kind, x, y, mark, label in _legend_layout(grid, config, px)[0]:
        if kind == "scale":
            draw.rectangle([x, y - 1, x + mark, y + 1], fill=_INK)
            for end in (x, x + mark):
                draw.line([(end, y - 4), (end, y + 4)], fill=_INK)
        elif kind == "vehicle":
            _vehicle_disc(draw, x + mark // 2, y, config.vehicle.radius * px / config.cell_size, colour)
        elif kind == "goal":
            _goal_box(draw, x, y - px // 2, px, colour)
        elif kind == "trail":
            draw.line([(x + 2, y), (x + mark, y)], fill=colour, width=_trail_width(px))
            _start_dot(draw, x + 2, y, colour)
        else:
            draw.line([(x, y), (x + mark, y)], fill=_WAYPOINT_LINE, width=1)
        draw.text((x + mark + _GAP, y), label, fill=_INK, font=_FONT, anchor="lm")


# ---------------------------------------------------------------------------- the pictures
def _title(title: str, seconds: float) -> str:
    return f"{title}   t = {seconds:6.1f} s"


def _background(grid: GridMap, config: SimConfig, px: int, title: str = "") -> Image.Image:
    _, width, strip = _legend_layout(grid, config, px)
    width = max(width, 12 + math.ceil(_TITLE_FONT.getlength(_title(title, 9999.9))))  # (wide enough for the title, too)
    image = Image.new("RGB", (width, _TOP + grid.height * px + strip), _PAPER)
    draw = ImageDraw.Draw(image)
    for row in range(grid.height):
        for col in range(grid.width):
            colour = _OBSTACLE if grid.obstacles[row, col] else _FREE
            draw.rectangle([col * px, _TOP + row * px, (col + 1) * px - 1, _TOP + (row + 1) * px - 1], fill=colour, outline=_GRID)
    _draw_legend(draw, grid, config, px)
    return image


def _draw(base: Image.Image, grid: GridMap, config: SimConfig, frames: list[Frame], upto: int, px: int, title: str) -> Image.Image:
    image = base.copy()
    draw = ImageDraw.Draw(image)
    metre = px / config.cell_size
    frame = frames[upto]
    history = np.stack([f.positions for f in frames[: upto + 1]])  # (T, N, 2) metres

    def point(xy) -> tuple[float, float]:
        return (float(xy[0]) * metre, _TOP + float(xy[1]) * metre)

    for k in range(frame.positions.shape[0]):
        colour = _PALETTE[k % len(_PALETTE)]
        row, col = frame.goals[k]
        _goal_box(draw, col * px, _TOP + row * px, px, colour)
        if len(history) > 1:
            draw.line([point(p) for p in history[:, k]], fill=colour, width=_trail_width(px))
        _start_dot(draw, *point(history[0, k]), colour)
    radius = config.vehicle.radius * metre
    for k, (x, y) in enumerate(frame.positions):
        colour = _PALETTE[k % len(_PALETTE)]
        tx, ty = (frame.targets[k][::-1] + 0.5) * config.cell_size
        draw.line([point((x, y)), point((tx, ty))], fill=_WAYPOINT_LINE, width=1)
        _vehicle_disc(draw, *point((x, y)), radius, colour)
    draw.text((6, _TOP // 2), _title(title, frame.time), fill=_INK, font=_TITLE_FONT, anchor="lm")
    return image


def render(path: str | Path, grid: GridMap, config: SimConfig, frames: list[Frame], title: str = "") -> Path:
    """Write ``path``: ``.gif`` animates the frames, ``.png`` shows the last one with the whole trails."""
    path = Path(path)
    if path.suffix.lower() not in (".gif", ".png"):
        raise FleetSimError(f"--render: the file must end in .gif or .png, got {path.name!r}")
    if not frames:
        raise FleetSimError("render: the run recorded no frames (give a frame interval)")
    px = _scale(grid)
    base = _background(grid, config, px, title)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".png":
        _draw(base, grid, config, frames, len(frames) - 1, px, title).save(path)
        return path
    picks = np.unique(np.linspace(0, len(frames) - 1, min(len(frames), MAX_GIF_FRAMES)).round().astype(int))
    # one palette for every frame, from the last (it holds every mark): what stays, stays the same pixels
    palette = _draw(base, grid, config, frames, len(frames) - 1, px, title).quantize(colors=64, dither=Image.Dither.NONE)
    images = [
        _draw(base, grid, config, frames, int(i), px, title).quantize(palette=palette, dither=Image.Dither.NONE) for i in picks
    ]
    images[0].save(path, save_all=True, append_images=images[1:], duration=60, loop=0, optimize=True)
    return path
