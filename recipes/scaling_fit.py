"""Log-linear fits and the plot of the scaling study (recipes/scaling.sh): l2_moved vs data size and model size.

    python recipes/scaling_fit.py --work WORK --sizes 32 64 ... --presets nano micro tiny --data-preset nano \
        --model-clips 512 --steps 600 --png WORK/scaling.png [--markdown]

Reads WORK/<preset>_<clips>.eval.json (`pointworld eval --json`, with the zero_motion baseline) and each
point's budget (WORK/<run>/config.json, WORK/<run>.train.json, WORK/<run>.time.jsonl); a point trained for a
number of steps other than --steps is refused (the study compares points at one budget). For each axis it fits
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
    if len(np.unique(x)) < 2:
        raise ValueError(f"x: need at least two different values to fit a slope, got {x.tolist()}")
    u = np.log10(x)
    b, a = np.polyfit(u, y, 1)
    residual = y - (a + b * u)
    total = ((y - y.mean()) ** 2).sum()
    r2 = 1.0 - (residual**2).sum() / total if total > 0 else float("nan")
    return {"slope": float(b), "intercept": float(a), "r2": float(r2), "slope_per_doubling": float(b * np.log10(2))}


def slope_interval(per_clip: np.ndarray, x: np.ndarray, resamples: int = 2000, level: float = 0.95,
                   seed: int = 0) -> dict[str, object]:
    """Paired bootstrap of the fitted slope over the held-out clips.

    per_clip: (points, clips) l2_moved of every point on the same clips (NaN = no moving point); x: (points,).
    Each resample draws clips with replacement, the same clips for every point (the points share their
    evaluation clips, so their errors are correlated and the slope is tighter than the points' own intervals
    suggest), averages each point over them and refits. Returns {'ci': [low, high], 'level',
    'share_negative' (fraction of resamples with a negative slope), 'num_clips'}.
    """
    per_clip = np.asarray(per_clip, dtype=np.float64)
    keep = ~np.isnan(per_clip).any(axis=0)
    y = per_clip[:, keep]  # (points, clips used)
    draws = np.random.default_rng(seed).integers(0, y.shape[1], size=(resamples, y.shape[1]))
    means = y[:, draws].mean(axis=2)  # (points, resamples)
    u = np.log10(np.asarray(x, dtype=np.float64))
    slopes = np.polyfit(u, means, 1)[0]  # one fit per resample column
    tail = 100 * (1 - level) / 2
    low, high = np.percentile(slopes, [tail, 100 - tail])
    return {"ci": [float(low), float(high)], "level": level, "share_negative": float((slopes < 0).mean()),
            "num_clips": int(y.shape[1])}


def _budget(work: Path, name: str) -> dict:
    """What one point cost: steps and batch from the run's config.json, trainer seconds from <run>.train.json,
    wall and CPU (user + sys) seconds summed over the <run>.time.jsonl lines (one per training invocation)."""
    cfg = json.loads((work / name / "config.json").read_text())["train_config"]
    train = json.loads((work / f"{name}.train.json").read_text())
    out = {"steps": int(train["steps"]), "batch_size": int(cfg["batch_size"]), "lr": cfg.get("lr"),
           "trainer_s": float(train["elapsed_s"])}  # fmt: skip
    times = work / f"{name}.time.jsonl"
    if times.exists():
        rows = [json.loads(line) for line in times.read_text().splitlines() if line.strip()]
        out["wall_s"] = sum(r["wall_s"] for r in rows)
        out["cpu_s"] = sum(r["user_s"] + r["sys_s"] for r in rows)
    return out


def _point(work: Path, preset: str, clips: int) -> dict:
    name = f"{preset}_{clips}"
    result = json.loads((work / f"{name}.eval.json").read_text())
    vs_zero = result.get("l2_moved_vs_zero_motion") or {}
    zero = (result.get("baselines") or {}).get("zero_motion") or {}
    per_clip = [np.nan if v is None else v for v in result["l2_moved_per_clip"]]
    return {"preset": preset, "clips": clips, "l2_moved": result["l2_moved"], "l2_static": result["l2_static"],
            "l2_moved_step1": result["l2_moved_per_step"][0], "clip_ids": result["clip_ids"],
            "l2_moved_per_clip": per_clip,
            "ratio_to_zero_motion": vs_zero.get("ratio"), "ratio_ci": vs_zero.get("ci"),
            "zero_motion_l2_moved": zero.get("l2_moved"), "num_clips": result["num_clips"],
            "budget": _budget(work, name)}  # fmt: skip


def markdown_table(out: dict) -> str:
    """The points of both axes as one markdown table (l2 in mm, times in s)."""
    rows = ["| axis | preset | params | train clips | steps x batch | l2_moved (mm) | / zero_motion [95 % CI] "
            "| l2_static (mm) | step-1 l2_moved (mm) | trainer s | CPU s |", "|---" * 11 + "|"]
    present = [axis for axis in ("data", "model") if out.get(axis)]
    for axis in present:
        for q in out[axis]["points"]:
            b, ci = q["budget"], q["ratio_ci"] or [float("nan")] * 2
            rows.append(f"| {axis} | {q['preset']} | {q['parameters'] / 1e6:.2f} M | {q['clips']} "
                        f"| {b['steps']} x {b['batch_size']} | {1000 * q['l2_moved']:.2f} "
                        f"| {q['ratio_to_zero_motion']:.3f} [{ci[0]:.3f}, {ci[1]:.3f}] | {1000 * q['l2_static']:.2f} "
                        f"| {1000 * q['l2_moved_step1']:.2f} "
                        f"| {b['trainer_s']:.0f} | {b.get('cpu_s', float('nan')):.0f} |")
    for axis, label in (("data", "log10 clips"), ("model", "log10 parameters")):
        if axis not in present:
            continue
        f, lf = out[axis]["fit"], out[axis]["last_vs_first"]
        lo, hi = (1000 * v for v in f["slope_bootstrap"]["ci"])
        rows.append(f"\n{axis}: l2_moved = {1000 * f['intercept']:.2f} mm {1000 * f['slope']:+.2f} mm x {label}, "
                    f"R^2 {f['r2']:.3f} ({1000 * f['slope_per_doubling']:+.2f} mm per doubling); slope 95 % "
                    f"paired bootstrap [{lo:+.2f}, {hi:+.2f}] mm per 10x, negative in "
                    f"{100 * f['slope_bootstrap']['share_negative']:.1f} % of resamples; largest / smallest point "
                    f"{lf['ratio']:.3f} [{lf['ci'][0]:.3f}, {lf['ci'][1]:.3f}]")
    return "\n".join(rows)


def _parameters(preset: str) -> int:
    from pointworld.config import model_preset
    from pointworld.model.pointworld import PointWorldModel, count_parameters

    return count_parameters(PointWorldModel(model_preset(preset)))


def _plot(data: dict | None, model: dict | None, png: Path, steps: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [(b, label) for b, label in ((data, "training clips"), (model, "parameters")) if b]
    fig, axes = plt.subplots(1, len(panels), figsize=(4.5 * len(panels), 3.6), squeeze=False)
    axes = list(axes[0])
    for ax, (block, label) in zip(axes, panels, strict=True):
        x = np.array([p["x"] for p in block["points"]], dtype=float)
        y = 1000 * np.array([p["l2_moved"] for p in block["points"]])
        fit = block["fit"]
        grid = np.geomspace(x.min(), x.max(), 50)
        zero = [p["zero_motion_l2_moved"] for p in block["points"] if p.get("zero_motion_l2_moved") is not None]
        if zero:  # the same held-out clips for every point, so one zero_motion level
            ax.axhline(1000 * zero[0], color="0.5", lw=1, ls=":", label=f"zero_motion {1000 * zero[0]:.1f} mm")
        ax.plot(x, y, "o", color="tab:blue")
        ax.plot(grid, 1000 * (fit["intercept"] + fit["slope"] * np.log10(grid)), "--", color="tab:orange",
                label=f"slope {1000 * fit['slope']:.2f} mm / 10x [{1000 * fit['slope_bootstrap']['ci'][0]:.2f}, "
                f"{1000 * fit['slope_bootstrap']['ci'][1]:.2f}], R² {fit['r2']:.2f}")
        ax.set_xscale("log")
        ax.minorticks_off()
        ax.set_xticks(x, [f"{v / 1e6:.2f}M" if v >= 1e5 else f"{v:g}" for v in x])
        ax.set_xlabel(label)
        ax.set_ylabel("l2_moved (mm)")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
        batch = block["points"][0]["budget"]["batch_size"]
        ax.set_title(f"data ({block['preset']}, {steps} steps x batch {batch})" if block is data else
                     f"model size ({block['clips']} clips, {steps} steps x batch {batch})", fontsize=9)
    fig.suptitle("held-out l2_moved; slope interval: 95 % paired bootstrap over the evaluation clips", fontsize=8)
    fig.tight_layout()
    fig.savefig(png, dpi=120)


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--work", type=Path, required=True)
    p.add_argument("--sizes", type=int, nargs="*", default=[], help="data axis: training-set sizes (none: no axis)")
    p.add_argument("--presets", nargs="*", default=[], help="model axis: presets (none: no axis)")
    p.add_argument("--data-preset", required=True)
    p.add_argument("--model-clips", type=int, required=True)
    p.add_argument("--steps", type=int, required=True, help="the step budget of every point (recorded)")
    p.add_argument("--png", type=Path)
    p.add_argument("--markdown", action="store_true", help="print a markdown table of the points instead of JSON")
    args = p.parse_args(argv)
    if not args.sizes and not args.presets:
        p.error("--sizes / --presets: give the points of at least one axis")
    params = {m: _parameters(m) for m in {args.data_preset, *args.presets}}
    data_points = [dict(_point(args.work, args.data_preset, n), x=n, parameters=params[args.data_preset])
                   for n in args.sizes]
    model_points = [dict(_point(args.work, m, args.model_clips), x=params[m], parameters=params[m])
                    for m in args.presets]
    for q in data_points + model_points:
        if q["budget"]["steps"] != args.steps:
            raise ValueError(f"--steps: run {q['preset']}_{q['clips']} trained {q['budget']['steps']} steps, not "
                             f"{args.steps}; finish it (rerun recipes/scaling.sh with STEPS={args.steps})")
    out = {"steps": args.steps, "fit_form": "l2_moved [m] = intercept + slope * log10(x)",
           "data": {"preset": args.data_preset, "points": data_points} if data_points else None,
           "model": {"clips": args.model_clips, "points": model_points} if model_points else None}  # fmt: skip
    from pointworld.eval.metrics import ratio_with_ci

    for block in (b for b in (out["data"], out["model"]) if b):
        pts = block["points"]
        if any(q["clip_ids"] != pts[0]["clip_ids"] for q in pts):
            raise ValueError("eval: the points were evaluated on different clips; evaluate all on the same EVAL")
        block["fit"] = log_linear_fit([q["x"] for q in pts], [q["l2_moved"] for q in pts])
        block["fit"]["slope_bootstrap"] = slope_interval(np.array([q["l2_moved_per_clip"] for q in pts]),
                                                         np.array([q["x"] for q in pts]))
        # the largest point against the smallest on the same clips (paired)
        block["last_vs_first"] = ratio_with_ci(np.array(pts[-1]["l2_moved_per_clip"]),
                                               np.array(pts[0]["l2_moved_per_clip"]))
    for q in data_points + model_points:  # the per-clip lists served the intervals; keep the JSON short
        del q["l2_moved_per_clip"], q["clip_ids"]
    if args.png is not None:
        _plot(out["data"], out["model"], args.png, args.steps)
        out["png"] = str(args.png)
    print(markdown_table(out) if args.markdown else json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
