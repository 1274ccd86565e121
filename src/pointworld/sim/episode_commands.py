"""`pointworld sim episode --out DIR --seed S`: a synthetic DROID episode with ground truth (issue 13).

Registered by pointworld.sim.commands under `pointworld sim`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from pointworld.reporting import emit


def register_episode(sim_sub) -> None:
    """Add `episode` to the `pointworld sim` subcommands."""
    e = sim_sub.add_parser("episode", help="a synthetic DROID episode (Panda + 2F-85, stereo cameras, ground truth)")
    e.add_argument("--out", required=True, type=Path, help="new episode folder")
    e.add_argument("--seed", type=int, default=0, help="episode seed (the category cycles with it by default)")
    e.add_argument("--category", choices=("rigid", "articulated", "deformable"), default=None,
                   help="scene kind (default: by seed)")
    e.add_argument("--duration", type=float, default=None, help="longest episode in seconds (default 10)")
    e.add_argument("--fps", type=float, default=None, help="recording rate (default 20 Hz)")
    e.add_argument("--width", type=int, default=None, help="image width (default 640)")
    e.add_argument("--height", type=int, default=None, help="image height (default 360)")
    e.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    e.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    e.set_defaults(func=_sim_episode)


def _sim_episode(args: argparse.Namespace) -> int:
    from pointworld.sim.episode import EpisodeConfig, generate_episode

    kw = {k: getattr(args, k) for k in ("duration", "fps", "width", "height") if getattr(args, k) is not None}
    for k, v in kw.items():
        if v <= 0:
            raise ValueError(f"--{k}: must be positive, got {v}")
    summary = generate_episode(args.out, args.seed, args.category, EpisodeConfig(**kw),
                               progress=not args.no_progress and sys.stderr.isatty())
    emit(summary, args.json)
    return 0
