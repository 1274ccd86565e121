"""Adapters for the paper's GPU models: FoundationStereo (depth), VGGT (pose initialisation), CoTracker3 (tracks).

None of them ships on PyPI with weights, so each adapter wraps a torch module with the upstream call
interface and loads it from a local path when the user has the package and the checkpoint:

    FoundationStereo  module(left, right) with (B, 3, H, W) float 0..255 images -> disparity (B, 1, H, W)
                      (upstream: `core.foundation_stereo.FoundationStereo(args)` from a clone of
                      NVlabs/FoundationStereo, checkpoint `model_best_bp2.pth` with `cfg.yaml` beside it;
                      its forward is called with iters / test_mode keywords, passed through `forward_kwargs`)
    VGGT              module(images) with (S, 3, H, W) float 0..1 -> dict with "pose_enc" (1, S, 9)
                      (upstream: `vggt.models.vggt.VGGT`, weights `model.pt`; poses decoded by
                      `vggt.utils.pose_enc.pose_encoding_to_extri_intri` into (S, 3, 4) world -> camera
                      extrinsics whose world is the first camera)
    CoTracker3        module(video, queries) with video (B, T, 3, H, W) float 0..255 and queries (B, N, 3)
                      [t, x, y] -> tracks (B, T, N, 2), visibility (B, T, N)
                      (upstream: `cotracker.predictor.CoTrackerPredictor(checkpoint=...)`, `scaled_offline.pth`)

Each `from_pretrained(path)` checks the path and the package and raises ValueError naming what is missing;
the wrappers themselves (argument checks, tensor layout in and out) work with any module of the same
interface, which is how the tests check them.
"""

from __future__ import annotations

import importlib
import sys
from pathlib import Path

import numpy as np
import torch

from pointworld.annotate.depth import disparity_to_depth
from pointworld.annotate.tracking import Tracks
from pointworld.types import CameraIntrinsics


def _require(module: str, what: str, install: str):
    try:
        return importlib.import_module(module)
    except ImportError:
        raise ValueError(f"{what}: python module {module!r} is not importable; {install}") from None


def _require_file(path: str | Path, what: str) -> Path:
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"{what}: weights file {p} does not exist; download the checkpoint and pass its path")
    return p


def _load_state(path: Path) -> dict:
    state = torch.load(path, map_location="cpu", weights_only=True)
    return state.get("model", state) if isinstance(state, dict) else state


# ----------------------------------------------------------------------------------------------
# FoundationStereo


class FoundationStereoDepth:
    """Stereo depth through a FoundationStereo-like module; same outputs as annotate.depth.stereo_depth."""

    def __init__(self, module: torch.nn.Module, device: str = "cpu", forward_kwargs: dict | None = None):
        self.module = module.to(device).eval()
        self.device = device
        self.forward_kwargs = dict(forward_kwargs or {})

    @classmethod
    def from_pretrained(cls, checkpoint: str | Path, repo: str | Path, device: str = "cuda") -> FoundationStereoDepth:
        """checkpoint: model_best_bp2.pth (cfg.yaml beside it); repo: a clone of NVlabs/FoundationStereo."""
        ckpt = _require_file(checkpoint, "FoundationStereo")
        repo = Path(repo)
        if not (repo / "core" / "foundation_stereo.py").is_file():
            raise ValueError(f"FoundationStereo: {repo} is not a clone of NVlabs/FoundationStereo "
                             "(core/foundation_stereo.py missing)")
        cfg_path = ckpt.parent / "cfg.yaml"
        if not cfg_path.is_file():
            raise ValueError(f"FoundationStereo: {cfg_path} missing (it ships beside the checkpoint)")
        yaml = _require("yaml", "FoundationStereo", "pip install pyyaml")
        omegaconf = _require("omegaconf", "FoundationStereo", "pip install omegaconf")
        sys.path.insert(0, str(repo))
        fs = _require("core.foundation_stereo", "FoundationStereo", f"check the clone at {repo}")
        args = omegaconf.OmegaConf.create(yaml.safe_load(cfg_path.read_text()))
        model = fs.FoundationStereo(args)
        model.load_state_dict(_load_state(ckpt))
        return cls(model, device, dict(iters=32, test_mode=True))

    @torch.no_grad()
    def disparity(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        """(H, W, 3) uint8 pair -> (H, W) float32 disparity (pixels)."""
        if left.shape != right.shape or left.ndim != 3 or left.shape[2] != 3:
            raise ValueError(f"left/right: expected two (H, W, 3) images of one size, got {left.shape}, {right.shape}")

        def t(img):
            return torch.as_tensor(np.ascontiguousarray(img), dtype=torch.float32, device=self.device).permute(
                2, 0, 1)[None]

        out = self.module(t(left), t(right), **self.forward_kwargs)
        out = out[-1] if isinstance(out, (list, tuple)) else out
        if out.shape[-2:] != left.shape[:2]:
            raise ValueError(f"FoundationStereo: module returned {tuple(out.shape)}, expected (1, 1, "
                             f"{left.shape[0]}, {left.shape[1]})")
        return out.reshape(left.shape[:2]).float().cpu().numpy()

    def depth(self, left: np.ndarray, right: np.ndarray, intrinsics: CameraIntrinsics,
              baseline: float) -> tuple[np.ndarray, np.ndarray]:
        """Metric depth (H, W) clamped to [0, 4] m and its validity, as stereo_depth."""
        return disparity_to_depth(self.disparity(left, right), intrinsics, baseline)


# ----------------------------------------------------------------------------------------------
# VGGT


class VGGTPoses:
    """Camera poses from a VGGT-like module, as (S, 4, 4) camera -> first-camera (E0) transforms."""

    def __init__(self, module: torch.nn.Module, decode, device: str = "cpu"):
        self.module = module.to(device).eval()
        self.decode = decode  # pose_enc (1, S, 9), image size (H, W) -> extrinsics (1, S, 3, 4) world->camera
        self.device = device

    @classmethod
    def from_pretrained(cls, weights: str | Path, device: str = "cuda") -> VGGTPoses:
        """weights: VGGT's model.pt; needs the `vggt` package (github.com/facebookresearch/vggt)."""
        path = _require_file(weights, "VGGT")
        models = _require("vggt.models.vggt", "VGGT", "pip install the vggt package from its repository")
        pose = _require("vggt.utils.pose_enc", "VGGT", "pip install the vggt package from its repository")
        model = models.VGGT()
        model.load_state_dict(_load_state(path))

        def decode(enc, hw):
            return pose.pose_encoding_to_extri_intri(enc, hw)[0]

        return cls(model, decode, device)

    @torch.no_grad()
    def camera_to_reference(self, images: np.ndarray) -> np.ndarray:
        """images (S, H, W, 3) uint8 (first = reference camera) -> (S, 4, 4) float64 T_E0_cam."""
        if images.ndim != 4 or images.shape[-1] != 3 or len(images) < 2:
            raise ValueError(f"images: expected (S >= 2, H, W, 3), got {images.shape}")
        x = torch.as_tensor(images, dtype=torch.float32, device=self.device).permute(0, 3, 1, 2) / 255.0
        out = self.module(x)
        extr = self.decode(out["pose_enc"], x.shape[-2:]).reshape(-1, 3, 4).double().cpu().numpy()
        if extr.shape[0] != len(images):
            raise ValueError(f"VGGT: decoded {extr.shape[0]} poses for {len(images)} images")
        T = np.tile(np.eye(4), (len(images), 1, 1))
        T[:, :3, :4] = extr  # world (E0) -> camera
        return np.linalg.inv(T)


def metric_scale(T_ref_wrist: np.ndarray, T_base_wrist: np.ndarray) -> float:
    """Least-squares scale mapping an up-to-scale wrist trajectory (F, 4, 4) onto the metric FK one (F, 4, 4),
    from the displacements between consecutive frames (rotation-invariant: lengths only)."""
    a = np.linalg.norm(np.diff(T_ref_wrist[:, :3, 3], axis=0), axis=-1)
    b = np.linalg.norm(np.diff(T_base_wrist[:, :3, 3], axis=0), axis=-1)
    if (a * a).sum() <= 0:
        raise ValueError("T_ref_wrist: the wrist camera does not move; its scale cannot be recovered")
    return float((a * b).sum() / (a * a).sum())


# ----------------------------------------------------------------------------------------------
# CoTracker3


class CoTrackerTracks:
    """Dense 2D tracks with visibility from a CoTracker3-like module (drop-in for tracking.track_lk)."""

    def __init__(self, module: torch.nn.Module, device: str = "cpu"):
        self.module = module.to(device).eval()
        self.device = device

    @classmethod
    def from_pretrained(cls, checkpoint: str | Path, device: str = "cuda") -> CoTrackerTracks:
        """checkpoint: scaled_offline.pth; needs the `cotracker` package (github.com/facebookresearch/co-tracker)."""
        path = _require_file(checkpoint, "CoTracker3")
        pred = _require("cotracker.predictor", "CoTracker3", "pip install the cotracker package from its repository")
        return cls(pred.CoTrackerPredictor(checkpoint=str(path)), device)

    @torch.no_grad()
    def track(self, rgb: np.ndarray, query: np.ndarray, allowed: np.ndarray | None = None) -> Tracks:
        """rgb (T, H, W, 3) uint8; query (N, 2) (row, col) first-frame pixels; allowed (T, H, W) optional mask
        (a point on a disallowed pixel, e.g. the robot, is invisible there)."""
        if rgb.ndim != 4 or rgb.shape[-1] != 3:
            raise ValueError(f"rgb: expected (T, H, W, 3), got {rgb.shape}")
        query = np.asarray(query, dtype=np.int64)
        if query.ndim != 2 or query.shape[1] != 2:
            raise ValueError(f"query: expected (N, 2) (row, col), got {query.shape}")
        video = torch.as_tensor(rgb, dtype=torch.float32, device=self.device).permute(0, 3, 1, 2)[None]
        q = torch.zeros(1, len(query), 3, device=self.device)
        q[0, :, 1] = torch.as_tensor(query[:, 1], dtype=torch.float32)  # x = column
        q[0, :, 2] = torch.as_tensor(query[:, 0], dtype=torch.float32)  # y = row
        tracks, vis = self.module(video, queries=q)
        T, N = rgb.shape[0], len(query)
        if tuple(tracks.shape) != (1, T, N, 2) or tuple(vis.shape[:3]) != (1, T, N):
            raise ValueError(f"CoTracker3: module returned tracks {tuple(tracks.shape)} and visibility "
                             f"{tuple(vis.shape)}, expected (1, {T}, {N}, 2) and (1, {T}, {N})")
        uv = tracks[0].float().cpu().numpy()
        visible = (vis[0].reshape(T, N) > 0.5).cpu().numpy()
        H, W = rgb.shape[1:3]
        col, row = np.rint(uv[..., 0]).astype(int), np.rint(uv[..., 1]).astype(int)
        inside = (col >= 0) & (col < W) & (row >= 0) & (row < H)
        visible &= inside
        if allowed is not None:
            visible[inside] &= allowed[np.nonzero(inside)[0], row[inside], col[inside]]
        visible[0] = True
        return Tracks(uv.astype(np.float32), visible, query)
