"""Pictures of a run for a person to look at: an animated GIF, or a PNG of the last frame with trails.

Obstacles are dark, free cells light; each vehicle is a disc in its own colour (to scale), its goal a
square outline of that colour, its trail the path its centre drove, and a thin line joins a vehicle
to the waypoint it is heading for.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from scrimp_runtime.world.grid import GridMap

from .config import FleetSimError, SimConfig
from .sim import Frame

_PALETTE = [
    (31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75),
    (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207), (57, 59, 121), (173, 73, 74),
    (99, 121, 57), (206, 109, 189), (0, 128, 128), (189, 158, 57),
]
_FREE, _OBSTACLE, _GRID = (245, 245, 240), (60, 60, 66), (225, 225, 218)
MAX_GIF_FRAMES = 400


def _scale(grid: GridMap) -> int:
    """Pixels per cell: 20, smaller for large maps so the picture stays under about 1000 pixels wide."""
    return int(max(4, min(20, 1000 // max(grid.width, 1))))


def _background(grid: GridMap, px: int) -> Image.Image:
    image = Image.new("RGB", (grid.width * px, grid.height * px + 18), (255, 255, 255))
    draw = ImageDraw.Draw(image)
    for row in range(grid.height):
        for col in range(grid.width):
            colour = _OBSTACLE if grid.obstacles[row, col] else _FREE
            draw.rectangle([col * px, 18 + row * px, (col + 1) * px - 1, 18 + (row + 1) * px - 1], fill=colour, outline=_GRID)
    return image


def _draw(base: Image.Image, grid: GridMap, config: SimConfig, frames: list[Frame], upto: int, px: int, title: str) -> Image.Image:
    image = base.copy()
    draw = ImageDraw.Draw(image)
    metre = px / config.cell_size
    frame = frames[upto]
    history = np.stack([f.positions for f in frames[: upto + 1]])  # (T, N, 2) metres

    def point(xy) -> tuple[float, float]:
        return (float(xy[0]) * metre, 18 + float(xy[1]) * metre)

    for k in range(frame.positions.shape[0]):
        colour = _PALETTE[k % len(_PALETTE)]
        row, col = frame.goals[k]
        inset = max(1, px // 6)
        draw.rectangle([col * px + inset, 18 + row * px + inset, (col + 1) * px - 1 - inset, 18 + (row + 1) * px - 1 - inset], outline=colour, width=2)
        if len(history) > 1:
            draw.line([point(p) for p in history[:, k]], fill=colour, width=max(1, px // 8))
        sx, sy = point(history[0, k])  # the start: a small dot
        draw.ellipse([sx - 2, sy - 2, sx + 2, sy + 2], fill=colour)
    radius = config.vehicle.radius * metre
    for k, (x, y) in enumerate(frame.positions):
        colour = _PALETTE[k % len(_PALETTE)]
        tx, ty = (frame.targets[k][::-1] + 0.5) * config.cell_size
        draw.line([point((x, y)), point((tx, ty))], fill=(90, 90, 90), width=1)
        cx, cy = point((x, y))
        draw.ellipse([cx - radius, cy - radius, cx + radius, cy + radius], fill=colour, outline=(20, 20, 20))
    draw.text((4, 3), f"{title}   t = {frame.time:6.1f} s", fill=(0, 0, 0))
    return image


def render(path: str | Path, grid: GridMap, config: SimConfig, frames: list[Frame], title: str = "") -> Path:
    """Write ``path``: ``.gif`` animates the frames, ``.png`` shows the last one with the whole trails."""
    path = Path(path)
    if path.suffix.lower() not in (".gif", ".png"):
        raise FleetSimError(f"--render: the file must end in .gif or .png, got {path.name!r}")
    if not frames:
        raise FleetSimError("render: the run recorded no frames (give a frame interval)")
    px = _scale(grid)
    base = _background(grid, px)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".png":
        _draw(base, grid, config, frames, len(frames) - 1, px, title).save(path)
        return path
    picks = np.unique(np.linspace(0, len(frames) - 1, min(len(frames), MAX_GIF_FRAMES)).round().astype(int))
    images = [_draw(base, grid, config, frames, int(i), px, title).quantize(colors=64, dither=Image.Dither.NONE) for i in picks]
    images[0].save(path, save_all=True, append_images=images[1:], duration=60, loop=0, optimize=True)
    return path
