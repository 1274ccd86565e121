"""Table 1 building blocks before augmentation: camera choice, fusing views, image resize.

A `FusedScene` is the concatenation of the chosen cameras' point flows; the pipeline then filters
and subsamples it with index arrays (`FusedScene.take`), so every per-point array stays aligned.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from pointworld.types import CameraFlows, RGBDView


@dataclass
class FusedScene:
    """Scene points of several cameras, concatenated.

    flows: (T, N, 3) float32 positions (flows[0] = t = 0); colors: (N, 3) float32 in [0, 1];
    normals: (N, 3) float32; visibility: (T, N) bool; depth_valid: (N,) bool;
    camera_index: (N,) int64 index into the chosen cameras.
    """

    flows: np.ndarray
    colors: np.ndarray
    normals: np.ndarray
    visibility: np.ndarray
    depth_valid: np.ndarray
    camera_index: np.ndarray

    @property
    def num_points(self) -> int:
        return int(self.flows.shape[1])

    def take(self, index: np.ndarray) -> FusedScene:
        """The subset at `index` (int indices or a bool mask over points), in that order."""
        return FusedScene(
            flows=self.flows[:, index],
            colors=self.colors[index],
            normals=self.normals[index],
            visibility=self.visibility[:, index],
            depth_valid=self.depth_valid[index],
            camera_index=self.camera_index[index],
        )


def choose_cameras(
    cameras: tuple[CameraFlows, ...],
    num_cameras: int | None,
    rng: np.random.Generator | None,
    camera_names: list[str] | None = None,
) -> list[CameraFlows]:
    """Cameras to fuse, in stored order.

    camera_names: exactly these (ValueError for an unknown name); otherwise, with rng and
    num_cameras set, a random subset of min(num_cameras, V) views; otherwise every view.
    """
    if camera_names is not None:
        by_name = {c.name: c for c in cameras}
        unknown = [n for n in camera_names if n not in by_name]
        if unknown or not camera_names:
            raise ValueError(
                f"camera_names: unknown or empty {unknown or camera_names}; clip has {list(by_name)}"
            )
        return [c for c in cameras if c.name in set(camera_names)]
    if rng is None or num_cameras is None or num_cameras >= len(cameras):
        return list(cameras)
    if num_cameras < 1:
        raise ValueError(f"num_cameras: expected at least 1, got {num_cameras}")
    chosen = np.sort(rng.choice(len(cameras), size=num_cameras, replace=False))
    return [cameras[int(i)] for i in chosen]


def fuse_cameras(cameras: list[CameraFlows]) -> FusedScene:
    """Concatenate cameras' point flows into one scene; colors become floats in [0, 1]."""
    return FusedScene(
        flows=np.concatenate([c.flows for c in cameras], axis=1).astype(np.float32, copy=False),
        colors=np.concatenate([c.colors for c in cameras], axis=0).astype(np.float32) / 255.0,
        normals=np.concatenate([c.normals for c in cameras], axis=0).astype(np.float32, copy=False),
        visibility=np.concatenate([c.visibility for c in cameras], axis=1),
        depth_valid=np.concatenate([c.depth_valid for c in cameras], axis=0),
        camera_index=np.concatenate(
            [np.full(c.flows.shape[1], i, dtype=np.int64) for i, c in enumerate(cameras)]
        ),
    )


def resize_view(view: RGBDView, width: int, height: int) -> RGBDView:
    """The view resampled to width x height with matching intrinsics (pixel-centre aligned).

    RGB is resampled bilinearly with antialiasing; depth, its validity mask and segmentation by the
    nearest source pixel, so no depth is averaged across an object edge. Returns `view` itself when
    it already has that size.
    """
    intr = view.intrinsics
    if (intr.width, intr.height) == (width, height):
        return view
    if width <= 0 or height <= 0:
        raise ValueError(f"image_size: expected positive width and height, got {width}x{height}")
    rgb = torch.from_numpy(np.ascontiguousarray(view.rgb)).permute(2, 0, 1)[None].float()  # (1, 3, H, W)
    rgb = torch.nn.functional.interpolate(rgb, size=(height, width), mode="bilinear", antialias=True)
    rgb_out = rgb[0].permute(1, 2, 0).round().clamp(0, 255).to(torch.uint8).numpy()
    # nearest source pixel of each target pixel centre: src = (dst + 0.5) * scale - 0.5, rounded
    cols = np.clip(np.floor((np.arange(width) + 0.5) * intr.width / width), 0, intr.width - 1).astype(
        np.int64
    )
    rows = np.clip(np.floor((np.arange(height) + 0.5) * intr.height / height), 0, intr.height - 1).astype(
        np.int64
    )
    pick = np.ix_(rows, cols)
    return RGBDView(
        name=view.name,
        rgb=rgb_out,
        depth=np.ascontiguousarray(view.depth[pick]),
        intrinsics=intr.scaled(width, height),
        T_world_cam=view.T_world_cam,
        depth_valid=np.ascontiguousarray(view.depth_valid[pick]),
        segmentation=None if view.segmentation is None else np.ascontiguousarray(view.segmentation[pick]),
    )
