"""Time two (or more) pointworld source trees in one run, interleaved, on the same machine and load.

    git worktree add /tmp/base <old commit>
    .venv/bin/python benchmarks/side_by_side.py --trees base=/tmp/base/src new=src --rounds 3 \
        planning --ks 16,64,256 --precision bf16
    .venv/bin/python benchmarks/side_by_side.py --trees base=/tmp/base/src new=src --rounds 3 \
        training --data /work/runs/data/train_s1 /work/runs/data/train_s4 --steps 22
    .venv/bin/python benchmarks/side_by_side.py --trees base=/tmp/base/src new=src \
        --tree-args new='--robot-token-cell 0.03' --rounds 3 planning --ks 16,64,256

Each round runs every tree once, one after the other, as a subprocess with PYTHONPATH=<tree> (the benchmark
scripts are this checkout's: benchmarks/model.py for planning, benchmarks/train_step.py for training), so a
load spike on this shared machine hits the trees alike. Prints one JSON object: every subprocess row, and per
tree and case the best and median of the rounds plus the ratio of each tree's best to the first tree's.
Planning is ranked by candidates per CPU second, training by clips per CPU second (process CPU time: wall time
on a shared 2-core box measures the neighbours).
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import statistics
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent


def _run(tree: str, cmd: list[str]) -> dict:
    env = dict(os.environ, PYTHONPATH=str(Path(tree).resolve()), OMP_NUM_THREADS="1", OMP_WAIT_POLICY="PASSIVE")
    out = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True).stdout
    try:
        return json.loads(out)  # benchmarks/model.py: one indented object
    except json.JSONDecodeError:
        return json.loads(out.strip().splitlines()[-1])  # a one-line object after other output


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trees", nargs="+", required=True, help="NAME=PATH of each tree's src folder")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--tree-args", nargs="+", default=[], metavar="NAME=ARGS",
                    help="more arguments for one tree's benchmark command, e.g. new='--robot-token-cell 0.03' "
                         "(so each tree runs its own recipe)")
    sub = ap.add_subparsers(dest="case", required=True)
    p = sub.add_parser("planning", help="benchmarks/model.py batched-K throughput")
    p.add_argument("--ks", default="16,64,256")
    p.add_argument("--precision", default="bf16")
    p.add_argument("--max-batch", type=int, default=16)
    p.add_argument("--points", type=int, default=1000)
    p.add_argument("--robot-points", type=int, default=500)
    p.add_argument("--repeats", type=int, default=3, help="benchmarks/model.py --batched-repeats (median of them)")
    t = sub.add_parser("training", help="benchmarks/train_step.py (the recipe's stage-3 command)")
    t.add_argument("--data", nargs="+", required=True)
    t.add_argument("--steps", type=int, default=22)
    t.add_argument("--out", default="/tmp/pointworld_side_by_side")
    t.add_argument("--extra", nargs=argparse.REMAINDER, default=[])
    args = ap.parse_args()
    trees = dict(item.split("=", 1) for item in args.trees)
    tree_args = {name: shlex.split(extra) for name, extra in (item.split("=", 1) for item in args.tree_args)}
    for name in tree_args:
        if name not in trees:
            raise SystemExit(f"--tree-args {name}=...: no tree named {name} in --trees")
    for name, path in trees.items():
        if not (Path(path) / "pointworld" / "__init__.py").is_file():
            raise SystemExit(f"--trees {name}={path}: no pointworld package there (give the tree's src folder)")
    rows: list[dict] = []
    for r in range(args.rounds):
        for name, path in trees.items():
            if args.case == "planning":
                cmd = [sys.executable, str(HERE / "model.py"), "--skip-forward", "--precision", args.precision,
                       "--ks", args.ks, "--max-batch", str(args.max_batch), "--batched-points", str(args.points),
                       "--robot-points", str(args.robot_points), "--batched-repeats", str(args.repeats)]  # fmt: skip
                result = _run(path, cmd + tree_args.get(name, []))
                for row in result["batched_k"]:
                    rows.append(dict(row, tree=name, round=r, key=f"K={row['K']}", rate=row["candidates_per_cpu_s"]))
            else:
                cmd = [sys.executable, str(HERE / "train_step.py"), "--data", *args.data, "--steps", str(args.steps),
                       "--out", f"{args.out}_{name}"]  # fmt: skip
                extra = args.extra + tree_args.get(name, [])
                cmd += ["--extra", *extra] if extra else []
                row = _run(path, cmd)
                rows.append(dict(row, tree=name, round=r, key="train", rate=row["clips_per_cpu_s"]))
            print(f"round {r} {name}: " + ", ".join(f"{x['key']} {x['rate']:.2f}" for x in rows if x["tree"] == name
                                                    and x["round"] == r), file=sys.stderr)  # fmt: skip
    summary: dict[str, dict] = {}
    first = next(iter(trees))
    for key in dict.fromkeys(x["key"] for x in rows):
        summary[key] = {}
        for name in trees:
            rates = [x["rate"] for x in rows if x["key"] == key and x["tree"] == name]
            summary[key][name] = {"best": max(rates), "median": statistics.median(rates), "rounds": rates}
        base = summary[key][first]["best"]
        for name in trees:
            summary[key][name]["best_vs_" + first] = summary[key][name]["best"] / base
    json.dump({"case": args.case, "trees": trees, "rate_unit": "candidates per CPU s" if args.case == "planning"
               else "clips per CPU s", "summary": summary, "rows": rows}, sys.stdout, indent=1)  # fmt: skip
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
