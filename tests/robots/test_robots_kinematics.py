"""FK of the kinematic tree against MuJoCo's own mj_kinematics, and its gradients."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
import torch

from pointworld.robots import get_embodiment
from pointworld.robots.kinematics import FREE, KinematicTree


def _random_qpos(model: mujoco.MjModel, rng: np.random.Generator, count: int) -> np.ndarray:
    """(count, nq) joint values uniform in each joint's range; free joints get a random pose."""
    q = np.tile(model.qpos0, (count, 1))
    for j in range(model.njnt):
        a = model.jnt_qposadr[j]
        if int(model.jnt_type[j]) == FREE:
            q[:, a : a + 3] = rng.normal(size=(count, 3))
            quat = rng.normal(size=(count, 4))
            q[:, a + 3 : a + 7] = quat / np.linalg.norm(quat, axis=1, keepdims=True)
        else:
            lo, hi = model.jnt_range[j]
            q[:, a] = rng.uniform(lo, hi, size=count)
    return q


@pytest.mark.parametrize("name", ["droid_panda_2f85", "free_2f85"])
def test_fk_matches_mujoco(name):
    emb = get_embodiment(name)
    model, data = emb.model, mujoco.MjData(emb.model)
    q = _random_qpos(model, np.random.default_rng(0), 32)
    poses = emb.link_poses(torch.tensor(q, dtype=torch.float64)).numpy()  # (32, nbody, 4, 4)
    for i in range(len(q)):
        data.qpos[:] = q[i]
        mujoco.mj_kinematics(model, data)
        assert np.abs(poses[i, :, :3, 3] - data.xpos).max() < 1e-5
        assert np.abs(poses[i, :, :3, :3] - data.xmat.reshape(-1, 3, 3)).max() < 1e-6
        assert np.allclose(poses[i, :, 3], [0, 0, 0, 1])


def test_fk_slide_and_ball_joints_match_mujoco():
    xml = """<mujoco><worldbody><body pos="0.1 0.2 0.3" quat="0.9 0.1 0.3 0.2">
      <joint type="slide" axis="0 1 1" ref="0.05"/><geom size="0.01"/>
      <body pos="0 0.1 0"><joint type="ball" pos="0.02 0 0"/><geom size="0.01"/>
        <body pos="0.2 0 0"><joint type="hinge" axis="1 0 0" pos="0 0.03 0" ref="0.3"/>
          <geom size="0.01"/></body>
      </body></body></worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    tree = KinematicTree.from_model(model)
    rng = np.random.default_rng(1)
    for _ in range(5):
        quat = rng.normal(size=4)
        data.qpos[:] = np.r_[rng.normal(), quat / np.linalg.norm(quat), rng.normal()]
        mujoco.mj_kinematics(model, data)
        pose = tree.forward(torch.tensor(data.qpos.copy())).numpy()
        assert np.abs(pose[:, :3, 3] - data.xpos).max() < 1e-10
        assert np.abs(pose[:, :3, :3] - data.xmat.reshape(-1, 3, 3)).max() < 1e-10


def test_fk_gradients_match_finite_differences():
    tree = get_embodiment("droid_panda_2f85").tree
    q = torch.tensor(
        [[0.1, -0.4, 0.2, -2.0, 0.3, 1.5, 0.7, 0.2, -0.2, 0.2, 0.2, -0.2, 0.2]], dtype=torch.float64
    )
    q.requires_grad_(True)
    # Position of the last body as a function of the arm joints: gradcheck compares to finite differences.
    assert torch.autograd.gradcheck(lambda x: tree.forward(x)[..., -1, :3, 3], (q,), eps=1e-6, atol=1e-6)


def test_fk_rejects_wrong_width():
    tree = get_embodiment("free_2f85").tree
    with pytest.raises(ValueError, match="nq"):
        tree.forward(torch.zeros(2, tree.nq + 1))


def test_body_index_matches_mujoco_and_names_unknown_bodies():
    emb = get_embodiment("droid_panda_2f85")
    name = mujoco.mj_id2name(emb.model, mujoco.mjtObj.mjOBJ_BODY, 5)
    assert emb.tree.body_index(name) == 5  # tree bodies are indexed as MuJoCo's (0 = world)
    with pytest.raises(ValueError, match="no body named 'nope'"):
        emb.tree.body_index("nope")
