"""Turn a finished `pointworld train` run into a shipped checkpoint (the PointWorld model or the GBND baseline).

    python recipes/ship_checkpoint.py --run RUN --out src/pointworld/checkpoints/tiny [--eval EVAL_JSON] \
        [--work WORK --recipe recipes/train_tiny.sh --data TRAIN_DIR ...]

Writes into --out, for a PointWorld run:
    model.safetensors   weights + normalisation buffers (the format WorldModel.from_checkpoint reads)
    config.json         the resolved ModelConfig
    normalization.json  the input statistics and displacement scale held in the buffers, readable
    training.json       the training config, step count, training time and (if given) the evaluation
and for a GBND run the run's final `model.safetensors` (weights + config, the training format that
`pointworld eval --baselines gbnd` loads) and training.json. The checkpoint is then reloaded and compared
tensor by tensor. training.json names its origin without machine paths: the recipe, the run and data
folders relative to WORK (`$WORK/...`), and each data folder's seed and clip count from its manifest.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

from pointworld.atomic import atomic_write_text
from pointworld.model.checkpoints import load_trained_model
from pointworld.model.inference import WorldModel, save_model, weights_file

STAT_BUFFERS = ("scene_mean", "scene_std", "robot_mean", "robot_std", "displacement_scale")
EVAL_KEYS = ("l2", "l2_moved", "l2_static", "l2_moved_per_step", "num_clips", "num_clips_moved",
             "l2_moved_vs_zero_motion")


def _relative(path: str | Path | None, work: Path | None) -> str | None:
    """`$WORK/...` for a path under WORK, repo-relative for one under the repo, else the bare folder name."""
    if path is None:
        return None
    path = Path(path).resolve()
    for base, label in ((work, "$WORK"), (Path(__file__).resolve().parents[1], None)):
        if base is not None and path.is_relative_to(base.resolve()):
            rel = path.relative_to(base.resolve()).as_posix()
            return f"{label}/{rel}" if label else rel
    return path.name


def _relative_init(train_config: dict | None, work: Path | None) -> dict | None:
    """The training config with its warm-start checkpoint (init_from) named like the other recorded paths."""
    if not train_config or not train_config.get("init_from"):
        return train_config
    return dict(train_config, init_from=_relative(train_config["init_from"], work))


def _data_origin(folder: str | Path | None, work: Path | None) -> dict | None:
    """{'folder', 'seed', 'num_clips'} of a shard folder, from its manifest (seed: `pointworld sim generate`)."""
    if folder is None:
        return None
    from pointworld.data.shards import load_manifest

    manifest = load_manifest(folder)
    return {"folder": _relative(folder, work), "seed": (manifest.get("stats") or {}).get("seed"),
            "num_clips": manifest.get("num_clips")}


def _ship_gbnd(run: str, out: Path) -> None:
    """Copy the GBND run's final weights file as it is, and check it reloads to the same tensors."""
    from pointworld.atomic import atomic_write_bytes

    src = weights_file(run)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out / "model.safetensors", src.read_bytes())
    model, _ = load_trained_model(run)
    reloaded, _ = load_trained_model(out)
    for name, value in model.state_dict().items():
        if not torch.equal(value, reloaded.state_dict()[name]):
            raise RuntimeError(f"shipped GBND checkpoint differs from the run in {name}")


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", required=True, help="training run folder (or checkpoint file)")
    p.add_argument("--out", required=True, type=Path, help="checkpoint folder to write")
    p.add_argument("--eval", type=Path, help="`pointworld eval --json` output to record beside the weights")
    p.add_argument("--work", type=Path, help="the recipe's WORK folder: paths under it are recorded as $WORK/...")
    p.add_argument("--recipe", help="repo-relative recipe that made the run (recorded)")
    p.add_argument("--data", nargs="*", default=[], help="the run's training shard folders (seeds recorded)")
    args = p.parse_args(argv)

    model, meta = load_trained_model(args.run)
    name = meta["model"]["name"]
    if name not in ("pointworld", "gbnd"):
        raise ValueError(f"--run: holds a {name!r} model; PointWorld and GBND models ship")
    if name == "pointworld":
        save_model(model, args.out)
        stats = {n: getattr(model, n).tolist() for n in STAT_BUFFERS}
        atomic_write_text(args.out / "normalization.json", json.dumps(stats, indent=1) + "\n")
    else:
        _ship_gbnd(args.run, args.out)
    record = {
        "model": name,
        "recipe": args.recipe,
        "source": _relative(weights_file(args.run), args.work),
        "train_data": [_data_origin(d, args.work) for d in args.data],
        "step": meta.get("step"),
        "training_seconds": meta.get("elapsed_s"),
        "train_config": _relative_init(meta.get("train_config"), args.work),
    }
    if args.eval is not None:
        result = json.loads(args.eval.read_text())
        record["eval"] = {"data": _data_origin(result.get("data"), args.work),
                          "model": {k: result.get(k) for k in EVAL_KEYS},
                          "baselines": {n: {k: b.get(k) for k in EVAL_KEYS}
                                        for n, b in result.get("baselines", {}).items()}}  # fmt: skip
    atomic_write_text(args.out / "training.json", json.dumps(record, indent=1) + "\n")

    if name == "pointworld":
        reloaded = WorldModel.from_checkpoint(args.out, device="cpu").model.state_dict()
        for key, value in model.state_dict().items():
            if not torch.equal(value.cpu(), reloaded[key]):
                raise RuntimeError(f"shipped checkpoint differs from the run in {key}")
    size = sum(f.stat().st_size for f in args.out.iterdir())
    print(json.dumps({"out": str(args.out), "step": record["step"], "bytes": size}))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
