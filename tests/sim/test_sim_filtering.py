"""Equation 1 on hand-built indicator cases, and indicators computed from synthetic recordings."""

from __future__ import annotations

import numpy as np
import pytest

from pointworld.sim.filtering import FilterConfig, Indicators, compute_indicators, equation_1, reject_reason

CASES = [
    # name, (C_t, C_f, M_o, M_g, M_j), accepted
    ("push with arm motion", (False, True, True, True, True), True),
    ("object moved by joint motion, no finger contact", (False, False, True, True, True), True),
    ("object moved by finger contact, no joint motion (base push)", (False, True, True, False, False), True),
    ("palm collision while pushing", (True, True, True, True, True), False),
    ("palm collision during a free motion", (True, False, False, True, True), False),
    ("object moved without any cause", (False, False, True, False, False), False),
    ("negative: robot moves, nothing moves", (False, False, False, True, True), True),
    ("finger touch, nothing moves, robot moves", (False, True, False, True, True), True),
    ("robot static, nothing moves", (False, False, False, False, False), False),
    ("gripper event without joint motion", (False, False, False, True, False), False),
    ("joint motion below the end-effector thresholds", (False, False, False, False, True), False),
]


@pytest.mark.parametrize("name,flags,accepted", CASES, ids=[c[0] for c in CASES])
def test_equation_1_hand_built_cases(name, flags, accepted):
    ind = Indicators(*flags)
    assert equation_1(ind) is accepted
    assert (reject_reason(ind) is None) is accepted


def test_unstable_clip_is_rejected_even_if_equation_1_holds():
    ind = Indicators(False, True, True, True, True, unstable=True)
    assert not equation_1(ind)
    assert reject_reason(ind) == "unstable"
    assert reject_reason(Indicators(True, True, True, True, True)) == "palm_contact"


def _recording(T=11, n_obj=2, n_flex=4):
    """Static objects/flex and a gripper at rest, open (all indicators false)."""
    return dict(
        object_pos=np.zeros((T, n_obj, 3)) + np.arange(n_obj)[None, :, None],
        object_mat=np.broadcast_to(np.eye(3), (T, n_obj, 3, 3)).copy(),
        flex_vert=np.zeros((T, n_flex, 3)),
        ee_pos=np.zeros((T, 3)) + [0, 0, 0.3],
        ee_mat=np.broadcast_to(np.eye(3), (T, 3, 3)).copy(),
        openness=np.ones(T),
        finger_qpos=np.zeros((T, 6)),
        palm_contact=False,
        finger_contact=False,
        max_penetration=0.001,
        unstable_warning=False,
        dt=0.1,
    )


def _rot_z(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def test_indicators_static_scene_all_false():
    ind = compute_indicators(**_recording())
    assert ind == Indicators(False, False, False, False, False, False)


def test_gripper_motion_sets_M_g_and_M_j_not_M_o():
    rec = _recording()
    rec["ee_pos"][:, 0] = np.linspace(0, 0.08, 11)
    ind = compute_indicators(**rec)
    assert ind.M_g and ind.M_j and not ind.M_o
    assert equation_1(ind)  # a negative clip


def test_object_translation_rotation_and_flex_motion_set_M_o():
    rec = _recording()
    rec["object_pos"][5:, 1, 0] += 0.02
    assert compute_indicators(**rec).M_o
    rec = _recording()
    rec["object_mat"][6:, 0] = _rot_z(0.2)
    assert compute_indicators(**rec).M_o
    rec = _recording()
    rec["object_mat"][6:, 0] = _rot_z(0.05)  # below the 0.1 rad threshold
    rec["object_pos"][:, 0] += 0.005  # a constant offset is no motion
    assert not compute_indicators(**rec).M_o
    rec = _recording()
    rec["flex_vert"][4:, 2, 2] += 0.03
    assert compute_indicators(**rec).M_o


def test_gripper_thresholds_depend_on_open_or_closed():
    rec = _recording()
    rec["ee_pos"][:, 1] += np.linspace(0, 0.02, 11)  # 2 cm: below the open threshold, above the closed one
    assert not compute_indicators(**rec).M_g
    rec["openness"][:] = 0.0
    assert compute_indicators(**rec).M_g
    rec = _recording()
    rec["openness"][6:] = 0.2  # closing counts as a gripper event
    assert compute_indicators(**rec).M_g


def test_finger_joint_motion_sets_M_j():
    rec = _recording()
    rec["finger_qpos"][5:, 0] = 0.4
    assert compute_indicators(**rec).M_j


def test_contacts_are_passed_through():
    rec = _recording()
    rec["palm_contact"], rec["finger_contact"] = True, True
    ind = compute_indicators(**rec)
    assert ind.C_t and ind.C_f


@pytest.mark.parametrize("kind", ["nan", "jump", "penetration", "warning"])
def test_discontinuities_mark_clip_unstable(kind):
    rec = _recording()
    if kind == "nan":
        rec["object_pos"][3, 0, 0] = np.nan
    elif kind == "jump":
        rec["object_pos"][7:, 0, 2] += 1.0  # 1 m in one 0.1 s frame
    elif kind == "penetration":
        rec["max_penetration"] = 0.05
    else:
        rec["unstable_warning"] = True
    ind = compute_indicators(**rec, cfg=FilterConfig())
    assert ind.unstable and not equation_1(ind)
