"""Pictures of a generated clip: the RGB views, the fused scene cloud and its ground-truth flows."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from pointworld.atomic import atomic_open  # noqa: E402
from pointworld.data.shards import read_shards  # noqa: E402
from pointworld.sim.clip import MOVING_THRESHOLD as MOVING  # noqa: E402
from pointworld.types import RawClip  # noqa: E402

MAX_PLOT_POINTS = 6000


def find_clip(data: str | Path, clip_id: str | None) -> RawClip:
    """The clip `clip_id` of a shard folder (the first clip if None)."""
    for clip in read_shards(data):
        if clip_id is None or clip.clip_id == clip_id:
            return clip
    raise ValueError(f"clip: {clip_id!r} not found in {data}" if clip_id else f"data: no clips in {data}")


def fused(clip: RawClip) -> tuple[np.ndarray, np.ndarray]:
    """All cameras' flows (T, N, 3) and colours (N, 3) float in [0, 1], concatenated."""
    flows = np.concatenate([c.flows for c in clip.cameras], axis=1)
    colors = np.concatenate([c.colors for c in clip.cameras]).astype(np.float32) / 255.0
    return flows, colors


def _subsample(n: int, k: int) -> np.ndarray:
    return np.linspace(0, n - 1, min(n, k)).astype(np.int64)


def _scatter(ax, pts, c, title, s=1.0, **kw) -> None:
    ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], c=c, s=s, depthshade=False, **kw)
    ax.set_title(title, fontsize=9)
    lo, hi = pts.min(0), pts.max(0)
    mid, r = (lo + hi) / 2, (hi - lo).max() / 2 + 1e-3
    ax.set_xlim(mid[0] - r, mid[0] + r)
    ax.set_ylim(mid[1] - r, mid[1] + r)
    ax.set_zlim(mid[2] - r, mid[2] + r)
    ax.view_init(elev=35, azim=-150)
    ax.set_proj_type("ortho")


def _flow_panel(ax, flows, step: int, title: str) -> None:
    """Scene at t = 0 in grey, moving points coloured by their displacement to frame `step`."""
    disp = np.linalg.norm(flows[step] - flows[0], axis=-1)
    idx = _subsample(flows.shape[1], MAX_PLOT_POINTS)
    _scatter(ax, flows[0, idx], "0.75", title, s=0.5)
    mov = np.nonzero(disp > MOVING)[0]
    if mov.size:
        mov = mov[_subsample(mov.size, 1500)]
        ax.scatter(*flows[step, mov].T, c=disp[mov], cmap="viridis", s=2, depthshade=False)
        for i in mov[:: max(1, mov.size // 150)]:
            seg = flows[[0, step], i]
            ax.plot(seg[:, 0], seg[:, 1], seg[:, 2], color="tab:red", lw=0.4)


def preview_figure(clip: RawClip):
    """A matplotlib figure: RGB views (top), fused cloud and first/last-step flows (bottom)."""
    flows, colors = fused(clip)
    V = len(clip.cameras)
    fig = plt.figure(figsize=(4 * max(V, 3), 7.5))
    for i, cam in enumerate(clip.cameras):
        ax = fig.add_subplot(2, max(V, 3), i + 1)
        ax.imshow(cam.view.rgb)
        ax.set_title(f"{cam.name} ({cam.flows.shape[1]} pts)", fontsize=9)
        ax.axis("off")
    cols = max(V, 3)
    idx = _subsample(flows.shape[1], MAX_PLOT_POINTS)
    ax = fig.add_subplot(2, cols, cols + 1, projection="3d")
    _scatter(ax, flows[0, idx], colors[idx], "fused scene cloud, t = 0")
    _flow_panel(fig.add_subplot(2, cols, cols + 2, projection="3d"), flows, 1, "GT flow t = 0 -> 1")
    _flow_panel(fig.add_subplot(2, cols, cols + 3, projection="3d"), flows, flows.shape[0] - 1,
                f"GT flow t = 0 -> {flows.shape[0] - 1}")
    meta = clip.metadata
    fig.suptitle(f"{clip.clip_id}: {meta.get('category', '')} / {meta.get('behaviour', '')}", fontsize=11)
    fig.tight_layout()
    return fig


def write_preview(clip: RawClip, out: str | Path) -> Path:
    """Save the preview figure as a PNG (atomically)."""
    fig = preview_figure(clip)
    out = Path(out)
    with atomic_open(out, "wb") as f:
        fig.savefig(f, format="png", dpi=90)
    plt.close(fig)
    return out


def write_video(clip: RawClip, out: str | Path, fps: int = 5) -> Path:
    """Animated GIF of the fused cloud moving through the clip's T frames (moving points highlighted)."""
    from matplotlib.animation import FuncAnimation, PillowWriter

    flows, colors = fused(clip)
    idx = _subsample(flows.shape[1], MAX_PLOT_POINTS)
    moving = np.linalg.norm(flows[:, idx] - flows[:1, idx], axis=-1).max(0) > MOVING
    fig = plt.figure(figsize=(5, 5))
    ax = fig.add_subplot(projection="3d")

    def draw(t: int):
        ax.cla()
        c = colors[idx].copy()
        c[moving] = [1.0, 0.0, 1.0]
        _scatter(ax, flows[t, idx], c, f"{clip.clip_id}  t = {t}")

    anim = FuncAnimation(fig, draw, frames=flows.shape[0])
    out = Path(out)
    tmp = out.with_name(f".{out.name}.tmp.gif")
    anim.save(tmp, writer=PillowWriter(fps=fps))
    plt.close(fig)
    tmp.replace(out)
    return out
