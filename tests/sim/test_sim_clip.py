"""Ground-truth flows of simulated clips in tiny hand-built scenes (rendered headless)."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from pointworld.geometry.cameras import nearest_pixel, project_points
from pointworld.robots import assets, get_embodiment
from pointworld.sim import gripper as G
from pointworld.sim import objects
from pointworld.sim.cameras import SceneRenderer
from pointworld.sim.clip import ClipConfig, camera_flows, indicators_from_recording, sees_objects
from pointworld.sim.filtering import equation_1, reject_reason
from pointworld.sim.flows import flex_surface_triangles
from pointworld.sim.record import NUM_FRAMES, simulate
from pointworld.sim.scene import GRIPPER_PREFIX, IMAGE_HEIGHT, IMAGE_WIDTH, add_table, base_spec, finish_scene
from pointworld.sim.scripts import Plan, Waypoint
from pointworld.types import CameraFlows

CFG = ClipConfig(pixel_stride=2)


def _plan(behaviour, points, quat, openness):
    """Waypoints [(t, tcp)] with a fixed orientation; openness per waypoint."""
    return Plan(behaviour, [Waypoint(t, np.asarray(p, float), quat, o) for (t, p), o in zip(points, openness)])


def _run(scene, plan):
    renderer = SceneRenderer(scene.model, IMAGE_WIDTH, IMAGE_HEIGHT)
    try:
        rec = simulate(scene, plan, renderer)
    finally:
        renderer.close()
    cams = [camera_flows(scene, rec, i, CFG) for i in range(len(scene.cameras))]
    return rec, cams


def _pixel_keys(cam):
    """Segmentation id under each point's t = 0 projection (points are pixel centres at t = 0)."""
    uv, _ = project_points(cam.flows[0], cam.view.intrinsics, cam.view.T_world_cam)
    col, row = nearest_pixel(uv, cam.view.intrinsics)
    return cam.view.segmentation[row, col]


def _box_sdf(q, half):
    d = np.abs(q) - half
    return np.linalg.norm(np.maximum(d, 0), axis=-1) + np.minimum(d.max(-1), 0)


def _box_scene(seed, xy, yaw, category):
    """A table with one box (body and ObjectInfo named 'box') at table position `xy`, three cameras, gripper."""
    rng = np.random.default_rng(seed)
    spec = base_spec()
    add_table(spec, rng)
    box = objects.add_rigid(spec, "box", "box", np.asarray(xy, float), 0.0, yaw, rng)
    return finish_scene(spec, [box], category, rng), box


@pytest.fixture(scope="module")
def pushed_box():
    scene, box = _box_scene(7, [0.0, 0.0], 0.3, "rigid")
    z = 0.012 + 0.022  # fingertips 1.2 cm above the table
    quat = G.top_down_quat(0.0)
    plan = _plan("push", [(-0.2, [-0.13, 0.01, z]), (0.0, [-0.13, 0.01, z]), (0.9, [0.06, 0.01, z])], quat,
                 [0.0, 0.0, 0.0])
    rec, cams = _run(scene, plan)
    return scene, box, rec, cams


def test_rigid_points_stay_on_the_box_surface(pushed_box):
    scene, box, rec, cams = pushed_box
    b = scene.model.body("box").id
    half = np.array(box.extra["geom_sizes"][0])
    assert np.linalg.norm(rec.body_pos[-1, b] - rec.body_pos[0, b]) > 0.03  # the push moved the box
    n_box = 0
    for cam in cams:
        on_box = _pixel_keys(cam) == b
        n_box += on_box.sum()
        for t in range(NUM_FRAMES):
            # Box frame at t from the recorded pose: q = Rᵀ (x - o).
            q = (cam.flows[t, on_box] - rec.body_pos[t, b]) @ rec.body_mat[t, b]
            assert np.abs(_box_sdf(q, half)).max() < 0.002
        assert cam.visibility[0, on_box].mean() > 0.95
    assert n_box > 100


def test_robot_points_never_enter_the_scene_cloud(pushed_box):
    scene, _, _, cams = pushed_box
    for cam in cams:
        keys = _pixel_keys(cam)
        assert not np.isin(keys, scene.gripper_bodies).any()
        assert (keys >= 0).all()
        # The gripper is visible in the images, so it was removed rather than absent.
    assert any(np.isin(c.view.segmentation, scene.gripper_bodies).any() for c in cams)


def _subset(cam, keep):
    """The camera's flows restricted to the points `keep` (N,) bool."""
    return CameraFlows(cam.view, cam.flows[:, keep], cam.colors[keep], cam.normals[keep], cam.visibility[:, keep],
                       cam.depth_valid[keep])


def test_cameras_that_show_only_the_table_are_discarded(pushed_box):
    scene, _, _, cams = pushed_box
    table = scene.model.body("table").id
    only_table = tuple(_subset(c, _pixel_keys(c) == table) for c in cams)
    assert all(len(c.colors) > 100 for c in only_table)
    assert sees_objects(scene, tuple(cams))
    assert not sees_objects(scene, only_table)
    # One camera seeing the box is enough.
    assert sees_objects(scene, only_table[:2] + (cams[2],))


def test_push_clip_passes_equation_1_and_robot_fk_matches_simulation(pushed_box):
    scene, _, rec, _ = pushed_box
    ind = indicators_from_recording(scene, rec, CFG.filter)
    assert ind.M_o and ind.M_j and ind.C_f and not ind.C_t and equation_1(ind)
    emb = get_embodiment("free_2f85")
    poses = emb.link_poses(rec.gripper_qpos)  # (T, nbody_robot, 4, 4)
    for link in assets.GRIPPER_LINKS:
        i_r, i_s = emb.model.body(link).id, scene.model.body(GRIPPER_PREFIX + link).id
        np.testing.assert_allclose(poses[:, i_r, :3, 3], rec.body_pos[:, i_s], atol=1e-4)
        np.testing.assert_allclose(poses[:, i_r, :3, :3], rec.body_mat[:, i_s], atol=1e-3)


def _tri_samples(verts, tris, n=24):
    """(M, S, 3) dense barycentric samples of each triangle (spacing ~ edge / n)."""
    i, j = np.mgrid[0 : n + 1, 0 : n + 1].reshape(2, -1)
    keep = i + j <= n
    w = np.stack([i[keep], j[keep], n - i[keep] - j[keep]], 1) / n  # (S, 3)
    return np.einsum("sk,mkj->msj", w, verts[tris])


def _triangle_distances(points, verts, tris):
    """(N, M) distance from each point to each triangle, by dense sampling."""
    samples = _tri_samples(verts, tris)  # (M, S, 3)
    return np.stack([np.linalg.norm(samples - p, axis=-1).min(1) for p in points])


def _own_triangle_distance(points, verts, tris, which):
    """(N,) distance from each point to its own triangle `which` (N,), by dense sampling."""
    samples = _tri_samples(verts, tris[which])  # (N, S, 3)
    return np.linalg.norm(samples - points[:, None], axis=-1).min(1)


def test_flex_points_follow_the_lifted_cloth():
    rng = np.random.default_rng(3)
    xml, facts = objects.cloth_xml("cloth", np.array([0.0, 0.0]), 0.004, 0.0, rng)
    spec = base_spec(xml)
    add_table(spec, rng)
    cloth = objects.ObjectInfo("cloth", "deformable", "cloth", np.array([0, 0, 0.004]), 0.003, 0.15, True, facts)
    scene = finish_scene(spec, [cloth], "deformable", rng)
    u = np.array([-1.0, 0.0, 0.0])
    g = np.array([-(facts["half_size"] - 0.015), 0.0, 0.011])
    quat = G.top_down_quat(G.yaw_for_closing_axis(u))
    plan = _plan("cloth_lift", [(-0.9, g + [0, 0, 0.08]), (-0.45, g), (-0.1, g), (0.0, g), (0.9, g + [0, 0, 0.12])],
                 quat, [1.0, 1.0, 0.0, 0.0, 0.0])
    rec, cams = _run(scene, plan)
    tris = flex_surface_triangles(scene.model, 0)
    key = scene.model.nbody  # flex 0
    moved = 0
    for cam in cams:
        on = _pixel_keys(cam) == key
        assert on.sum() > 50
        D0 = _triangle_distances(cam.flows[0, on], rec.flex_vert[0], tris)  # (N, M)
        order = np.sort(D0, axis=1)
        which, d0 = D0.argmin(1), order[:, 0]
        assert d0.max() < 0.006  # the rendered shell is the mesh thickened by its radius (3 mm)
        # Points about equally near two triangles (at creases) may belong to either: judge the clear ones.
        clear = order[:, 1] - order[:, 0] > 0.0003
        assert clear.mean() > 0.5
        rows = np.nonzero(on)[0][clear]
        for t in range(1, NUM_FRAMES):
            # Each point keeps its distance from its triangle of the moving, deforming mesh.
            dt = _own_triangle_distance(cam.flows[t, rows], rec.flex_vert[t], tris, which[clear])
            err = np.abs(dt - d0[clear])
            assert err.max() < 0.0005
        moved += (np.linalg.norm(cam.flows[-1, on] - cam.flows[0, on], axis=-1) > 0.03).sum()
    assert moved > 30  # the lifted part of the cloth carried its points along


def test_visibility_turns_false_when_the_gripper_occludes_points():
    scene, box = _box_scene(11, [0.05, 0.0], 0.0, "negative")
    head = scene.cameras.index("head")
    cam_pos = scene.data.cam_xpos[scene.model.camera("head").id].copy()
    top = box.pos + [0, 0, box.half_height]
    f = (0.28 - top[2]) / (cam_pos[2] - top[2])
    p = top + f * (cam_pos - top)  # on the line of sight, 28 cm high
    tcp = p - [0, 0, 0.07]  # the gripper's middle on the line
    start = tcp + [0.0, 0.3, 0.05]
    plan = _plan("occlude", [(-0.1, start), (0.0, start), (0.8, tcp)], G.top_down_quat(0.0), [1.0, 1.0, 1.0])
    rec, cams = _run(scene, plan)
    cam = cams[head]
    keys = _pixel_keys(cam)
    on_box = keys == scene.model.body("box").id
    assert cam.visibility[0, on_box].mean() > 0.95
    # Independent check at the last frame: cast a ray from the camera to each box point; the point is
    # visible iff the first surface hit is (about) the point itself.
    m, d = scene.model, scene.data  # the data holds the last frame's state
    origin = cam.view.T_world_cam[:3, 3]
    geomid = np.zeros(1, np.int32)
    expect = []
    for x in cam.flows[-1, on_box].astype(np.float64):
        ray = x - origin
        dist = mujoco.mj_ray(m, d, origin, ray / np.linalg.norm(ray), None, 1, -1, geomid)
        expect.append(dist >= np.linalg.norm(ray) - 0.004)
    expect = np.array(expect)
    assert (~expect).mean() > 0.4  # the gripper hides a good part of the box
    vis = cam.visibility[-1, on_box]
    assert (vis == expect).mean() > 0.95
    far = (keys == scene.model.body("table").id) & (np.abs(cam.flows[0, :, 1]) > 0.3)
    assert far.sum() > 100 and cam.visibility[-1, far].mean() > 0.95
    # Nothing in the scene moved: the flows are static while visibility changed.
    assert np.abs(cam.flows[-1] - cam.flows[0]).max() < 0.002


def test_a_simulation_blow_up_that_mujoco_resets_marks_the_clip_unstable():
    # A huge velocity makes MuJoCo warn and silently reset the whole state to the model's initial one: the
    # recorded frames then look calm (no NaN, no jump between frames), so only the warning can tell.
    scene, _ = _box_scene(5, [0.0, 0.0], 0.0, "negative")
    box_dof = int(scene.model.jnt_dofadr[scene.model.body("box").jntadr[0]])
    scene.data.qvel[box_dof] = 1e11
    tcp = np.array([-0.1, 0.0, 0.2])
    plan = _plan("hover", [(-0.1, tcp), (0.0, tcp), (0.9, tcp + [0.15, 0.0, 0.0])], G.top_down_quat(0.0),
                 [1.0, 1.0, 1.0])
    renderer = SceneRenderer(scene.model, IMAGE_WIDTH, IMAGE_HEIGHT)
    warnings: list[str] = []
    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(warnings.append)  # collect instead of printing and writing MUJOCO_LOG.TXT
    try:
        rec = simulate(scene, plan, renderer)
    finally:
        mujoco.set_mju_user_warning(previous)
        renderer.close()
    assert any("QVEL" in w for w in warnings)
    assert np.isfinite(rec.body_pos).all() and np.isfinite(rec.flex_vert).all()
    assert rec.unstable
    ind = indicators_from_recording(scene, rec, CFG.filter)
    assert ind.unstable and reject_reason(ind) == "unstable"
