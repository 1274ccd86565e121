"""Pointcept's PTv3 (issue 10's reference) for `benchmarks/ptv3.py --reference DIR`: same points, same process kind.

DIR is a checkout of https://github.com/Pointcept/PointTransformerV3 (its model.py and serialization/). Nothing of it
ships with pointworld; it needs spconv 2.x (CPU build), torch_scatter, addict, and timm for its DropPath. Built in
the configuration of `ptv3.ptv3_default_config`: encoder depths 2/2/2/6/2 at 32..512 channels, decoder 2/2/2/2,
patch 256, drop path 0.3, order shuffling, four orders. Differences that are the reference's own:
- flash attention off (flash_attn is CUDA only): Pointcept then sets each level's patch to
  min(smallest clip, 256) and computes softmax(QK^T)V explicitly;
- its 5x5x5 sparse-conv stem from 6 input channels (pointworld's PointWorld embedding replaces the stem, so
  pointworld's backbone has none) and BatchNorm in pooling and unpooling.

Three shims, all only for running the reference on a CPU build of torch:
- spconv 2.3.8's CPU backward asks `torch.cuda.current_stream()` for a stream and fails ("Torch not compiled with
  CUDA enabled"); its CPU forward passes stream 0, so the backward gets stream 0 too;
- in eval mode spconv fuses the conv's bias into the GEMM, which its CPU path refuses ("cpu don't support act and
  bias"); in training mode it adds the bias after the GEMMs, the same sum. So the reference's sparse convs keep
  training=True in the forward-only case (they have no other train/eval behaviour; BatchNorm and DropPath are in
  eval mode as for inference);
- timm imports torchvision, which does not import beside torch 2.13 from PyPI. Where timm cannot be imported, a
  stand-in `timm.models.layers.DropPath` is registered: per-point stochastic depth, rescaled by the keep
  probability, which is what timm's does.
"""

from __future__ import annotations

import sys
import types
from pathlib import Path

import torch
from torch import nn


class _DropPath(nn.Module):
    """Per-sample (here per-point) stochastic depth, rescaled; the semantics of timm's DropPath."""

    def __init__(self, drop_prob: float = 0.0) -> None:
        super().__init__()
        self.drop_prob = float(drop_prob)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.drop_prob == 0.0 or not self.training:
            return x
        keep = 1.0 - self.drop_prob
        mask = x.new_empty((x.shape[0],) + (1,) * (x.ndim - 1)).bernoulli_(keep)
        return x * mask / keep


def _ensure_timm_drop_path() -> None:
    try:
        from timm.models.layers import DropPath  # noqa: F401
    except Exception:  # timm missing, or its torchvision import failing
        layers = types.ModuleType("timm.models.layers")
        layers.DropPath = _DropPath
        models = types.ModuleType("timm.models")
        models.layers = layers
        timm = types.ModuleType("timm")
        timm.models = models
        sys.modules.update({"timm": timm, "timm.models": models, "timm.models.layers": layers})


def _patch_spconv_cpu_backward() -> None:
    import spconv.pytorch.ops as ops

    current = ops.get_current_stream
    ops.get_current_stream = lambda: current() if torch.cuda.is_available() else 0


def load_reference(checkout: str | Path):
    """Pointcept's PointTransformerV3 class from a checkout of Pointcept/PointTransformerV3."""
    root = Path(checkout).resolve()
    if not (root / "model.py").is_file() or not (root / "serialization").is_dir():
        raise SystemExit(
            f"--reference {checkout}: expected a checkout of github.com/Pointcept/PointTransformerV3 "
            "(model.py and serialization/)"
        )
    _ensure_timm_drop_path()
    try:
        import addict  # noqa: F401
        import spconv.pytorch  # noqa: F401
        import torch_scatter  # noqa: F401
    except ImportError as e:
        raise SystemExit(f"--reference: the reference needs {e.name}; install spconv, torch-scatter and addict") from e
    _patch_spconv_cpu_backward()
    # model.py imports `.serialization`: load the checkout as a package named after its folder
    sys.path.insert(0, str(root.parent))
    package = __import__(f"{root.name}.model", fromlist=["PointTransformerV3"])
    return package.PointTransformerV3


def reference_step(checkout: str | Path, grid: torch.Tensor, mode: str, grid_size: float = 0.015):
    """(step function, parameter count) of the reference on the (N, 3) int voxel grid: one forward (eval mode,
    inference mode) or one forward + backward (train mode) of a mean-square loss, serialization included."""
    cls = load_reference(checkout)
    torch.manual_seed(0)
    model = cls(in_channels=6, enc_patch_size=(256,) * 5, dec_patch_size=(256,) * 4, enable_flash=False)
    model.train(mode == "fwd_bwd")
    from spconv.pytorch.conv import SparseConvolution

    for module in model.modules():
        if isinstance(module, SparseConvolution):
            module.training = True  # spconv adds the bias after its GEMMs then (see the module doc)
    n = grid.shape[0]
    grid = grid.int()
    feat = torch.randn(n, 6)

    def step() -> None:
        data = {"coord": grid.float() * grid_size, "grid_coord": grid, "feat": feat,
                "batch": torch.zeros(n, dtype=torch.long), "grid_size": grid_size}  # fmt: skip
        if mode == "fwd":
            with torch.inference_mode():
                model(data)
        else:
            model.zero_grad(set_to_none=True)  # as pointworld's step (benchmarks/ptv3.py): fresh gradients each step
            model(data).feat.square().mean().backward()

    return step, sum(p.numel() for p in model.parameters())
