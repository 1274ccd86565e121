"""Planning with a converted release checkpoint: the released model as a Dynamics callable.

The released model reads the captured views (DINOv3 features of each scene point), so this dynamics is
built with the views the scene came from. The ViT runs once per captured scene (the features of its points
are cached and carried over to later windows, as ChunkedDynamics carries colours and normals); each
candidate is then one forward of the backbone, centred as the release centres a clip (mean of the window's
first-frame scene and robot points), because the release's grid origin is batch-wide and batching
candidates would change their results.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from pointworld.model.official.features import robot_features, scene_features
from pointworld.model.official.image_features import point_image_features
from pointworld.model.official.model import OfficialInputs, OfficialPointWorld
from pointworld.plan.candidates import CandidateFlows
from pointworld.plan.dynamics import ChunkedDynamics, WindowFn
from pointworld.types import RGBDView, SceneState


def _view_tensors(views: Sequence[RGBDView]) -> dict[str, torch.Tensor]:
    if not views:
        raise ValueError("views: the released model needs the RGB-D views the scene was captured from")
    return {
        "rgb": torch.from_numpy(np.stack([v.rgb for v in views])),
        "depth": torch.from_numpy(np.stack([v.depth for v in views]).astype(np.float32)),
        "intrinsic": torch.from_numpy(np.stack([v.intrinsics.K for v in views]).astype(np.float32)),
        "extrinsic": torch.from_numpy(np.stack([np.linalg.inv(v.T_world_cam) for v in views]).astype(np.float32)),
    }


def official_window_fn(model: OfficialPointWorld, views: Sequence[RGBDView], domain: str | None = None) -> WindowFn:
    """WindowFn of the released model (horizon model.cfg.horizon) for scenes captured by `views`.

    Scene points must be in the views' world frame (scene.source_points when given, else scene.points).
    """
    cams = _view_tensors(views)
    domain = domain or model.real_domain
    cache: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}

    def image_features(scene: SceneState) -> tuple[torch.Tensor, torch.Tensor]:
        if id(scene) not in cache:
            world = scene.source_points if scene.source_points is not None else scene.points
            tokens = model.image_tokens(cams["rgb"])
            cache.clear()
            cache[id(scene)] = point_image_features(torch.as_tensor(world, dtype=torch.float32), tokens, cams["depth"],
                                                    cams["intrinsic"], cams["extrinsic"], model.cfg.vit_patch_size,
                                                    model.cfg.depth_threshold)  # fmt: skip
        return cache[id(scene)]

    @torch.no_grad()
    def window(points: torch.Tensor, scene: SceneState, flows: CandidateFlows) -> torch.Tensor:
        K, N, _ = points.shape
        T = flows.positions.shape[1]
        if T != model.cfg.frames:
            raise ValueError(f"flows: the released model takes H + 1 = {model.cfg.frames} frames, got {T}")
        feats = image_features(scene)
        colors = torch.as_tensor(scene.colors, dtype=torch.float32)
        normals = torch.as_tensor(scene.normals, dtype=torch.float32)
        out = []
        for k in range(K):
            robot = flows.positions[k].float()  # (T, R, 3)
            centre = torch.cat([points[k], robot[0]]).double().mean(0).float()
            x0, robot = points[k] - centre, robot - centre
            opened = (flows.openness[k] > 0.5).float()  # the release's gripper-open flag per frame
            x = OfficialInputs(
                scene_coord0=x0, scene_features=scene_features(x0, colors, normals, opened, robot),
                scene_exists=torch.ones(N, dtype=torch.bool), robot_flows=robot,
                robot_features=robot_features(robot, flows.normals[k].float(), opened),
                robot_exists=torch.ones(robot.shape[:2], dtype=torch.bool), domain=domain, **cams,
            )  # fmt: skip
            out.append(model(x, image_features=feats)["scene_flows"][1:] + centre)  # (H, N, 3)
        return torch.stack(out)  # (K, H, N, 3)

    return window


def official_dynamics(model: OfficialPointWorld, views: Sequence[RGBDView], batch_size: int = 8) -> ChunkedDynamics:
    """The released model chained over windows of its horizon (see ChunkedDynamics)."""
    return ChunkedDynamics(official_window_fn(model, views), model.cfg.horizon, batch_size, name="official")
