"""Colour maps for per-point scalars (error, σ, displacement) and their legends as small images."""

from __future__ import annotations

import io

import numpy as np


def colormap(values: np.ndarray, vmin: float, vmax: float, name: str = "viridis", log: bool = False) -> np.ndarray:
    """(N,) scalars -> (N, 3) uint8 RGB of matplotlib colour map `name` over [vmin, vmax] (clipped).

    log: map log(values) between log(vmin) and log(vmax) (vmin must then be positive).
    """
    from matplotlib import colormaps

    values = np.asarray(values, dtype=np.float64)
    if not (np.isfinite(vmin) and np.isfinite(vmax) and vmax > vmin):
        raise ValueError(f"colour range: expected finite vmin < vmax, got [{vmin}, {vmax}]")
    if log:
        if vmin <= 0:
            raise ValueError(f"colour range: a log scale needs vmin > 0, got {vmin}")
        t = (np.log(np.maximum(values, vmin)) - np.log(vmin)) / (np.log(vmax) - np.log(vmin))
    else:
        t = (values - vmin) / (vmax - vmin)
    t = np.clip(np.nan_to_num(t, nan=0.0), 0.0, 1.0)
    rgba = colormaps[name](t)  # (N, 4) floats in [0, 1]
    return (rgba[:, :3] * 255).round().astype(np.uint8)


def robust_range(values: np.ndarray, low: float = 0.0, high: float = 99.0, floor: float = 1e-6) -> tuple[float, float]:
    """(vmin, vmax) at the given percentiles of the finite values, with vmax > vmin guaranteed."""
    finite = np.asarray(values, dtype=np.float64)
    finite = finite[np.isfinite(finite)]
    if finite.size == 0:
        return 0.0, 1.0
    lo, hi = (float(v) for v in np.percentile(finite, [low, high]))
    return lo, max(hi, lo + floor)


def legend_image(vmin: float, vmax: float, label: str, name: str = "viridis", log: bool = False,
                 size: tuple[int, int] = (300, 64)) -> np.ndarray:  # fmt: skip
    """(H, W, 3) uint8 picture of a horizontal colour bar from vmin to vmax with tick labels and `label`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm, Normalize

    width, height = size
    dpi = 100
    fig = plt.figure(figsize=(width / dpi, height / dpi), dpi=dpi)
    ax = fig.add_axes([0.05, 0.55, 0.9, 0.3] if label else [0.05, 0.45, 0.9, 0.45])
    norm = LogNorm(vmin, vmax) if log else Normalize(vmin, vmax)
    fig.colorbar(plt.cm.ScalarMappable(norm=norm, cmap=name), cax=ax, orientation="horizontal")
    ax.tick_params(labelsize=7)
    if label:
        ax.set_title(label, fontsize=8)
    buf = io.BytesIO()
    fig.savefig(buf, format="raw", dpi=dpi)
    plt.close(fig)
    image = np.frombuffer(buf.getvalue(), dtype=np.uint8).reshape(height, width, 4)
    return np.ascontiguousarray(image[..., :3])
