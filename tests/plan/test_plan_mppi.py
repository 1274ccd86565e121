"""MPPI on analytic problems with hand-written dynamics, its weights, schedule, warm start and episode loop."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from pointworld.plan.config import CPU, PAPER, CostWeights, MPPIConfig, mppi_profile
from pointworld.plan.costs import TaskPoints
from pointworld.plan.mppi import importance_weights, plan_mppi, run_episode, shift_nominal
from pointworld.plan.splines import SplineBasis
from pointworld.types import SceneState

NO_PULL = CostWeights(proximity=0.0, path_length=0.002)


def _scene(points: np.ndarray) -> SceneState:
    n = len(points)
    return SceneState(points.astype(np.float32), np.zeros((n, 3), np.float32),
                      np.tile(np.float32([0, 0, 1]), (n, 1)), np.ones(n, bool))  # fmt: skip


def carried(scene, cands):
    """Point mass held by the gripper: it moves with the TCP."""
    tcp = cands.poses[:, 1:, :3, 3]  # (K, L, 3)
    return (tcp[:, :, None] + scene.points[None, None]).astype(np.float32)


def pushed(scene, cands, radius=0.02):
    """Point masses on a line pushed along +x by the TCP: x = max(x0, running max of tcp_x + radius)."""
    tcp_x = cands.poses[:, 1:, 0, 3]  # (K, L)
    front = np.maximum.accumulate(tcp_x, axis=1) + radius
    pos = np.broadcast_to(scene.points[None, None], (*tcp_x.shape, *scene.points.shape)).copy()
    pos[..., 0] = np.maximum(pos[..., 0], front[..., None])
    return pos.astype(np.float32)


def test_mppi_reaches_the_goal_of_a_carried_point_mass():
    scene = _scene(np.zeros((1, 3)))
    goal = np.array([[0.15, -0.10, 0.05]])
    task = TaskPoints(np.array([0]), goal, np.zeros((1, 3)))
    cfg = dataclasses.replace(CPU, weights=NO_PULL)
    res = plan_mppi(scene, np.eye(4), 1.0, carried, task, cfg)
    assert np.linalg.norm(res.predicted[-1, 0] - goal[0]) < 0.01
    # the optimum is the straight segment: path length within 40 % of |goal|
    assert res.costs["path_length"] < 1.4 * np.linalg.norm(goal)
    assert res.candidates_evaluated == cfg.iterations * cfg.num_samples + 1
    assert len(res.log) == cfg.iterations and res.log[-1]["cost_min"] <= res.log[0]["cost_min"]


def test_mppi_finds_the_push_that_puts_the_point_on_its_goal():
    # a point at x = 0.05 must be pushed to x = 0.17: the TCP has to end exactly at 0.15 (the known optimum)
    scene = _scene(np.array([[0.05, 0.0, 0.0]]))
    task = TaskPoints(np.array([0]), np.array([[0.17, 0.0, 0.0]]), scene.points.astype(float))
    cfg = dataclasses.replace(CPU, rotate=False, weights=NO_PULL)
    res = plan_mppi(scene, np.eye(4), 1.0, pushed, task, cfg)
    assert abs(res.predicted[-1, 0, 0] - 0.17) < 0.005
    assert abs(res.plan.poses[0, :, 0, 3].max() - 0.15) < 0.005
    np.testing.assert_allclose(res.plan.poses[0, :, :3, :3], np.tile(np.eye(3), (cfg.horizon + 1, 1, 1)))


def test_weights_depend_only_on_normalised_costs():
    J = np.array([0.3, 0.1, 0.2, 0.1 + 0.05 * 0.2])
    w = importance_weights(J, beta=0.05)
    np.testing.assert_allclose(importance_weights(1000 * J + 7, 0.05), w)
    assert np.isclose(w.sum(), 1.0) and np.isclose(w[3] / w[1], np.exp(-1.0))  # 5 % of the range above best


def test_sigma_schedule_and_profiles():
    assert PAPER.sigma(0) == 0.5 and np.isclose(PAPER.sigma(19), 0.05)
    assert np.isclose(PAPER.sigma(10) / PAPER.sigma(9), PAPER.sigma(1) / PAPER.sigma(0))  # geometric
    lin = dataclasses.replace(PAPER, schedule="linear")
    assert np.isclose(lin.sigma(10) - lin.sigma(9), lin.sigma(1) - lin.sigma(0))
    assert (PAPER.num_knots, PAPER.degree, PAPER.num_samples, PAPER.beta, PAPER.ema, PAPER.iterations,
            PAPER.horizon, PAPER.window) == (4, 3, 256, 0.05, 0.9, 20, 30, 10)  # fmt: skip
    assert mppi_profile("cpu") is CPU
    replan = dataclasses.replace(PAPER, replan_iterations=5).for_replan()
    assert replan.iterations == 5 and np.isclose(replan.sigma(0), PAPER.sigma(15))
    assert np.isclose(replan.sigma(4), PAPER.sigma(19))  # the warm start continues the full plan's schedule
    with pytest.raises(ValueError, match="profile"):
        mppi_profile("gpu")
    with pytest.raises(ValueError, match="mppi.beta"):
        MPPIConfig(beta=0.0)


def test_shift_nominal_rebases_the_remaining_path_on_a_shorter_horizon():
    cfg = PAPER
    u = torch.zeros(cfg.num_knots, 6, dtype=torch.float64)
    u[:, 0] = torch.tensor([0.5, 1.0, 1.5, 2.0])  # a steady +x motion
    shifted = shift_nominal(u, 10, cfg)
    old = SplineBasis.for_config(cfg).offsets(u[None])[0, :, 0]  # (31,)
    new = SplineBasis.for_config(dataclasses.replace(cfg, horizon=20)).offsets(shifted[None])[0, :, 0]  # (21,)
    assert abs(float(new[0])) < 1e-9
    # the shifted plan continues the old one from frame 10 to its end (up to the least-squares fit)
    assert torch.allclose(new, old[10:] - old[10], atol=0.05)
    with pytest.raises(ValueError, match="steps"):
        shift_nominal(u, 30, cfg)


class PointEnv:
    """An env whose 'world' is one point mass carried by the TCP (execute moves it exactly)."""

    def __init__(self):
        self.pose = np.eye(4)
        self.executed = []

    def tcp_pose(self):
        return self.pose.copy()

    def openness(self):
        return 1.0

    def execute(self, poses, openness):
        self.executed.append(len(poses))
        self.pose = poses[-1].copy()
        return {"steps": len(poses)}


def test_episode_open_loop_and_replanning_execute_the_whole_horizon():
    goal = np.array([[0.1, 0.1, 0.0]])
    cfg = dataclasses.replace(CPU, weights=NO_PULL, iterations=4)

    def observe(env):  # the point rides at the TCP
        tcp = env.tcp_pose()[:3, 3]
        return _scene(tcp[None]), TaskPoints(np.array([0]), goal, tcp[None])

    def rel(scene, cands):  # point at the TCP
        return cands.poses[:, 1:, None, :3, 3].astype(np.float32)

    env = PointEnv()
    open_loop = run_episode(env, _scene(np.zeros((1, 3))), TaskPoints(np.array([0]), goal, np.zeros((1, 3))), rel, cfg)
    assert len(open_loop.plans) == 1 and env.executed == [30]
    env2 = PointEnv()
    scene, task = observe(env2)
    replan = run_episode(env2, scene, task, rel, cfg, replan_every=10, observe=observe)
    assert len(replan.plans) == 3 and env2.executed == [10, 10, 10]
    assert [len(p.predicted) for p in replan.plans] == [30, 20, 10]  # shrinking horizon
    assert np.linalg.norm(env2.pose[:3, 3] - goal[0]) < np.linalg.norm(goal[0])  # moved toward the goal
    with pytest.raises(ValueError, match="observe"):
        run_episode(PointEnv(), scene, task, rel, cfg, replan_every=10)
