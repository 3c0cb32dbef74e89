"""What a session shows while it runs: the progress bar (sized to the limit in force) and TensorBoard."""

from __future__ import annotations

from pathlib import Path

from .config import TrainConfig


def tensorboard_writer(run_dir: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except Exception:  # tensorboard is optional
        return None
    return SummaryWriter(str(run_dir / "tensorboard"))


class Progress:
    """The progress bar, counted in ``unit`` ("s" of the session, "iteration" or "step") up to ``total``."""

    def __init__(self, unit: str, total: int, done: int, enabled: bool) -> None:
        self.unit, self.total = unit, total
        self.bar = None
        try:
            from tqdm import tqdm
        except ImportError:  # pragma: no cover
            return
        if enabled:
            bar_format = None
            if unit == "s":  # the time of the session, not a rate: "0:31 of 2:00, 1:29 left"
                bar_format = f"max_minutes={total / 60:g}: " + "{percentage:3.0f}%|{bar}| {desc}{postfix}"
            self.bar = tqdm(total=total, initial=done, unit=unit, bar_format=bar_format, desc=self._time_left(0), dynamic_ncols=True)

    def _time_left(self, seconds: int) -> str | None:
        if self.unit != "s":
            return None
        return f"{_minutes(seconds)} of {_minutes(self.total)}, {_minutes(self.total - seconds)} left"

    def tick(self, elapsed: float) -> None:
        """The session's time, at every clock check: moves a bar in seconds."""
        if self.bar is not None and self.unit == "s" and int(elapsed) > self.bar.n:
            seconds = min(int(elapsed), self.total)
            self.bar.set_description_str(self._time_left(seconds), refresh=False)
            self.bar.update(seconds - self.bar.n)

    def advance(self, world_steps: int, elapsed: float) -> None:
        """An iteration is done."""
        if self.bar is not None and self.unit != "s":
            self.bar.update(world_steps if self.unit == "step" else 1)
        self.tick(elapsed)

    def set_postfix(self, values: dict) -> None:
        if self.bar is not None:
            self.bar.set_postfix(values)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _minutes(seconds: int) -> str:
    return f"{seconds // 60}:{seconds % 60:02d}"


def progress_bar(config: TrainConfig, world_steps: int, max_iterations: int | None, enabled: bool) -> Progress:
    """A bar sized to the limit in force: the session's seconds when ``max_minutes`` is set, else
    ``max_iterations`` when given, else the world steps to ``total_steps``. (A run may still end
    sooner on another limit; the final summary says which ended it.)"""
    if config.max_minutes:
        return Progress("s", max(1, round(60 * config.max_minutes)), 0, enabled)
    if max_iterations is not None:
        return Progress("iteration", max_iterations, 0, enabled)
    return Progress("step", config.total_steps, world_steps, enabled)
