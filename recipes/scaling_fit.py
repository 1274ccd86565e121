"""Log-linear fits and the plot of the scaling study (recipes/scaling.sh): l2_moved vs data size and model size.

    python recipes/scaling_fit.py --work WORK --sizes 16 32 ... --presets nano micro tiny --data-preset nano \
        --model-clips 256 --steps 300 --png WORK/scaling.png

Reads WORK/<preset>_<clips>.eval.json (`pointworld eval --json`). For each axis it fits
l2_moved = a + b log10(x) by least squares (x = training clips, or parameters) and prints JSON with the
points, the slope b (metres per 10x; b log10 2 per doubling), the intercept and R^2; the PNG draws the
points and the fitted lines on a log x-axis, as the paper's scaling figure does.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def log_linear_fit(x: np.ndarray, y: np.ndarray) -> dict[str, float]:
    """Least-squares y = a + b log10(x): {'slope': b, 'intercept': a, 'r2', 'slope_per_doubling'}."""
    x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    if x.shape != y.shape or x.ndim != 1 or len(x) < 2 or (x <= 0).any():
        raise ValueError(f"x: need >= 2 positive values with one y each, got x {x.tolist()} y {y.tolist()}")
    u = np.log10(x)
    b, a = np.polyfit(u, y, 1)
    residual = y - (a + b * u)
    total = ((y - y.mean()) ** 2).sum()
    r2 = 1.0 - (residual**2).sum() / total if total > 0 else float("nan")
    return {"slope": float(b), "intercept": float(a), "r2": float(r2), "slope_per_doubling": float(b * np.log10(2))}


def _point(work: Path, preset: str, clips: int) -> dict:
    result = json.loads((work / f"{preset}_{clips}.eval.json").read_text())
    ratio = (result.get("l2_moved_vs_zero_motion") or {}).get("ratio")
    return {"preset": preset, "clips": clips, "l2_moved": result["l2_moved"], "ratio_to_zero_motion": ratio,
            "num_clips": result["num_clips"]}


def _parameters(preset: str) -> int:
    from pointworld.config import model_preset
    from pointworld.model.pointworld import PointWorldModel, count_parameters

    return count_parameters(PointWorldModel(model_preset(preset)))


def _plot(data: dict, model: dict, png: Path, steps: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6))
    for ax, block, label in ((axes[0], data, "training clips"), (axes[1], model, "parameters")):
        x = np.array([p["x"] for p in block["points"]], dtype=float)
        y = 1000 * np.array([p["l2_moved"] for p in block["points"]])
        fit = block["fit"]
        grid = np.geomspace(x.min(), x.max(), 50)
        ax.plot(x, y, "o", color="tab:blue")
        ax.plot(grid, 1000 * (fit["intercept"] + fit["slope"] * np.log10(grid)), "--", color="tab:orange",
                label=f"slope {1000 * fit['slope']:.2f} mm / 10x, R² {fit['r2']:.2f}")
        ax.set_xscale("log")
        ax.minorticks_off()
        ax.set_xticks(x, [f"{v / 1e6:.2f}M" if v >= 1e5 else f"{v:g}" for v in x])
        ax.set_xlabel(label)
        ax.set_ylabel("l2_moved (mm)")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    axes[0].set_title(f"data ({data['preset']}, {steps} steps)", fontsize=9)
    axes[1].set_title(f"model size ({model['clips']} clips, {steps} steps)", fontsize=9)
    fig.tight_layout()
    fig.savefig(png, dpi=120)


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--work", type=Path, required=True)
    p.add_argument("--sizes", type=int, nargs="+", required=True)
    p.add_argument("--presets", nargs="+", required=True)
    p.add_argument("--data-preset", required=True)
    p.add_argument("--model-clips", type=int, required=True)
    p.add_argument("--steps", type=int, required=True, help="the step budget of every point (recorded)")
    p.add_argument("--png", type=Path)
    args = p.parse_args(argv)
    data_points = [dict(_point(args.work, args.data_preset, n), x=n) for n in args.sizes]
    model_points = [dict(_point(args.work, m, args.model_clips), x=_parameters(m)) for m in args.presets]
    out = {"steps": args.steps, "fit_form": "l2_moved [m] = intercept + slope * log10(x)",
           "data": {"preset": args.data_preset, "points": data_points},
           "model": {"clips": args.model_clips, "points": model_points}}  # fmt: skip
    for block in (out["data"], out["model"]):
        block["fit"] = log_linear_fit([q["x"] for q in block["points"]], [q["l2_moved"] for q in block["points"]])
    if args.png is not None:
        _plot(out["data"], out["model"], args.png, args.steps)
        out["png"] = str(args.png)
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
