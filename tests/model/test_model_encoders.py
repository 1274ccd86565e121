"""2D scene encoders: token-centre alignment, depth-consistent view averaging, caching, real weights."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from tests.conftest import random_flow_clip

from pointworld.model.encoders import (
    ENCODER_DIMS,
    FeatureCache,
    FeatureLevel,
    SceneEncoder,
    build_encoder,
    fill_scene_features,
    point_features,
    sample_maps,
)
from pointworld.types import CameraIntrinsics, RGBDView

W, H = 64, 48


class CoordinateEncoder(SceneEncoder):
    """Test encoder whose two channels are each token's own (column, row) index, at stride 4."""

    name = "coords"
    dim = 2
    levels = (FeatureLevel(4, 0.0),)

    def feature_maps(self, rgb):
        v, _, h, w = rgb.shape
        rows, cols = torch.meshgrid(torch.arange((h + 3) // 4), torch.arange((w + 3) // 4), indexing="ij")
        return [torch.stack([cols, rows]).float()[None].expand(v, -1, -1, -1)]


def plane_view(name: str, shift_x: float = 0.0, seed: int = 0) -> RGBDView:
    """A camera at (shift_x, 0, 0) looking down +z at a wall 1 m away."""
    intr = CameraIntrinsics(fx=50.0, fy=50.0, cx=(W - 1) / 2, cy=(H - 1) / 2, width=W, height=H)
    T = np.eye(4)
    T[0, 3] = shift_x
    rgb = np.random.default_rng(seed).integers(0, 255, size=(H, W, 3), dtype=np.uint8)
    return RGBDView(name=name, rgb=rgb, depth=np.ones((H, W), np.float32), intrinsics=intr, T_world_cam=T)


def test_sampling_aligns_token_centres_with_pixel_centres():
    fmap = torch.arange(5.0)[None, None, None, :].expand(1, 1, 3, 5).contiguous()  # value = column token index
    uv = torch.tensor([[[0.0, 0.0], [8.0, 4.0], [10.0, 0.0], [16.0, 8.0]]])
    out = sample_maps([fmap], (FeatureLevel(4, 0.0),), uv)
    torch.testing.assert_close(out[0, :, 0], torch.tensor([0.0, 2.0, 2.5, 4.0]))
    # ViT patches of 16 px: patch j is centred at pixel 16 j + 7.5
    out = sample_maps([fmap], (FeatureLevel(16, 7.5),), torch.tensor([[[7.5, 7.5], [39.5, 7.5], [15.5, 7.5]]]))
    torch.testing.assert_close(out[0, :, 0], torch.tensor([0.0, 2.0, 0.5]))


def test_point_features_average_depth_consistent_views_only():
    views = (plane_view("a"), plane_view("b", shift_x=0.1))
    enc = CoordinateEncoder(image_size=(W, H))
    # a point on the wall seen by both views, one only view a sees, one hidden behind the wall
    pts = np.array([[0.05, 0.0, 1.0], [-0.6, 0.0, 1.0], [0.0, 0.0, 1.5]])
    maps = enc.feature_maps(torch.zeros(2, 3, H, W))
    feats = point_features(pts, views, maps, enc, depth_tolerance=0.005)
    u_a = 50 * pts[:, 0] / pts[:, 2] + (W - 1) / 2
    u_b = 50 * (pts[:, 0] - 0.1) / pts[:, 2] + (W - 1) / 2
    v = (H - 1) / 2
    np.testing.assert_allclose(feats[0], [(u_a[0] + u_b[0]) / 8, v / 4], rtol=1e-5)
    assert u_b[1] < -0.5  # outside view b
    np.testing.assert_allclose(feats[1], [u_a[1] / 4, v / 4], rtol=1e-5)
    np.testing.assert_array_equal(feats[2], [0.0, 0.0])  # occluded everywhere: no feature


def clip_with_views(rng):
    clip = random_flow_clip(rng, num_points=40, num_robot=5)
    src = np.stack([rng.uniform(-0.3, 0.3, 40), rng.uniform(-0.2, 0.2, 40), np.ones(40)], 1).astype(np.float32)
    scene = dataclasses.replace(clip.scene, source_points=src)
    return dataclasses.replace(clip, scene=scene, views=(plane_view("a"), plane_view("b", 0.1, seed=1)))


def test_fill_scene_features_caches_maps_per_clip(tmp_path, rng):
    clip = clip_with_views(rng)
    enc = CoordinateEncoder(image_size=(W, H))
    cache = FeatureCache(tmp_path)
    first = fill_scene_features(clip, enc, cache)
    assert first.scene.features.shape == (40, 2) and np.abs(first.scene.features).sum() > 0
    assert (tmp_path / "coords" / f"{clip.clip_id}.safetensors").is_file()

    def boom(rgb):
        raise AssertionError("encoder ran although the cache holds this clip")

    enc.feature_maps = boom
    second = fill_scene_features(clip, enc, cache)
    np.testing.assert_array_equal(first.scene.features, second.scene.features)
    # a clip with other views is a cache miss (the encoder must run)
    other = dataclasses.replace(clip, views=clip.views[:1])
    with pytest.raises(AssertionError, match="encoder ran"):
        fill_scene_features(other, enc, cache)


def test_fill_scene_features_needs_views_and_world_points(rng):
    clip = random_flow_clip(rng, num_points=10, num_robot=3)
    enc = CoordinateEncoder(image_size=(W, H))
    with pytest.raises(ValueError, match="views"):
        fill_scene_features(clip, enc)
    with pytest.raises(ValueError, match="source_points"):
        fill_scene_features(dataclasses.replace(clip, views=(plane_view("a"),)), enc)


def test_efficientnet_lite0_real_weights_multi_level(rng):
    enc = build_encoder("efficientnet_lite0", image_size=(W, H))
    assert enc.dim == ENCODER_DIMS["efficientnet_lite0"] == 496
    assert not any(p.requires_grad for p in enc.net.parameters())  # frozen
    maps = enc.feature_maps(torch.rand(2, 3, H, W))
    assert [tuple(m.shape) for m in maps] == [(2, 24, 12, 16), (2, 40, 6, 8), (2, 112, 3, 4), (2, 320, 2, 2)]
    clip = fill_scene_features(clip_with_views(rng), enc)
    feats = clip.scene.features
    assert feats.shape == (40, 496) and np.isfinite(feats).all()
    # the two views show different images: points they both see get different features per image content
    assert np.abs(feats).mean() > 1e-3 and np.unique(feats[:, :24], axis=0).shape[0] > 10


def test_dinov3_errors_name_the_weights_and_the_package(tmp_path):
    with pytest.raises(ValueError, match="local DINOv3"):
        build_encoder("dinov3", weights_path=str(tmp_path / "missing"))
    try:
        import transformers  # noqa: F401
    except ImportError:
        with pytest.raises(ValueError, match="pip install transformers"):
            build_encoder("dinov3", weights_path=str(tmp_path))
    with pytest.raises(ValueError, match="encoder"):
        build_encoder("clip")
    assert build_encoder("none") is None


def test_efficientnet_lite0_recognises_a_real_photo():
    """The wheel's ImageNet weights, our architecture and preprocessing: Grace Hopper -> 'military uniform'."""
    import torch.nn.functional as F
    from matplotlib import cbook
    from matplotlib import image as mpimg

    from pointworld.model.efficientnet_lite import BN_EPS, load_pretrained, weights_path

    with cbook.get_sample_data("grace_hopper.jpg") as f:
        img = np.asarray(mpimg.imread(f, format="jpg"))
    x = torch.from_numpy(img.copy()).permute(2, 0, 1).float()[None] / 255.0
    x = F.interpolate(x, size=(224, 224), mode="bilinear", align_corners=False)
    state = torch.load(weights_path(), map_location="cpu", weights_only=True)
    with torch.no_grad():
        top = load_pretrained()(x)[-1]  # (1, 320, 7, 7)
        h = F.conv2d(top, state["_conv_head.weight"])
        h = F.batch_norm(h, state["_bn1.running_mean"], state["_bn1.running_var"], state["_bn1.weight"],
                         state["_bn1.bias"], False, 0.0, BN_EPS)  # fmt: skip
        logits = F.relu6(h).mean((2, 3)) @ state["_fc.weight"].T + state["_fc.bias"]
    assert int(logits.argmax()) == 652  # ImageNet class 652: military uniform
