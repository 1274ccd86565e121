"""Batched DLS IK of the Panda + 2F-85 TCP: FK agrees with the embodiment, reachable poses within 1 mm,
positive residuals for unreachable ones, solutions independent of the batch."""

from __future__ import annotations

import numpy as np
import pytest

from pointworld.plan.ik import PandaIK
from pointworld.robots.embodiments import get_embodiment
from pointworld.sim.arm import HOME_Q


@pytest.fixture(scope="module")
def ik():
    return PandaIK()


def test_forward_kinematics_matches_the_embodiment(ik):
    rng = np.random.default_rng(0)
    q = HOME_Q + rng.normal(0, 0.4, (6, 7))
    emb = get_embodiment("droid_panda_2f85")
    poses = emb.link_poses(np.concatenate([q, np.zeros((6, 6))], axis=1))
    mount = poses[:, emb.tree.body_index("robotiq_85_adapter_link")]
    tcp = mount.copy()
    tcp[:, :3, 3] += 0.145 * mount[:, :3, 2]
    np.testing.assert_allclose(ik.forward(q), tcp, atol=1e-12)


def test_reaches_reachable_poses_within_a_millimetre(ik):
    rng = np.random.default_rng(1)
    q_true = HOME_Q + rng.normal(0, 0.35, (64, 7))
    q_true = np.clip(q_true, ik.lower.numpy(), ik.upper.numpy())
    targets = ik.forward(q_true)
    res = ik.solve(targets, HOME_Q, iterations=200)
    assert res.reached.mean() >= 0.95  # a few random targets sit across a joint limit from HOME_Q
    ok = res.reached
    assert (res.position_error[ok] <= 1e-3).all() and (res.rotation_error[ok] <= 1e-2).all()
    # What the solver says it reached is what FK gives for its joints.
    reached = ik.forward(res.q[ok])
    np.testing.assert_allclose(reached[:, :3, 3], targets[ok, :3, 3], atol=1e-3)
    # Warm-started from nearby joints (the executor's case), every target is reached.
    near = ik.solve(targets, q_true + rng.normal(0, 0.05, q_true.shape), iterations=50)
    assert near.reached.all()
    assert near.position_error.max() < 1e-4


def test_unreachable_poses_have_positive_residual(ik):
    target = ik.forward(HOME_Q)
    far = np.repeat(target[None], 3, axis=0)
    far[:, :3, 3] = [[1.4, 0.0, 0.3], [0.0, 1.3, 0.2], [0.2, 0.0, 1.5]]  # beyond the Panda's ~0.85 m reach
    res = ik.solve(far, HOME_Q, iterations=200)
    assert not res.reached.any()
    assert (res.position_error > 0.1).all()
    assert (res.residual >= res.position_error).all()


def test_path_residual_zero_when_reachable_positive_when_not(ik):
    start = ik.forward(HOME_Q)
    L = 6
    paths = np.repeat(start[None, None], 2, axis=0).repeat(L, axis=1)  # (2, L, 4, 4)
    paths[0, :, :3, 3] += np.linspace(0, 1, L)[:, None] * [0.05, 0.03, -0.05]  # a short reachable move
    paths[1, :, :3, 3] += np.linspace(0, 1, L)[:, None] * [1.2, 0.0, 0.0]  # leaves the workspace
    res = ik.residual(paths, HOME_Q, iterations=30)
    assert res.shape == (2,)
    assert res[0] < 1e-4
    assert res[1] > 0.2


def test_solutions_do_not_depend_on_the_batch(ik):
    rng = np.random.default_rng(2)
    targets = ik.forward(HOME_Q + rng.normal(0, 0.2, (5, 7)))
    together = ik.solve(targets, HOME_Q, iterations=40).q
    alone = np.stack([ik.solve(targets[i], HOME_Q, iterations=40).q for i in range(5)])
    np.testing.assert_allclose(together, alone, atol=1e-9)  # converged targets stop: no extra iterations


def test_bad_poses_name_the_field(ik):
    bad = ik.forward(HOME_Q).copy()
    bad[0, 3] = np.nan
    with pytest.raises(ValueError, match="poses"):
        ik.solve(bad, HOME_Q)
