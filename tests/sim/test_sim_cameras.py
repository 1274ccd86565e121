"""The MuJoCo camera model: OpenCV intrinsics/extrinsics and z-depth agree with what the renderer draws."""

from __future__ import annotations

import mujoco
import numpy as np

from pointworld.geometry.cameras import unproject_depth
from pointworld.sim.cameras import SceneRenderer, camera_extrinsics, camera_intrinsics
from pointworld.sim.scene import IMAGE_HEIGHT, IMAGE_WIDTH, add_table, base_spec, finish_scene

RADIUS = 0.03
# Spheres spread over the workspace so that they land near the image borders of some camera, where a wrong
# principal point, focal length or ray-length depth would shift back-projected points the most.
CENTRES = [(0.0, 0.0, 0.1), (0.25, 0.3, 0.15), (-0.2, -0.35, 0.2), (0.3, -0.3, 0.25)]


def test_back_projected_sphere_pixels_lie_on_the_spheres():
    rng = np.random.default_rng(1)
    spec = base_spec()
    add_table(spec, rng)
    for i, c in enumerate(CENTRES):
        spec.worldbody.add_body(name=f"s{i}", pos=list(c)).add_geom(
            name=f"s{i}", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[RADIUS, 0, 0], rgba=[1, 0, 0, 1])
    scene = finish_scene(spec, [], "negative", rng)
    m, d = scene.model, scene.data
    renderer = SceneRenderer(m, IMAGE_WIDTH, IMAGE_HEIGHT)
    try:
        seen = 0
        for cam in scene.cameras:
            K = camera_intrinsics(m, cam, IMAGE_WIDTH, IMAGE_HEIGHT)
            fovy = np.deg2rad(m.cam_fovy[m.camera(cam).id])
            assert (K.width, K.height) == (320, 180) and K.fx == K.fy
            np.testing.assert_allclose(2 * np.arctan(0.5 * K.height / K.fy), fovy)
            T = camera_extrinsics(d, cam)
            np.testing.assert_allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-9)
            assert np.linalg.det(T[:3, :3]) > 0
            view = renderer.view(d, cam)
            P = unproject_depth(view.depth, K, T)  # (H, W, 3)
            for i, c in enumerate(CENTRES):
                on = (view.obj_type == int(mujoco.mjtObj.mjOBJ_GEOM)) & (view.obj_id == m.geom(f"s{i}").id)
                if on.sum() < 30:
                    continue
                seen += 1
                # The rendered sphere is a tessellation slightly inside the true one: < 0.5 mm off.
                err = np.abs(np.linalg.norm(P[on] - np.asarray(c), axis=-1) - RADIUS)
                assert err.max() < 0.001, (cam, i, err.max())
            # Nothing rendered -> depth 0, in the frame-0 view and in the later frames' depth-only renders.
            sky = view.obj_id < 0
            assert sky.any() and (view.depth[sky] == 0).all() and (view.depth[~sky] > 0).all()
            assert (renderer.depth(d, cam)[sky] == 0).all()
        assert seen >= 8
    finally:
        renderer.close()
