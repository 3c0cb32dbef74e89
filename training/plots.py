"""``scrimp-train plot``: a run's training curves as a PNG."""

from __future__ import annotations

import json
from pathlib import Path

from scrimp_runtime.errors import ScrimpError


# Each panel's curves differ in line style, marker and width, the first widest: where two curves are equal (the
# evaluation at 0% and 15% obstacles both at 100%), the one drawn over the other leaves it visible round its edges.
CURVE_STYLES = (("-", "o", 2.8, 7.0), ("--", "s", 2.0, 5.0), (":", "^", 1.4, 3.5), ("-.", "D", 1.0, 2.5))
PANELS = (
    ("imitation loss (behaviour cloning)", ("imitation", "dagger")),
    ("PPO losses", ("policy", "value_ex", "valid", "blocking")),
    ("evaluation success, 8 agents / 10x10 (%)", ("eval_sr_0", "eval_sr_15", "eval_sr_30")),
    ("evaluation: fraction of agents on goal at the end", ("eval_isr_0", "eval_isr_15", "eval_isr_30")),
    ("rollout: mean extrinsic reward and policy entropy", ("reward_ex", "entropy")),
    ("rollout: episodes solved per PPO iteration", ("episodes_solved",)),
    ("speed (world steps / s)", ("world_steps_per_second",)),
)


def plot(run_dir: str | Path, out: str | Path | None = None) -> Path:
    """Draw the training curves of a run (losses, success, speed) to a PNG; returns its path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run_dir = Path(run_dir)
    log = run_dir / "log.jsonl"
    if not log.exists():
        raise ScrimpError(f"{run_dir}: no log.jsonl (is it a scrimp-train run folder?)")
    records = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
    figure = curves_figure(records)
    out = Path(out) if out else run_dir / "curves.png"
    figure.savefig(out, dpi=110)
    plt.close(figure)
    return out


def curves_figure(records: list[dict]):
    """The figure of ``plot``: one panel per ``PANELS`` entry, each logged key a curve over the world steps."""
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(len(PANELS), 1, figsize=(9, 3 * len(PANELS)), sharex=True)
    for axis, (title, keys) in zip(axes, PANELS):
        for k, key in enumerate(keys):
            line, marker, width, size = CURVE_STYLES[k % len(CURVE_STYLES)]
            points = [(r["world_steps"], r[key]) for r in records if r.get(key) is not None]
            if points:
                xs, ys = zip(*points)
                axis.plot(xs, ys, linestyle=line, marker=marker, linewidth=width, markersize=size,
                          markevery=max(1, len(points) // 25), label=key)
        axis.set_title(title)
        axis.grid(alpha=0.3)
        if not axis.lines:
            axis.text(0.5, 0.5, "not logged in this run", ha="center", va="center", transform=axis.transAxes, color="gray")
        if axis.get_legend_handles_labels()[0]:
            axis.legend(loc="best", fontsize=8)
    axes[-1].set_xlabel("world steps")
    figure.tight_layout()
    return figure
