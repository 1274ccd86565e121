"""Markdown tables from `pointworld eval --json` output: summary metrics, the per-step ℓ2 on moving points,
and l2_moved per behaviour and per category with each model's ratio to zero_motion on those clips.

    python recipes/results_table.py EVAL_JSON
"""

from __future__ import annotations

import json
import sys

import numpy as np

from pointworld.eval.metrics import ratio_with_ci


def _mm(value) -> str:
    return "n/a" if value is None else f"{1000 * value:.2f}"


def tables(result: dict) -> str:
    rows = {"PointWorld tiny (shipped)": result, **result.get("baselines", {})}
    zero = result.get("baselines", {}).get("zero_motion", {}).get("l2_moved")
    out = ["| model | l2 (mm) | l2_moved (mm) | l2_static (mm) | l2_moved / zero_motion [95 % CI] | clips |",
           "|---|---|---|---|---|---|"]  # fmt: skip
    for name, r in rows.items():
        ratio = f"{r['l2_moved'] / zero:.3f}" if zero and r.get("l2_moved") is not None else "n/a"
        if "l2_moved_vs_zero_motion" in r:  # paired bootstrap over clips (pointworld eval)
            low, high = r["l2_moved_vs_zero_motion"]["ci"]
            ratio += f" [{low:.3f}, {high:.3f}]"
        out.append(f"| {name} | {_mm(r.get('l2'))} | {_mm(r.get('l2_moved'))} | {_mm(r.get('l2_static'))} | "
                   f"{ratio} | {r.get('num_clips')} |")  # fmt: skip
    horizon = len(result.get("l2_moved_per_step", []))
    out += ["", "l2_moved per step (mm), step k = k × 0.1 s:", "",
            "| model | " + " | ".join(str(k + 1) for k in range(horizon)) + " |",
            "|---|" + "---|" * horizon]  # fmt: skip
    for name, r in rows.items():
        out.append(f"| {name} | " + " | ".join(_mm(v) for v in r.get("l2_moved_per_step", [])) + " |")
    gbnd = result.get("baselines", {}).get("gbnd")
    if gbnd is not None and "l2_moved_per_clip" in result:
        out += ["", paired_line(result["l2_moved_per_clip"], gbnd["l2_moved_per_clip"], "GBND")]
    for key in ("behaviour", "category"):
        if f"by_{key}" in result:
            out += ["", f"l2_moved per {key} (mm) and its ratio to zero_motion on the same clips [95 % CI]:", "",
                    group_table(rows, key)]
    return "\n".join(out)


def group_table(rows: dict, key: str) -> str:
    """One row per group (`by_<key>` of each model): clips with moving points, then each model's l2_moved (mm)
    with its ratio to zero_motion and interval; a group where no clip has moving points shows n/a."""
    names = [n for n, r in rows.items() if f"by_{key}" in r]
    groups = sorted(set().union(*(rows[n][f"by_{key}"] for n in names)))
    out = [f"| {key} | clips (moving) | " + " | ".join(names) + " |", "|---|---|" + "---|" * len(names)]
    for group in groups:
        first = rows[names[0]][f"by_{key}"].get(group, {})
        cells = []
        for name in names:
            block = rows[name][f"by_{key}"].get(group, {})
            cell = _mm(block.get("l2_moved"))
            ratio = block.get("l2_moved_vs_zero_motion")
            if ratio and ratio.get("ratio") is not None:
                cell += f" ({ratio['ratio']:.2f} [{ratio['ci'][0]:.2f}, {ratio['ci'][1]:.2f}])"
            cells.append(cell)
        out.append(f"| {group} | {first.get('num_clips')} ({first.get('num_clips_moved')}) | "
                   + " | ".join(cells) + " |")
    return "\n".join(out)


def paired_line(model: list, other: list, name: str) -> str:
    """The model's l2_moved over another model's on the same clips, with its interval and the clip wins."""
    a = np.array([np.nan if v is None else v for v in model])
    b = np.array([np.nan if v is None else v for v in other])
    r = ratio_with_ci(a, b)
    both = ~np.isnan(a) & ~np.isnan(b)
    return (f"model l2_moved / {name}'s, paired over clips: {r['ratio']:.3f} [{r['ci'][0]:.3f}, {r['ci'][1]:.3f}]; "
            f"lower on {int((a[both] < b[both]).sum())} of {int(both.sum())} clips with moving points")


if __name__ == "__main__":
    with open(sys.argv[1]) as f:
        print(tables(json.load(f)))
