"""Time the browser viewer on a simulated clip; prints one JSON object.

Run: .venv/bin/python benchmarks/viewer.py [--points 20000] [--no-browser]

Measures, for the data view of one simulated clip (all its points, up to --points): opening the clip
(decode + fuse + robot FK + first draw), redrawing one step (what the timeline does every 0.1 s while
playing, so its ratio to 0.1 s says how much of real time playback needs), exporting all steps as a
self-contained HTML page (time and size), and a headless Chromium screenshot of the live view.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--points", type=int, default=20000, help="scene points drawn")
    parser.add_argument("--no-browser", action="store_true", help="skip the screenshot timing")
    args = parser.parse_args()

    from pointworld.data.dataset import ShardIndex
    from pointworld.data.shards import ShardWriter
    from pointworld.sim.clip import make_clip
    from pointworld.viz.data_view import DataViewer
    from pointworld.viz.export import export_view
    from pointworld.viz.server import start_server, url_of

    out: dict = {"points_requested": args.points}
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "data"
        with ShardWriter(data) as writer:
            writer.write(make_clip(7, 0, "rigid").clip)
        server = start_server("127.0.0.1", 0)
        try:
            tic = time.perf_counter()
            viewer = DataViewer(server, ShardIndex(data), max_points=args.points)
            out["open_clip_s"] = time.perf_counter() - tic
            out["points_drawn"] = viewer.view.num_points
            out["frames"] = viewer.view.num_frames
            steps = list(range(1, viewer.view.num_frames)) * 3
            viewer.set_step(1)  # warm-up: the first flow colours import matplotlib's colour maps
            viewer.set_step(0)
            tic = time.perf_counter()
            for step in steps:
                viewer.set_step(step)
            per_step = (time.perf_counter() - tic) / len(steps)
            out["redraw_step_ms"] = 1000 * per_step
            out["redraw_vs_frame_time"] = per_step / 0.1
            html = Path(tmp) / "view.html"
            tic = time.perf_counter()
            export_view(server, html, range(viewer.view.num_frames), viewer.set_step)
            out["export_html_s"] = time.perf_counter() - tic
            out["export_html_mb"] = html.stat().st_size / 1e6
            if not args.no_browser:
                from pointworld.viz.browser import screenshot

                tic = time.perf_counter()
                screenshot(url_of(server), Path(tmp) / "shot.png", size=(1280, 800))
                out["screenshot_s"] = time.perf_counter() - tic
        finally:
            server.stop()
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
