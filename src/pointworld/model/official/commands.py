"""`pointworld convert official --checkpoint FILE --out DIR`: a released checkpoint -> a pointworld one."""

from __future__ import annotations

import argparse

from pointworld.reporting import emit


def _convert_official(args: argparse.Namespace) -> int:
    from pointworld.model.official.convert import convert_checkpoint, load_converted

    out = convert_checkpoint(args.checkpoint, args.out)
    model = load_converted(out)
    cfg = model.cfg
    params = sum(p.numel() for p in model.parameters())
    emit({"out": str(out), "ptv3_size": cfg.ptv3_size, "predictor_dim": cfg.predictor_dim,
          "domains": list(cfg.domains), "vit": f"{cfg.vit_depth} blocks x {cfg.vit_embed_dim}",
          "params": params, "params_millions": round(params / 1e6, 2)}, args.json)  # fmt: skip
    return 0


def register(sub) -> None:
    p = sub.add_parser("convert", help="convert checkpoints from other formats (the released PointWorld models)")
    csub = p.add_subparsers(dest="convert_command", metavar="FORMAT")
    csub.required = True
    off = csub.add_parser(
        "official",
        help="an NVlabs/PointWorld release checkpoint (small-droid, ...) -> model.safetensors + config.json",
        description="Reads the torch.save checkpoint with weights_only=True (no pickled code runs), checks its "
        "contract, keys and shapes, and writes a pointworld checkpoint folder; refuses and writes nothing otherwise.",
    )
    off.add_argument("--checkpoint", required=True, help="the release .pt file (e.g. small-droid/model-best.pt)")
    off.add_argument("--out", required=True, help="output folder (model.safetensors + config.json)")
    off.add_argument("--json", action="store_true", help="print one JSON object")
    off.set_defaults(func=_convert_official)
