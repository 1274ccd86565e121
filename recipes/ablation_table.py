"""Markdown tables of the train-time ablations from the eval JSON files recipes/ablations.sh writes.

    python recipes/ablation_table.py ABLATION_DIR
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

ROLLOUTS = ("chunked", "teacher_forcing", "self_feeding")
TRAIN_CAMERAS = ("1", "2", "3", "random")
TEST_CAMERAS = ("1", "2", "3")


def _ratio(result: dict, interval: bool = False) -> str:
    """The model's l2_moved over zero_motion's on the same points (as `pointworld eval` reports it)."""
    block = result["l2_moved_vs_zero_motion"]
    low, high = block["ci"]
    return f"{block['ratio']:.3f}" + (f" [{low:.3f}, {high:.3f}]" if interval else "")


def rollout_table(folder: Path) -> str:
    out = ["| training rollout | l2 (mm) | l2_moved (mm) | l2_static (mm) | l2_moved / zero_motion [95 % CI] |",
           "|---|---|---|---|---|"]  # fmt: skip
    for mode in ROLLOUTS:
        r = json.loads((folder / f"eval_rollout_{mode}.json").read_text())
        out.append(f"| {mode} | {1000 * r['l2']:.2f} | {1000 * r['l2_moved']:.2f} | {1000 * r['l2_static']:.2f} | "
                   f"{_ratio(r, interval=True)} |")  # fmt: skip
    return "\n".join(out)


def camera_table(folder: Path) -> str:
    out = ["| trained with \\ tested with | " + " | ".join(f"{c} camera{'s' * (c != '1')}" for c in TEST_CAMERAS)
           + " |", "|---|" + "---|" * len(TEST_CAMERAS)]  # fmt: skip
    for train in TRAIN_CAMERAS:
        cells = []
        for test in TEST_CAMERAS:
            r = json.loads((folder / f"eval_cams_{train}_test_{test}.json").read_text())
            cells.append(f"{1000 * r['l2_moved']:.2f} ({_ratio(r)})")
        out.append(f"| {train} | " + " | ".join(cells) + " |")
    return "\n".join(out)


if __name__ == "__main__":
    folder = Path(sys.argv[1])
    print(rollout_table(folder), "", "l2_moved in mm (ratio to zero_motion on the same points):", "",
          camera_table(folder), sep="\n")
