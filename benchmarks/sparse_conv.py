"""The submanifold sparse convolution level by level: pointworld's pair path and table path, and with --reference
spconv's SubMConv3d (Pointcept's PTv3 runs on it), forward + backward on the same voxels.

    .venv/bin/python benchmarks/sparse_conv.py --points 1000,3000,12000
    PYTHONPATH=src <a venv with spconv 2.x>/bin/python benchmarks/sparse_conv.py --reference

The levels are those that the PTv3 default configuration builds from benchmarks/ptv3.py's tabletop cloud (full
resolution, then grid pooling by 2 four times) at its encoder widths 32 / 64 / 128 / 256 / 512; every conv is a
block's xCPE conv, C -> C with bias. Kernel maps are built once per level and outside the timing, as a PTv3 step
shares them among a level's blocks; spconv's indice pairs likewise (built once, handed to every call). The paths
take turns within each repeat (this machine drifts). One JSON object: per level its points, channels, occupied
neighbour pairs, each path's process-CPU milliseconds (median) and their ratios to the pair path and to spconv.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import statistics
import sys
import time
from pathlib import Path

import torch

from pointworld.model.allocator import keep_freed_memory
from pointworld.model.ptv3 import PointLevel, full_resolution_level, pool_level
from pointworld.model.sparse_conv import SubMConv3d, _SubMConvFunction, _SubMConvTableFunction

CHANNELS = (32, 64, 128, 256, 512)
"""The PTv3 default configuration's encoder widths, one per level."""


def _sibling(name: str):
    """benchmarks/<name>.py as a module (without putting benchmarks/ on sys.path, where model.py / plan.py live)."""
    spec = importlib.util.spec_from_file_location(f"bench_{name}", Path(__file__).with_name(f"{name}.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def ptv3_levels(num_points: int) -> list[PointLevel]:
    """The five levels of the PTv3 default configuration on benchmarks/ptv3.py's tabletop cloud of num_points."""
    ptv3 = _sibling("ptv3")
    cfg = ptv3.ptv3_default_config()
    grid = ptv3.tabletop_grid(num_points)
    levels = [full_resolution_level(grid, torch.zeros(num_points, dtype=torch.int64), 1, cfg.orders,
                                    cfg.serialization_depth)]  # fmt: skip
    for stride in cfg.enc_strides[1:]:
        levels.append(pool_level(levels[-1], stride))
    return levels


def pointworld_step(level: PointLevel, channels: int, table: bool):
    """One forward + backward of pointworld's conv on the level (the table (im2col) path or the pair path); the step
    returns the weight's and the input's gradients."""
    torch.manual_seed(0)
    conv = SubMConv3d(channels, channels)
    nbr = level.neighbours()
    x = torch.randn(level.num_points, channels, requires_grad=True)
    grad = torch.randn(level.num_points, channels)
    fn = _SubMConvTableFunction if table else _SubMConvFunction

    def step() -> tuple[torch.Tensor, torch.Tensor]:
        conv.weight.grad = conv.bias.grad = x.grad = None  # fresh gradients, as a training step's zero_grad
        fn.apply(x, conv.weight, conv.bias, nbr, torch.float32).backward(grad)
        return conv.weight.grad, x.grad

    return step


def spconv_step(level: PointLevel, channels: int):
    """One forward + backward of spconv's SubMConv3d (3^3, bias) on the level's voxels, its indice pairs built once."""
    try:
        import spconv.pytorch as spconv
    except ImportError as e:
        raise SystemExit("--reference: spconv is not importable here; run with a venv that has spconv 2.x") from e
    _sibling("ptv3_reference")._patch_spconv_cpu_backward()  # its CPU backward asks CUDA for a stream otherwise
    torch.manual_seed(0)
    conv = spconv.SubMConv3d(channels, channels, 3, bias=True, indice_key="level")
    coords = torch.cat([torch.zeros(level.num_points, 1, dtype=torch.int32), level.grid.int()], 1)  # (N, 4) b,x,y,z
    shape = (level.grid.max(0).values + 1).tolist()
    x = torch.randn(level.num_points, channels, requires_grad=True)
    grad = torch.randn(level.num_points, channels)
    pairs = conv(spconv.SparseConvTensor(x, coords, shape, 1)).indice_dict

    def step() -> None:
        conv.weight.grad = conv.bias.grad = x.grad = None
        sparse = spconv.SparseConvTensor(x, coords, shape, 1)
        sparse.indice_dict = dict(pairs)
        conv(sparse).features.backward(grad)

    return step


def time_level(level: PointLevel, channels: int, repeats: int, reference: bool) -> dict:
    """Process-CPU ms (medians) of each path on one level, the paths in turn within every repeat."""
    steps = {"pair": pointworld_step(level, channels, table=False), "table": pointworld_step(level, channels, True)}
    if reference:
        steps["spconv"] = spconv_step(level, channels)
    times: dict[str, list[float]] = {name: [] for name in steps}
    for step in steps.values():
        step()  # warm-up
    for _ in range(repeats):
        for name, step in steps.items():
            start = time.process_time()
            step()
            times[name].append((time.process_time() - start) * 1e3)
    row = {"points": level.num_points, "channels": channels, "pairs": int(level.neighbours().src.numel())}
    row.update({f"{name}_ms": statistics.median(t) for name, t in times.items()})
    row["table_over_pair"] = row["table_ms"] / row["pair_ms"]
    if reference:
        row["pair_over_spconv"] = row["pair_ms"] / row["spconv_ms"]
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", default="1000,3000,12000", help="comma list of cloud sizes")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--reference", action="store_true", help="also time spconv's SubMConv3d (needs spconv 2.x)")
    args = ap.parse_args()
    if args.repeats < 1:
        raise SystemExit("--repeats: must be at least 1")
    torch.set_num_threads(args.threads)
    kept = keep_freed_memory()  # as training runs: no page faults on the large weight gradients
    result = {"torch": torch.__version__, "threads": args.threads, "keep_freed_memory": kept, "levels": []}
    for n in [int(p) for p in args.points.split(",") if p]:
        for index, level in enumerate(ptv3_levels(n)):
            timed = time_level(level, CHANNELS[index], args.repeats, args.reference)
            row = {"cloud_points": n, "level": index, **timed}
            result["levels"].append(row)
            print(f"N={n} level {index}: {row['points']} points, C={row['channels']}: pair {row['pair_ms']:.2f} ms, "
                  f"table {row['table_ms']:.2f}" + (f", spconv {row['spconv_ms']:.2f}" if args.reference else ""),
                  file=sys.stderr)  # fmt: skip
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
