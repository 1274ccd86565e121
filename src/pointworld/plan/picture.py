"""The picture of one planning episode: start, target points, predicted outcome, executed outcome.

Top row, top-down (x right, y up) views of the thinned scene around the task: (1) the start with the task
points and the planned TCP path, (2) task points and their targets, (3) the outcome the dynamics predicted
for the plan, (4) the executed outcome (the same points followed in the simulator) with the executed TCP
path. Bottom row (when given): camera renders before and after execution.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from pointworld.atomic import atomic_write_bytes


def _box(arrays: dict[str, Any], margin: float = 0.08) -> tuple[float, float, float, float]:
    idx = arrays["task_indices"]
    parts = [arrays["start"][idx], arrays["targets"], arrays["predicted"][idx], arrays["executed"][idx],
             arrays["planned_tcp"]]  # fmt: skip
    if arrays.get("executed_tcp") is not None and len(arrays["executed_tcp"]):
        parts.append(arrays["executed_tcp"])
    xy = np.concatenate([np.asarray(p)[:, :2] for p in parts])
    lo, hi = xy.min(0) - margin, xy.max(0) + margin
    half = float((hi - lo).max()) / 2
    c = (lo + hi) / 2
    return c[0] - half, c[0] + half, c[1] - half, c[1] + half


def _scene(ax, points, colors, box, title) -> None:
    x0, x1, y0, y1 = box
    inside = (points[:, 0] >= x0) & (points[:, 0] <= x1) & (points[:, 1] >= y0) & (points[:, 1] <= y1)
    order = np.argsort(points[inside, 2])  # draw high points last (top-down)
    ax.scatter(points[inside, 0][order], points[inside, 1][order], c=np.clip(colors[inside][order], 0, 1), s=3,
               linewidths=0, alpha=0.5)  # fmt: skip
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_title(title, fontsize=9)
    ax.tick_params(labelsize=6)


def write_picture(path: str | Path, arrays: dict[str, Any], report: dict[str, Any],
                  renders: tuple[np.ndarray, np.ndarray] | None = None) -> Path:  # fmt: skip
    """Write the episode picture (PNG, atomically) and return its path."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    idx, targets = arrays["task_indices"], arrays["targets"]
    start, colors = arrays["start"], arrays["colors"]
    box = _box(arrays)
    rows = 2 if renders is not None else 1
    fig, axes = plt.subplots(rows, 4, figsize=(16, 4.3 * rows), squeeze=False)
    ax = axes[0]
    _scene(ax[0], start, colors, box, "start: task points (red), planned TCP path")
    ax[0].scatter(start[idx, 0], start[idx, 1], c="red", s=5)
    ax[0].plot(arrays["planned_tcp"][:, 0], arrays["planned_tcp"][:, 1], "k.-", ms=3, lw=1)
    _scene(ax[1], start, colors, box, "targets (green) of the task points (red)")
    ax[1].scatter(start[idx, 0], start[idx, 1], c="red", s=5)
    ax[1].scatter(targets[:, 0], targets[:, 1], c="green", s=5)
    _scene(ax[2], arrays["predicted"], colors, box,
           f"predicted ({report['dynamics']}): error {100 * report['predicted_error_m']:.1f} cm")  # fmt: skip
    ax[2].scatter(targets[:, 0], targets[:, 1], c="green", s=4, alpha=0.5)
    ax[2].scatter(arrays["predicted"][idx, 0], arrays["predicted"][idx, 1], c="blue", s=5)
    ok = "success" if report["success"] else "failure"
    _scene(ax[3], arrays["executed"], colors, box,
           f"executed: error {100 * report['final_error_m']:.1f} cm, {ok}")  # fmt: skip
    ax[3].scatter(targets[:, 0], targets[:, 1], c="green", s=4, alpha=0.5)
    ax[3].scatter(arrays["executed"][idx, 0], arrays["executed"][idx, 1], c="orange", s=5)
    tcp = arrays.get("executed_tcp")
    if tcp is not None and len(tcp):
        ax[3].plot(tcp[:, 0], tcp[:, 1], "k.-", ms=3, lw=1)
    if renders is not None:
        for a, img, title in zip(axes[1][:2], renders, ("camera before", "camera after execution")):
            a.imshow(img)
            a.set_title(title, fontsize=9)
            a.axis("off")
        for a in axes[1][2:]:
            a.axis("off")
        summary = [f"{report['task']} ({report['mode']}, {report['dynamics']})",
                   f"start error {100 * report['start_error_m']:.1f} cm",
                   f"planning {report['planning_s']:.1f} s, {report['dynamics_calls']} dynamics calls"]  # fmt: skip
        summary += [f"{k}: {v:.2e}" for k, v in report["plans"][0]["costs"].items()]
        axes[1][2].text(0.0, 1.0, "\n".join(summary), va="top", fontsize=9, family="monospace")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    atomic_write_bytes(Path(path), buf.getvalue())
    return Path(path)
