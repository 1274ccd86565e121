"""Task families: ten fixed, feasible configurations per family; starts as A.9.2 says; simulator judges."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from pointworld.plan import families as F
from pointworld.plan.task import resolve_task
from tests.plan.arm_env import fresh, push_box_env


def test_family_list_and_default_tasks():
    assert F.FAMILIES == ("push_box", "push_book", "close_drawer", "open_door", "fold_cloth", "place_soft",
                          "sweep_tool")
    for family in F.FAMILIES:
        task = F.default_task(family, 0, 1)
        assert task.scene.family == family and task.scene.index == 1
        pregrasp = family in ("fold_cloth", "place_soft", "sweep_tool")  # A.9.2: deformable and tool tasks
        assert (task.gripper.pregrasp is not None) == pregrasp
    with pytest.raises(ValueError, match="family"):
        F.default_task("push_car", 0, 0)


def test_configurations_are_fixed_by_seed_and_differ_by_index():
    a = F.default_task("push_box", 0, 2)
    b = F.default_task("push_box", 0, 2)
    c = F.default_task("push_box", 0, 3)
    assert a == b
    assert a.target != c.target


@pytest.mark.parametrize("family", F.FAMILIES)
def test_every_family_starts_feasible_and_unsolved(family):
    env = F.make_env(family, 0, 0)
    try:
        task = F.task_from_dict(env.task_dict)
        scene, ids = env.start_scene
        idx, targets = resolve_task(task, scene, ids, env.object_names, env.start_capture.views)
        assert len(idx) >= 10
        assert np.isfinite(targets).all()
        ok, measured = F.judge_success(env, task)
        assert not ok, measured
        # The start pose is kinematically feasible and the arm is there (within the servos' settling error).
        res = env.ik.solve(env.tcp_pose(), env.arm_q(), 20)
        assert res.reached
        if task.gripper.pregrasp is not None:
            # Pre-grasped: the held object's points sit near the TCP.
            held = ids == env.object_names.index(task.gripper.pregrasp)
            dist = np.linalg.norm(scene.points[held] - env.tcp_pose()[:3, 3], axis=-1)
            assert dist.min() < 0.08
    finally:
        env.close()


def test_judge_succeeds_when_the_goal_is_reached():
    env = fresh(push_box_env())
    task = F.task_from_dict(env.task_dict)
    assert not F.judge_success(env, task)[0]
    adr = env.model.joint("box_free").qposadr[0]
    env.data.qpos[adr : adr + 3] += np.asarray(task.target.translation)  # the box where the task wants it
    mujoco.mj_forward(env.model, env.data)
    ok, measured = F.judge_success(env, task)
    assert ok and measured["fraction_within"] == 1.0 and measured["mean_error"] < 1e-4


def test_drawer_judge_reads_the_slide_joint():
    env = F.make_env("close_drawer", 0, 1)
    try:
        task = F.task_from_dict(env.task_dict)
        assert not F.judge_success(env, task)[0]
        env.data.qpos[env.model.joint("drawer_slide").qposadr[0]] = 0.005
        ok, measured = F.judge_success(env, task)
        assert ok and measured["value"] == pytest.approx(0.005)
    finally:
        env.close()
