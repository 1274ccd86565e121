"""2D features of scene points, as the release samples them from DINOv3 patch tokens.

Per view: points go world -> camera by the view's extrinsic (it maps world to camera, OpenCV axes) and
to pixels by its intrinsic. A view contributes to a point when the pixel lies inside the image, the point
is in front of the camera, its depth agrees with the bilinearly sampled depth image within
[-threshold/2, +threshold] (deeper points are allowed the larger margin), and the pixel lies inside the
part of the image the patch grid covers. The feature is the bilinear sample of the patch-token grid with
token centres at (i + 0.5) * patch pixels (clamped to the first/last centre), averaged over the views
that see the point; points no view sees get zeros.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def normalise_images(rgb: torch.Tensor) -> torch.Tensor:
    """(V, H, W, 3) uint8 RGB -> (V, 3, H, W) float32 ImageNet-normalised."""
    x = rgb.permute(0, 3, 1, 2).float() / 255.0
    mean = torch.tensor(IMAGENET_MEAN, device=x.device).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, device=x.device).view(1, 3, 1, 1)
    return (x - mean) / std


def project(points: torch.Tensor, intrinsic: torch.Tensor, extrinsic: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """points (N, 3) world; intrinsic (V, 3, 3); extrinsic (V, 4, 4) world->camera.

    Returns pixels (V, N, 2), depth (V, N) (0 where undefined) and valid_z (V, N).
    """
    homo = torch.cat([points, points.new_ones(points.shape[0], 1)], dim=1)  # (N, 4)
    cam = (extrinsic.float() @ homo.T.float()).transpose(1, 2)[..., :3]  # (V, N, 3)
    pix = (intrinsic.float() @ cam.transpose(1, 2)).transpose(1, 2)  # (V, N, 3)
    z = pix[..., 2:3]
    valid_z = torch.isfinite(z) & (z.abs() > 1e-6)
    pixels = pix[..., :2] / torch.where(valid_z, z, torch.ones_like(z))
    depth = torch.where(valid_z, z, torch.zeros_like(z)).squeeze(-1)
    return pixels, depth, valid_z.squeeze(-1)


def visible_in_views(pixels: torch.Tensor, depth: torch.Tensor, valid_z: torch.Tensor, depth_images: torch.Tensor,
                     threshold: float) -> torch.Tensor:  # fmt: skip
    """(V, N) bool: inside the image, in front, and consistent with depth_images (V, H, W) metres."""
    v, n, _ = pixels.shape
    h, w = depth_images.shape[1:]
    inside = (pixels[..., 0] >= 0) & (pixels[..., 0] < w) & (pixels[..., 1] >= 0) & (pixels[..., 1] < h)
    inside = inside & (depth > 0) & valid_z
    grid = torch.stack([2 * pixels[..., 0] / (w - 1) - 1, 2 * pixels[..., 1] / (h - 1) - 1], dim=-1)
    sampled = F.grid_sample(depth_images[:, None].float(), grid.view(v, n, 1, 2), mode="bilinear",
                            padding_mode="zeros", align_corners=True).view(v, n)  # fmt: skip
    consistent = (depth <= sampled + threshold) & (depth >= sampled - 0.5 * threshold)
    return inside & consistent


def sample_patch_tokens(tokens: torch.Tensor, pixels: torch.Tensor, valid: torch.Tensor, patch: int) -> torch.Tensor:
    """tokens (V, h, w, D); pixels (V, N, 2); valid (V, N) -> (V, N, D) sampled, zero where not valid."""
    v, ph, pw, _ = tokens.shape
    n = pixels.shape[1]
    w_eff, h_eff = float(pw * patch), float(ph * patch)
    u = (pixels[..., 0].clamp(0.0, max(w_eff - 1.0, 0.0)) / patch - 0.5).clamp(0.0, max(pw - 1.0, 0.0))
    r = (pixels[..., 1].clamp(0.0, max(h_eff - 1.0, 0.0)) / patch - 0.5).clamp(0.0, max(ph - 1.0, 0.0))
    grid = torch.stack([2.0 * u / max(pw - 1, 1) - 1.0, 2.0 * r / max(ph - 1, 1) - 1.0], dim=-1).view(v, n, 1, 2)
    grid = torch.nan_to_num(grid.float(), nan=2.0, posinf=2.0, neginf=-2.0)
    grid = torch.where(valid.view(v, n, 1, 1), grid, torch.full_like(grid, 2.0))  # out of range -> zeros
    out = F.grid_sample(tokens.permute(0, 3, 1, 2), grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    return out.view(v, -1, n).transpose(1, 2) * valid[..., None]


def point_image_features(
    points: torch.Tensor, tokens: torch.Tensor, depth_images: torch.Tensor, intrinsic: torch.Tensor,
    extrinsic: torch.Tensor, patch: int, threshold: float, view_exists: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:  # fmt: skip
    """Camera-averaged token features (N, D) of points (N, 3) and whether any view gave one (N,).

    tokens: (V, h, w, D) patch tokens of the V views; depth_images: (V, H, W) metres.
    """
    pixels, depth, valid_z = project(points, intrinsic, extrinsic)
    visible = visible_in_views(pixels, depth, valid_z, depth_images, threshold)
    if view_exists is not None:
        visible = visible & view_exists[:, None]
    ph, pw = tokens.shape[1:3]
    in_tokens = (pixels[..., 0] >= 0) & (pixels[..., 0] < pw * patch) & (pixels[..., 1] >= 0)
    valid = visible & in_tokens & (pixels[..., 1] < ph * patch)
    feats = sample_patch_tokens(tokens, pixels, valid, patch).sum(0)  # (N, D)
    count = valid.sum(0).clamp_min(1)[:, None]
    return feats / count, valid.any(0)
