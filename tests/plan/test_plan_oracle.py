"""Oracle dynamics: its flows are the simulator's, i.e. equal a direct execution of the same candidate."""

from __future__ import annotations

import numpy as np
import pytest

from pointworld.plan.candidates import Candidates
from pointworld.plan.oracle import OracleDynamics
from tests.plan.arm_env import fresh, push_box_env


def _candidates(env, L=10):
    """Candidate 0 pushes the box along the family's push direction; candidate 1 moves up, away from it."""
    start = env.tcp_pose()
    d = np.asarray(env.facts["push_dir"])
    poses = np.repeat(start[None, None], 2, axis=0).repeat(L + 1, axis=1)
    s = np.linspace(0.0, 1.0, L + 1)[:, None]
    poses[0, :, :3, 3] += s * 0.09 * d  # 9 mm per frame: within the 5 mm / tick limit, so no slow-down
    poses[1, :, :3, 3] += s * np.array([0.0, 0.0, 0.08])
    return Candidates(poses, np.zeros((2, L + 1)))


def test_oracle_flows_equal_a_direct_simulation():
    env = fresh(push_box_env())
    scene, ids = env.capture()
    cands = _candidates(env)
    state = env.save_state()
    pred = OracleDynamics(env, chunk=1)(scene, cands)  # (K, L, N, 3)
    assert pred.shape == (2, 10, scene.num_points, 3)
    np.testing.assert_array_equal(env.save_state(), state)  # the env is left where it was
    box = ids == env.object_names.index("box")
    attach = env.attachments_for(scene.points)
    for k in range(2):
        env.restore_state(state)
        direct = []
        out = env.execute(cands.poses[k, 1:], cands.openness[k, 1:])
        assert len(out["ticks"]) == 20
        # Re-simulate frame by frame to read every frame's positions.
        env.restore_state(state)
        from pointworld.plan.executor import ExecutorConfig, steps_per_tick

        steps = steps_per_tick(env.model.opt.timestep, ExecutorConfig())
        for s, q in enumerate(out["q_targets"]):
            env.set_targets(q, 0.0)
            env.step_tick(steps)
            if s in out["frame_end"]:
                direct.append(env.point_positions(attach))
        np.testing.assert_allclose(pred[k], np.stack(direct), atol=1e-5)
    # The pushing candidate moved the box, the other did not; the table never moves.
    moved = np.linalg.norm(pred[:, -1] - scene.points, axis=-1)
    assert moved[0, box].mean() > 0.01
    assert moved[1, box].max() < 0.002
    assert moved[:, ids == 0].max() < 1e-6


def test_oracle_refuses_points_it_did_not_capture():
    env = fresh(push_box_env())
    scene, _ = env.capture()
    from dataclasses import replace

    moved = replace(scene, points=scene.points + 0.05, source_points=scene.source_points + 0.05)
    with pytest.raises(ValueError, match="points"):
        OracleDynamics(env)(moved, _candidates(env, L=2))
