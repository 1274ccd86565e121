"""Where a follow-gated model's error on moving points comes from: its gate, or its head.

    python recipes/follow_probe.py --checkpoint CKPT --data VAL_DIR --behaviour grasp_lift [--max-clips 64]

For each clip of the behaviour (among the first --max-clips), on the points that move more than 1 cm, the mean
l2 error in mm over all steps of:
    model          the model's prediction
    copy           copying the nearest robot point's motion f outright (gripper_follow without its radius)
    share_copy     copying the true share c of f (train.loss.gate_targets): the floor of any gate times f
    true_gate      the model's head kept, its gate g replaced by c
and the mean gate g, true share c and head displacement (mm) on those points. Prints one JSON line per clip and
a MEAN line. Needs a model with robot_follow_gate (both the sum and the mixture form).
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from pointworld.config import LossConfig
from pointworld.data.collate import collate_clips
from pointworld.data.opening import open_shards
from pointworld.model.checkpoints import load_trained_model
from pointworld.train.loss import gate_targets

MOVED = 0.01  # metres: a point counts as moving past this


def probe_clip(model, clip) -> dict:
    batch = collate_clips([clip])
    with torch.no_grad():
        pos, _ = model(batch)
    g = torch.sigmoid(model.gate_aux["follow_logit"])[..., None]  # (H, N, 1)
    f = model.gate_aux["follow"]  # (H, N, 3)
    x0, gt = batch.scene_points[None], batch.future_positions
    mixture = model.cfg.robot_follow_mixture
    own = pos - x0 - g * f  # the head's term: (1 - g) head (mixture) or head (sum)
    head = own / (1 - g).clamp_min(1e-6) if mixture else own
    c = gate_targets(f, batch, LossConfig())[0][..., None]
    moved = (gt - x0).norm(dim=-1).amax(0) > MOVED  # (N,)

    def err(p: torch.Tensor) -> float:
        return float((p - gt)[:, moved].norm(dim=-1).mean() * 1000)

    return {
        "clip": clip.clip_id, "moved_points": int(moved.sum()), "model": err(pos), "copy": err(x0 + f),
        "share_copy": err(x0 + c * f), "true_gate": err(x0 + c * f + ((1 - c) * head if mixture else head)),
        "gate": float(g[:, moved].mean()), "true_share": float(c[:, moved].mean()),
        "head_mm": float(head[:, moved].norm(dim=-1).mean() * 1000),
    }  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--data", required=True)
    ap.add_argument("--behaviour", required=True)
    ap.add_argument("--max-clips", type=int, default=64)
    args = ap.parse_args()
    model, _ = load_trained_model(args.checkpoint, "cpu")
    if not model.cfg.robot_follow_gate:
        raise SystemExit(f"{args.checkpoint}: the model has no follow gate (ModelConfig.robot_follow_gate) to probe")
    model.eval()
    model.training = True  # the top module only: it keeps gate_aux; the backbone stays in eval mode
    rows = []
    for n, clip in enumerate(open_shards(args.data, train=False, seed=0, num_cameras=None, augment=False)):
        if n >= args.max_clips:
            break
        if clip.metadata.get("behaviour") == args.behaviour and clip.future_positions is not None:
            rows.append(probe_clip(model, clip))
            print(json.dumps(rows[-1]), flush=True)
    if not rows:
        raise SystemExit(f"--behaviour: no {args.behaviour!r} clip among the first {args.max_clips} of {args.data}")
    keys = [k for k in rows[0] if k not in ("clip", "moved_points")]
    print("MEAN", json.dumps({k: round(float(np.mean([r[k] for r in rows])), 3) for k in keys}))


if __name__ == "__main__":
    main()
