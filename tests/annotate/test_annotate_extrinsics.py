"""Robot-depth refinement recovers a known perturbation; the wrist-chain initialisation; SE(3) helpers."""

import numpy as np
import pytest
import torch

from pointworld.annotate.extrinsics import (
    RefineConfig,
    init_from_wrist_chain,
    pose_error,
    refine_extrinsics,
    robot_points_base,
    robot_surface,
    so3_exp,
)
from pointworld.geometry.se3 import axis_angle_to_matrix
from pointworld.robots.embodiments import get_embodiment
from pointworld.robots.masks import robot_ray_depth
from pointworld.sim.cameras import look_at_xyaxes
from pointworld.types import CameraIntrinsics


def _camera(pos, target) -> np.ndarray:
    """OpenCV T_base_cam looking from pos at target (z up)."""
    xy = look_at_xyaxes(np.asarray(pos, float), np.asarray(target, float))
    x, up = xy[:3], xy[3:]
    T = np.eye(4)
    T[:3, :3] = np.stack([x, -up, np.cross(x, -up)], 1)  # OpenCV axes: right, down, forward
    T[:3, 3] = pos
    return T


def _perturb(T, mm, deg, seed):
    rng = np.random.default_rng(seed)
    a = rng.normal(size=3)
    d = rng.normal(size=3)
    P = np.eye(4)
    P[:3, :3] = axis_angle_to_matrix(a / np.linalg.norm(a), np.deg2rad(deg))
    P[:3, 3] = d / np.linalg.norm(d) * mm / 1000
    return T @ P


def test_so3_exp_matches_axis_angle():
    w = torch.tensor([[0.0, 0.0, 0.0], [0.3, -0.2, 0.1], [1e-9, 0.0, 0.0]], dtype=torch.float64)
    R = so3_exp(w).numpy()
    np.testing.assert_allclose(R[0], np.eye(3), atol=1e-12)
    n = np.linalg.norm(w[1].numpy())
    np.testing.assert_allclose(R[1], axis_angle_to_matrix(w[1].numpy() / n, n), atol=1e-12)
    np.testing.assert_allclose(R[2] @ R[2].T, np.eye(3), atol=1e-12)


@pytest.mark.parametrize("solver", ["gauss_newton", "adam"])
def test_refinement_recovers_known_perturbation(solver):
    emb = get_embodiment("droid_panda_2f85")
    intr = CameraIntrinsics(100.0, 100.0, 79.5, 44.5, 160, 90)
    T_true = np.stack([_camera([0.45, 0.75, 0.55], [0.45, 0.0, 0.25]), _camera([0.45, -0.75, 0.55], [0.45, 0.0, 0.25])])
    q = np.array([[0.0, -0.3, 0.0, -2.2, 0.0, 1.9, 0.8], [0.4, 0.1, -0.2, -1.9, 0.1, 2.1, 0.3],
                  [-0.4, 0.3, 0.2, -1.7, -0.2, 2.2, 1.2]])
    qpos = emb.full_qpos(q, np.ones((3, 1)))
    depth = np.stack([[robot_ray_depth(emb, qq, intr, T) for qq in qpos] for T in T_true]).astype(np.float32)
    assert ((depth > 0).sum(axis=(2, 3)) > 400).all()
    T_init = np.stack([_perturb(T, 25.0, 2.0, s) for s, T in enumerate(T_true)])
    cfg = RefineConfig(iterations=150, lr=0.1, min_pixels=300, robot_points=12000, solver=solver)
    pts = robot_points_base(emb, robot_surface(emb, cfg.robot_points), qpos)
    res = refine_extrinsics(T_init, [intr, intr], depth, pts, cfg)
    assert res.l1_after < 0.3 * res.l1_before
    # Gauss-Newton converges (here to ~0.3 mm / 0.06 deg in under 10 steps); Adam gets within the A.5.2 budget
    tol_mm, tol_deg = (1.0, 0.15) if solver == "gauss_newton" else (5.0, 0.5)
    for v in range(2):
        mm, deg = pose_error(res.T_base_cam[v], T_true[v])
        assert mm < tol_mm and deg < tol_deg, (v, mm, deg)
    if solver == "gauss_newton":
        assert len(res.history) < cfg.gn_iterations


def test_gauss_newton_ignores_an_occluder_in_front_of_the_robot():
    """An object 10 cm in front of the robot over the left 90 of 160 columns gives residuals beyond the gate:
    the truncated L1 leaves them out (with gate=1.0 the same run ends 160 mm / 10 deg off)."""
    emb = get_embodiment("droid_panda_2f85")
    intr = CameraIntrinsics(100.0, 100.0, 79.5, 44.5, 160, 90)
    T_true = _camera([0.45, 0.75, 0.55], [0.45, 0.0, 0.25])[None]
    q = np.array([[0.0, -0.3, 0.0, -2.2, 0.0, 1.9, 0.8], [0.4, 0.1, -0.2, -1.9, 0.1, 2.1, 0.3]])
    qpos = emb.full_qpos(q, np.ones((2, 1)))
    depth = np.stack([[robot_ray_depth(emb, qq, intr, T_true[0]) for qq in qpos]]).astype(np.float32)
    occluded = depth.copy()
    occluded[..., :90] = np.where(depth[..., :90] > 0, depth[..., :90] - 0.1, 0.0)
    cfg = RefineConfig(min_pixels=200, robot_points=12000)
    pts = robot_points_base(emb, robot_surface(emb, cfg.robot_points), qpos)
    T_init = _perturb(T_true[0], 25.0, 2.0, 3)[None]
    res = refine_extrinsics(T_init, [intr], occluded, pts, cfg)
    mm, deg = pose_error(res.T_base_cam[0], T_true[0])
    assert mm < 2.0 and deg < 0.3, (mm, deg)


def test_refinement_rejects_a_bad_solver_and_visibility_period():
    emb = get_embodiment("droid_panda_2f85")
    intr = CameraIntrinsics(100.0, 100.0, 79.5, 44.5, 160, 90)
    T = _camera([0.45, 0.75, 0.55], [0.45, 0.0, 0.25])[None]
    qpos = emb.full_qpos(np.array([[0.0, -0.3, 0.0, -2.2, 0.0, 1.9, 0.8]]), np.ones((1, 1)))
    depth = np.stack([[robot_ray_depth(emb, qpos[0], intr, T[0])]]).astype(np.float32)
    pts = robot_points_base(emb, robot_surface(emb, 4000), qpos)
    with pytest.raises(ValueError, match="solver: expected 'gauss_newton' or 'adam'"):
        refine_extrinsics(T, [intr], depth, pts, RefineConfig(min_pixels=100, robot_points=4000, solver="lbfgs"))
    with pytest.raises(ValueError, match="visibility_every: must be >= 1"):
        refine_extrinsics(T, [intr], depth, pts, RefineConfig(min_pixels=100, robot_points=4000, solver="adam",
                                                              visibility_every=0))


def test_refinement_rejects_invisible_robot():
    intr = CameraIntrinsics(50.0, 50.0, 19.5, 14.5, 40, 30)
    depth = np.zeros((1, 2, 30, 40), np.float32)
    pts = np.random.default_rng(0).normal(size=(2, 100, 3))
    with pytest.raises(ValueError, match="valid robot pixels"):
        refine_extrinsics(np.eye(4)[None], [intr], depth, pts, RefineConfig(iterations=1))
    with pytest.raises(ValueError, match="T_init/intrinsics"):
        refine_extrinsics(np.eye(4)[None].repeat(2, 0), [intr], depth, pts)


def test_wrist_chain_initialisation_is_exact_on_consistent_poses():
    rng = np.random.default_rng(0)

    def rand_T():
        a = rng.normal(size=3)
        T = np.eye(4)
        T[:3, :3] = axis_angle_to_matrix(a / np.linalg.norm(a), rng.uniform(0, 3))
        T[:3, 3] = rng.normal(size=3)
        return T

    T_B_E0, T_G_W = rand_T(), rand_T()
    T_B_C = np.stack([rand_T(), rand_T()])
    T_B_G = np.stack([rand_T() for _ in range(4)])
    T_E0_W = np.linalg.inv(T_B_E0)[None] @ T_B_G @ T_G_W  # what a perfect estimator would report
    T_E0_C = np.linalg.inv(T_B_E0)[None] @ T_B_C
    np.testing.assert_allclose(init_from_wrist_chain(T_E0_W, T_E0_C, T_B_G, T_G_W), T_B_C, atol=1e-9)


def test_pose_error_hand_case():
    T = np.eye(4)
    U = np.eye(4)
    U[:3, :3] = axis_angle_to_matrix(np.array([0.0, 0.0, 1.0]), np.deg2rad(3.0))
    U[:3, 3] = [0.003, 0.004, 0.0]
    mm, deg = pose_error(U, T)
    assert mm == pytest.approx(5.0) and deg == pytest.approx(3.0)


def _right_view(T: np.ndarray, baseline: float) -> np.ndarray:
    """The right camera of a rectified pair: +baseline along the left camera's x axis."""
    B = np.eye(4)
    B[0, 3] = baseline
    return T @ B


def _fatten(depth: np.ndarray, px: int, direction: int, background: float = 1.9) -> np.ndarray:
    """(..., H, W) robot depth (0 = none) on a flat background at `background` m, with the robot's depth
    spread `px` pixels onto the background towards -x (direction -1) or +x (+1): stereo's one-sided
    silhouette error in a left- (right-) referenced map."""
    out = np.where(depth > 0, depth, background).astype(np.float32)
    for s in range(1, px + 1):
        src = np.roll(depth, direction * s, axis=-1)
        spill = (out == background) & (src > 0)
        out[spill] = src[spill]
    return out


def test_both_views_recover_a_known_perturbation():
    """Exact depth in both views of each pair: the joint objective's minimum is the true left pose (a wrong
    baseline sign or frame would put the right views' minimum 12 cm or more away from the left views' and
    pull the estimate off)."""
    emb = get_embodiment("droid_panda_2f85")
    intr = CameraIntrinsics(100.0, 100.0, 79.5, 44.5, 160, 90)
    b = 0.12
    T_true = np.stack([_camera([0.45, 0.75, 0.55], [0.45, 0.0, 0.25]), _camera([0.45, -0.75, 0.55], [0.45, 0.0, 0.25])])
    q = np.array([[0.0, -0.3, 0.0, -2.2, 0.0, 1.9, 0.8], [0.4, 0.1, -0.2, -1.9, 0.1, 2.1, 0.3]])
    qpos = emb.full_qpos(q, np.ones((2, 1)))
    left = np.stack([[robot_ray_depth(emb, qq, intr, T) for qq in qpos] for T in T_true]).astype(np.float32)
    right = np.stack([[robot_ray_depth(emb, qq, intr, _right_view(T, b)) for qq in qpos]
                      for T in T_true]).astype(np.float32)
    assert not np.allclose(left, right)
    T_init = np.stack([_perturb(T, 25.0, 2.0, s + 7) for s, T in enumerate(T_true)])
    cfg = RefineConfig(min_pixels=300, robot_points=12000, both_views=True)
    pts = robot_points_base(emb, robot_surface(emb, cfg.robot_points), qpos)
    res = refine_extrinsics(T_init, [intr, intr], left, pts, cfg, depth_right=right, baselines=[b, b])
    for v in range(2):
        mm, deg = pose_error(res.T_base_cam[v], T_true[v])
        assert mm < 1.0 and deg < 0.15, (v, mm, deg)


def test_both_views_cancel_one_sided_silhouette_fattening():
    """Robot depth spilled 3 px onto the background towards -x in the left maps and towards +x in the right
    maps (as SGBM's half-occlusions do): the left maps alone pull the pose sideways, both views cancel it."""
    emb = get_embodiment("droid_panda_2f85")
    intr = CameraIntrinsics(100.0, 100.0, 79.5, 44.5, 160, 90)
    b = 0.12
    T_true = _camera([0.45, 0.75, 0.55], [0.45, 0.0, 0.25])[None]
    q = np.array([[0.0, -0.3, 0.0, -2.2, 0.0, 1.9, 0.8], [0.4, 0.1, -0.2, -1.9, 0.1, 2.1, 0.3]])
    qpos = emb.full_qpos(q, np.ones((2, 1)))
    left = _fatten(np.stack([[robot_ray_depth(emb, qq, intr, T_true[0]) for qq in qpos]]), 3, -1)
    right = _fatten(np.stack([[robot_ray_depth(emb, qq, intr, _right_view(T_true[0], b)) for qq in qpos]]), 3, +1)
    T_init = _perturb(T_true[0], 15.0, 1.0, 5)[None]
    cfg = RefineConfig(min_pixels=300, robot_points=12000)
    pts = robot_points_base(emb, robot_surface(emb, cfg.robot_points), qpos)
    one = refine_extrinsics(T_init, [intr], left, pts, cfg)
    both = refine_extrinsics(T_init, [intr], left, pts, RefineConfig(min_pixels=300, robot_points=12000,
                                                                     both_views=True), depth_right=right, baselines=[b])
    e_one, e_both = pose_error(one.T_base_cam[0], T_true[0]), pose_error(both.T_base_cam[0], T_true[0])
    # here 1.9 mm / 0.15 deg with the left maps alone, 1.3 mm / 0.10 deg with both views
    assert e_both[0] < e_one[0] and e_both[1] < e_one[1], (e_one, e_both)


def test_both_views_need_the_right_depth_and_baselines():
    intr = CameraIntrinsics(50.0, 50.0, 19.5, 14.5, 40, 30)
    depth = np.zeros((1, 2, 30, 40), np.float32)
    pts = np.random.default_rng(0).normal(size=(2, 100, 3))
    cfg = RefineConfig(both_views=True)
    with pytest.raises(ValueError, match="depth_right/baselines"):
        refine_extrinsics(np.eye(4)[None], [intr], depth, pts, cfg)
    with pytest.raises(ValueError, match="depth_right: expected the shape"):
        refine_extrinsics(np.eye(4)[None], [intr], depth, pts, cfg, depth_right=depth[:, :1], baselines=[0.1])
    with pytest.raises(ValueError, match="baselines: expected 1 positive"):
        refine_extrinsics(np.eye(4)[None], [intr], depth, pts, cfg, depth_right=depth, baselines=[-0.1])
