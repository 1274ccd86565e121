"""Each A.9.2 cost term against a hand computation."""

from __future__ import annotations

import numpy as np

from pointworld.plan.candidates import Candidates
from pointworld.plan.config import CostWeights
from pointworld.plan.costs import TaskPoints, evaluate_costs


def _poses(path: np.ndarray) -> np.ndarray:
    poses = np.tile(np.eye(4), (*path.shape[:2], 1, 1))
    poses[..., :3, 3] = path
    return poses


def test_every_term_equals_the_hand_computation():
    # one candidate, L = 2 steps, N = 3 scene points of which points 0 and 2 are task points
    path = np.array([[[0.0, 0, 0], [0.1, 0, 0], [0.1, 0.2, 0]]])  # (1, 3, 3): TCP moves 0.1 then 0.2 m
    poses = _poses(path)
    c, s = np.cos(0.5), np.sin(0.5)
    poses[0, 2, :3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]  # a 0.5 rad turn in the last step
    cands = Candidates(poses, np.ones((1, 3)))
    positions = np.zeros((1, 2, 3, 3))
    positions[0, 0] = [[0, 0, 0], [9, 9, 9], [1, 0, 0]]
    positions[0, 1] = [[0.1, 0, 0], [9, 9, 9], [1, 0.2, 0]]
    targets = np.array([[0.0, 0, 0], [1, 0, 0]])
    task = TaskPoints(indices=np.array([0, 2]), targets=targets, start=np.array([[0.5, 0, 0], [1, 0, 0]]))
    w = CostWeights(task=1.0, task_all=0.5, proximity=2.0, proximity_radius=0.1, path_length=3.0,
                    rotation_length=0.2, reachability=4.0)  # fmt: skip
    out = evaluate_costs(positions, cands, task, w, reachability=lambda p: np.full(len(p), 0.25))
    final = (0.5 * 0.1**2 + 0.5 * 0.2**2) / 2
    first = 0.0
    assert np.isclose(out.terms["task"][0], final)
    assert np.isclose(out.terms["task_all"][0], (first + final) / 2)
    # TCP distances to the nearest task point at the three frames: 0.5, 0.4, sqrt(0.4² + 0.2²); min beyond r
    d = min(0.5, 0.4, np.hypot(0.4, 0.2)) - 0.1
    assert np.isclose(out.terms["proximity"][0], 0.5 * d**2)
    assert np.isclose(out.terms["path_length"][0], 0.1 + 0.2 + 0.2 * 0.5)
    assert np.isclose(out.terms["reachability"][0], 0.25)
    expected = final + 0.5 * final / 2 + 2.0 * 0.5 * d**2 + 3.0 * 0.4 + 4.0 * 0.25
    assert np.isclose(out.total[0], expected)
    assert out.row(0)["total"] == float(out.total[0])


def test_proximity_is_zero_inside_the_radius_and_reachability_defaults_to_zero():
    poses = _poses(np.array([[[0.0, 0, 0], [0.02, 0, 0]]]))
    task = TaskPoints(np.array([0]), np.zeros((1, 3)), np.array([[0.03, 0, 0]]))
    out = evaluate_costs(np.zeros((1, 1, 1, 3)), Candidates(poses, np.ones((1, 2))), task, CostWeights())
    assert out.terms["proximity"][0] == 0.0 and out.terms["reachability"][0] == 0.0
