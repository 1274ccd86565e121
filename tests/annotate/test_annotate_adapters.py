"""Adapters for FoundationStereo, VGGT and CoTracker3: error paths and tensor plumbing with stand-ins."""

import numpy as np
import pytest
import torch

from pointworld.annotate.adapters import CoTrackerTracks, FoundationStereoDepth, VGGTPoses, metric_scale
from pointworld.types import CameraIntrinsics


class ConstantDisparity(torch.nn.Module):
    """FoundationStereo's interface: (B, 3, H, W) pair -> (B, 1, H, W) disparity."""

    def forward(self, left, right, iters=1, test_mode=False):
        assert left.shape == right.shape and left.shape[1] == 3 and left.max() > 1.0  # 0..255 images
        return torch.full((left.shape[0], 1, *left.shape[2:]), 12.0)


def test_foundation_stereo_plumbing_and_depth():
    adapter = FoundationStereoDepth(ConstantDisparity(), forward_kwargs=dict(iters=4, test_mode=True))
    img = np.random.default_rng(0).integers(0, 256, (20, 30, 3), dtype=np.uint8)
    intr = CameraIntrinsics(60.0, 60.0, 14.5, 9.5, 30, 20)
    depth, valid = adapter.depth(img, img, intr, 0.12)
    assert valid.all() and np.allclose(depth, 60.0 * 0.12 / 12.0)
    with pytest.raises(ValueError, match="left/right"):
        adapter.disparity(img, img[:10])


def test_missing_weights_and_packages_name_what_is_missing(tmp_path):
    with pytest.raises(ValueError, match="FoundationStereo: weights file .* does not exist"):
        FoundationStereoDepth.from_pretrained(tmp_path / "model_best_bp2.pth", tmp_path)
    ckpt = tmp_path / "model_best_bp2.pth"
    ckpt.write_bytes(b"x")
    with pytest.raises(ValueError, match="not a clone of NVlabs/FoundationStereo"):
        FoundationStereoDepth.from_pretrained(ckpt, tmp_path)
    with pytest.raises(ValueError, match="VGGT: weights file"):
        VGGTPoses.from_pretrained(tmp_path / "model.pt")
    (tmp_path / "model.pt").write_bytes(b"x")
    with pytest.raises(ValueError, match="module 'vggt.models.vggt' is not importable"):
        VGGTPoses.from_pretrained(tmp_path / "model.pt")
    (tmp_path / "scaled_offline.pth").write_bytes(b"x")
    with pytest.raises(ValueError, match="module 'cotracker.predictor' is not importable"):
        CoTrackerTracks.from_pretrained(tmp_path / "scaled_offline.pth")


class ShiftTracker(torch.nn.Module):
    """CoTracker3's interface: every query moves +2 px in x per frame; invisible in the last frame."""

    def forward(self, video, queries):
        B, T = video.shape[:2]
        xy = queries[:, None, :, 1:].repeat(1, T, 1, 1)
        xy[..., 0] += 2.0 * torch.arange(T)[None, :, None]
        vis = torch.ones(B, T, queries.shape[1])
        vis[:, -1] = 0
        return xy, vis


def test_cotracker_plumbing_and_masks():
    rgb = np.zeros((3, 10, 20, 3), np.uint8)
    query = np.array([[2, 3], [5, 18]])  # (row, col)
    allowed = np.ones((3, 10, 20), bool)
    allowed[1, 2, 5] = False
    tr = CoTrackerTracks(ShiftTracker()).track(rgb, query, allowed)
    np.testing.assert_allclose(tr.uv[:, 0], [[3, 2], [5, 2], [7, 2]])
    assert tr.visible[:, 0].tolist() == [True, False, False]  # masked at 1, tracker says occluded at 2
    assert tr.visible[:, 1].tolist() == [True, False, False]  # leaves the image at frame 1 (col 18 -> 20)
    with pytest.raises(ValueError, match="query"):
        CoTrackerTracks(ShiftTracker()).track(rgb, np.zeros(3))


class FixedPoses(torch.nn.Module):
    def forward(self, images):
        assert images.max() <= 1.0
        return {"pose_enc": torch.zeros(1, images.shape[0], 9)}


def test_vggt_plumbing_and_metric_scale():
    E = np.tile(np.eye(4), (2, 1, 1))
    E[1, :3, 3] = [0.5, 0.0, 0.0]  # world -> camera of the second view

    def decode(enc, hw):
        return torch.as_tensor(E[None, :, :3, :4])

    T = VGGTPoses(FixedPoses(), decode).camera_to_reference(np.zeros((2, 8, 8, 3), np.uint8))
    np.testing.assert_allclose(T[1, :3, 3], [-0.5, 0.0, 0.0])  # camera -> reference
    a = np.tile(np.eye(4), (3, 1, 1))
    a[:, 0, 3] = [0.0, 1.0, 3.0]
    b = a.copy()
    b[:, 0, 3] *= 0.25
    assert metric_scale(a, b) == pytest.approx(0.25)
