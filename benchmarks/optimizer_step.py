"""AdamW step time: torch's single-tensor, foreach and fused implementations on a model preset's parameters.

    .venv/bin/python benchmarks/optimizer_step.py [--preset tiny] [--steps 20] [--threads 1]

`pointworld train` uses the fused one on CPU and CUDA (train/trainer.py). Every implementation gets the same
parameters and the same fixed gradients, runs 3 untimed steps and `--steps` timed ones (process CPU time), and is
compared with the single-tensor result: `max_abs_diff` is the largest parameter difference after all the steps.
Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import torch

IMPLEMENTATIONS = {"single": {"foreach": False}, "foreach": {"foreach": True}, "fused": {"fused": True}}


def _run(params: list[torch.Tensor], grads: list[torch.Tensor], options: dict, warmup: int, steps: int):
    """(seconds per timed step, the parameters after warmup + steps) of one AdamW implementation."""
    ps = [p.detach().clone().requires_grad_(True) for p in params]
    for p, g in zip(ps, grads):
        p.grad = g.clone()
    opt = torch.optim.AdamW(ps, lr=1e-3, weight_decay=1e-2, **options)
    for _ in range(warmup):
        opt.step()
    t = time.process_time()
    for _ in range(steps):
        opt.step()
    return (time.process_time() - t) / steps, ps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    if args.steps < 1:
        raise SystemExit("--steps: must be at least 1")
    torch.set_num_threads(args.threads)
    from pointworld.config import model_preset
    from pointworld.model.pointworld import PointWorldModel

    torch.manual_seed(0)
    params = [p.detach() for p in PointWorldModel(model_preset(args.preset)).parameters() if p.requires_grad]
    grads = [torch.randn_like(p) for p in params]
    result = {"preset": args.preset, "tensors": len(params), "parameters": sum(p.numel() for p in params),
              "threads": args.threads, "steps": args.steps}  # fmt: skip
    reference = None
    for name, options in IMPLEMENTATIONS.items():
        seconds, final = _run(params, grads, options, warmup=3, steps=args.steps)
        reference = reference or final
        diff = max(float((a - b).detach().abs().max()) for a, b in zip(final, reference))
        result[name] = {"ms_per_step": seconds * 1e3, "max_abs_diff": diff}
        print(f"{name}: {seconds * 1e3:.1f} ms per step, max |diff| {diff:.1e}", file=sys.stderr)
    json.dump(result, sys.stdout, indent=1)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
