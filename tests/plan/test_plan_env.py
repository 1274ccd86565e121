"""ArmEnv: the Panda + 2F-85 in a task scene: capture without robot points, object ids, TCP pose, state
save/restore, point attachments."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from pointworld.plan.env import BACKGROUND
from tests.plan.arm_env import fresh, push_box_env


def test_capture_excludes_the_robot_and_labels_objects():
    env = fresh(push_box_env())
    scene, ids = env.capture()
    cap = env.last_capture
    assert scene.num_points == len(ids) > 1000
    assert env.object_names[0] == BACKGROUND and "box" in env.object_names
    # No point is attached to a robot body (arm or gripper).
    body = cap.assignment.body
    assert not np.isin(body[body >= 0], env.arm.robot_bodies).any()
    # Points labelled 'box' lie on the box body, within its half-diagonal of its centre.
    box = ids == env.object_names.index("box")
    assert box.sum() > 20
    bid = env.model.body("box").id
    assert (body[box] == bid).all()
    half = np.asarray(env.objects[0].extra["geom_sizes"][0])
    r = np.linalg.norm(scene.points[box] - env.data.xpos[bid], axis=-1)
    assert r.max() <= np.linalg.norm(half) + 0.002
    assert (body[ids == 0] != bid).all()
    # The cloud is thinned to one point per 1 cm voxel and is in world coordinates.
    np.testing.assert_array_equal(scene.points, scene.source_points)
    keys = np.floor((cap.points + 0.005) / 0.01).astype(np.int64)
    assert len(np.unique(keys, axis=0)) == scene.num_points
    assert len(cap.views) == 3 and cap.views[0].depth.shape == (180, 320)


def test_tcp_pose_is_the_ik_forward_of_the_joints():
    env = fresh(push_box_env())
    np.testing.assert_allclose(env.tcp_pose(), env.ik.forward(env.arm_q()), atol=1e-9)
    assert 0.0 <= env.openness() <= 0.15  # push tasks start closed


def test_save_and_restore_are_exact():
    env = fresh(push_box_env())
    s0 = env.save_state()
    env.set_targets(env.arm_q() + 0.05, 0.5)
    for _ in range(3):
        env.step_tick()
    a = env.data.qpos.copy()
    env.restore_state(s0)
    env.set_targets(env.arm_q() + 0.05, 0.5)
    for _ in range(3):
        env.step_tick()
    np.testing.assert_array_equal(env.data.qpos, a)
    with pytest.raises(ValueError, match="state"):
        env.restore_state(s0[:-1])


def test_point_positions_follow_the_attachments():
    env = fresh(push_box_env())
    scene, ids = env.capture()
    attach = env.attachments_for(scene.points)
    np.testing.assert_allclose(env.point_positions(attach), scene.points, atol=1e-5)
    # Move the box by hand: its points move with it, the rest stay.
    adr = env.model.joint("box_free").qposadr[0]
    env.data.qpos[adr : adr + 3] += [0.03, -0.02, 0.0]
    mujoco.mj_forward(env.model, env.data)
    now = env.point_positions(attach)
    box = ids == env.object_names.index("box")
    np.testing.assert_allclose(now[box] - scene.points[box], np.tile([0.03, -0.02, 0.0], (box.sum(), 1)), atol=1e-5)
    np.testing.assert_allclose(now[~box], scene.points[~box], atol=1e-5)
    # Tracked points (where captured points are now) still match; foreign points do not.
    again = env.attachments_for(now)
    np.testing.assert_array_equal(again.body, attach.body)
    with pytest.raises(ValueError, match="points"):
        env.attachments_for(scene.points[:5] + [0.0, 0.0, 0.3])


def test_render_rgb_shows_the_scene():
    env = fresh(push_box_env())
    rgb = env.render_rgb()
    assert rgb.shape == (180, 320, 3) and rgb.dtype == np.uint8 and rgb.std() > 10
