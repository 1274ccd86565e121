"""Robot assets load from robosuite's folder, compile from anywhere and attach into other scenes."""

from __future__ import annotations

import os
from pathlib import Path

import mujoco
import numpy as np

from pointworld.robots import assets


def test_specs_compile_from_another_directory(tmp_path):
    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        models = {fn.__name__: fn().compile() for fn in (assets.gripper_2f85_spec, assets.free_2f85_spec)}
    finally:
        os.chdir(cwd)
    grip = models["gripper_2f85_spec"]
    assert [grip.joint(j).name for j in range(grip.njnt)] == list(assets.GRIPPER_JOINTS)
    assert grip.nu == 1 and grip.actuator(0).name == assets.GRIPPER_ACTUATOR
    assert models["free_2f85_spec"].nq == 13
    # Joint ranges are radians (the raw file alone would be read as degrees).
    assert np.isclose(grip.jnt_range[0, 1], assets.FINGER_CLOSED)
    spec = assets.gripper_2f85_spec()
    assert all(Path(m.file).is_absolute() and Path(m.file).is_file() for m in spec.meshes)
    names = [m.name for m in spec.meshes]
    assert len(names) == len(set(names))


def test_linkage_closes_at_parallelogram_configurations():
    model = assets.gripper_2f85_spec().compile()
    data = mujoco.MjData(model)
    for f in (0.0, 0.4, 0.8):
        data.qpos[:] = [f, -f, f, f, -f, f]
        mujoco.mj_forward(model, data)
        assert np.abs(data.efc_pos[: data.ne]).max() < 1e-5  # equality constraints satisfied


def test_gripper_attaches_into_a_scene_on_a_mocap_body():
    scene = mujoco.MjSpec()
    mount = scene.worldbody.add_body(name="gripper_mount", pos=[0, 0, 0.5], mocap=True)
    mount.add_frame().attach_body(assets.gripper_2f85_spec().body(assets.GRIPPER_ROOT_BODY), "g_", "")
    model = scene.compile()
    assert model.actuator(0).name == "g_" + assets.GRIPPER_ACTUATOR and model.neq == 3
    data = mujoco.MjData(model)
    data.mocap_pos[0] = [0.1, 0.2, 0.3]
    mujoco.mj_forward(model, data)
    assert np.allclose(data.body("g_eef").xpos, [0.1, 0.2, 0.3 + assets.GRIPPER_TCP_OFFSET])


def test_panda_with_gripper_layout():
    model = assets.panda_2f85_spec().compile()
    names = [model.joint(j).name for j in range(model.njnt)]
    assert names == list(assets.PANDA_JOINTS + assets.GRIPPER_JOINTS)
    root = model.body(assets.GRIPPER_ROOT_BODY)
    assert model.body(int(root.parentid[0])).name == assets.PANDA_FLANGE_BODY
    # Only visual meshes are drawn by default: collision geoms sit in a hidden group.
    assert set(np.unique(model.geom_group)) == {assets.VISUAL_GROUP, assets.COLLISION_GROUP}
