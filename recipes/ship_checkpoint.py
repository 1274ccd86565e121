"""Turn a finished `pointworld train` run into the shipped inference checkpoint.

    python recipes/ship_checkpoint.py --run RUN --out src/pointworld/checkpoints/tiny [--eval EVAL_JSON]

Writes into --out:
    model.safetensors   weights + normalisation buffers (the format WorldModel.from_checkpoint reads)
    config.json         the resolved ModelConfig
    normalization.json  the input statistics and displacement scale held in the buffers, readable
    training.json       the training config, step count, training time and (if given) the evaluation
The checkpoint is then reloaded with WorldModel.from_checkpoint and compared tensor by tensor.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

from pointworld.atomic import atomic_write_text
from pointworld.model.inference import WorldModel, save_model
from pointworld.train.models import load_trained_model, resolve_checkpoint

STAT_BUFFERS = ("scene_mean", "scene_std", "robot_mean", "robot_std", "displacement_scale")
EVAL_KEYS = ("l2", "l2_moved", "l2_static", "l2_moved_per_step", "num_clips", "num_clips_moved",
             "l2_moved_vs_zero_motion")


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", required=True, help="training run folder (or checkpoint file)")
    p.add_argument("--out", required=True, type=Path, help="checkpoint folder to write")
    p.add_argument("--eval", type=Path, help="`pointworld eval --json` output to record beside the weights")
    args = p.parse_args(argv)

    model, meta = load_trained_model(args.run)
    if meta["model"]["name"] != "pointworld":
        raise ValueError(f"--run: holds a {meta['model']['name']!r} model; only PointWorld models ship")
    save_model(model, args.out)
    stats = {name: getattr(model, name).tolist() for name in STAT_BUFFERS}
    atomic_write_text(args.out / "normalization.json", json.dumps(stats, indent=1) + "\n")
    record = {
        "source": str(resolve_checkpoint(args.run)),
        "step": meta.get("step"),
        "training_seconds": meta.get("elapsed_s"),
        "train_config": meta.get("train_config"),
    }
    if args.eval is not None:
        result = json.loads(args.eval.read_text())
        record["eval"] = {"data": result.get("data"), "model": {k: result.get(k) for k in EVAL_KEYS},
                          "baselines": {n: {k: b.get(k) for k in EVAL_KEYS}
                                        for n, b in result.get("baselines", {}).items()}}  # fmt: skip
    atomic_write_text(args.out / "training.json", json.dumps(record, indent=1) + "\n")

    reloaded = WorldModel.from_checkpoint(args.out, device="cpu").model.state_dict()
    for name, value in model.state_dict().items():
        if not torch.equal(value.cpu(), reloaded[name]):
            raise RuntimeError(f"shipped checkpoint differs from the run in {name}")
    size = sum(f.stat().st_size for f in args.out.iterdir())
    print(json.dumps({"out": str(args.out), "step": record["step"], "bytes": size}))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
