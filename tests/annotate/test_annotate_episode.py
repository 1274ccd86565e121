"""Episode layout: write/read round trip, time alignment, and bad episodes."""

import dataclasses

import numpy as np
import pytest

from pointworld.annotate.episode import align_episode, nearest_indices, read_episode, write_episode
from tests.annotate.helpers import tiny_episode


def test_round_trip(tmp_path):
    ep = tiny_episode(np.random.default_rng(0))
    write_episode(ep, tmp_path / "ep")
    back = read_episode(tmp_path / "ep")
    assert back.external_cameras == ["ext1", "ext2"] and back.wrist_camera == "wrist"
    np.testing.assert_array_equal(back.cameras["ext2"].right, ep.cameras["ext2"].right)
    np.testing.assert_array_equal(back.joint_positions, ep.joint_positions)
    assert back.cameras["ext1"].intrinsics == ep.cameras["ext1"].intrinsics


def test_nearest_indices_binary_search():
    stream = np.array([0.0, 0.1, 0.2, 0.3])
    idx, off = nearest_indices(np.array([-1.0, 0.04, 0.06, 0.26, 9.0]), stream)
    assert idx.tolist() == [0, 0, 1, 3, 3]
    np.testing.assert_allclose(off, [1.0, 0.04, 0.04, 0.04, 8.7])


def test_align_and_downsample():
    ep = tiny_episode(np.random.default_rng(1), n=12)
    al = align_episode(ep)
    assert al.reference == "ext1" and al.num_frames == 6
    # streams share frames here (offsets of a few ms), so frame k of the reference matches frame k everywhere
    for name in ep.cameras:
        assert al.frames[name].tolist() == [0, 2, 4, 6, 8, 10]
    np.testing.assert_array_equal(al.joints, ep.joint_positions[::2])


def test_missing_stream(tmp_path):
    ep = tiny_episode(np.random.default_rng(2))
    write_episode(ep, tmp_path / "ep")
    with np.load(tmp_path / "ep/cameras/ext2.npz") as z:
        np.savez(tmp_path / "ep/cameras/ext2.npz", timestamps=z["timestamps"], left=z["left"])
    with pytest.raises(ValueError, match=r"missing stream\(s\) \['right'\]"):
        read_episode(tmp_path / "ep")
    (tmp_path / "ep/robot.npz").unlink()
    with pytest.raises(ValueError, match="robot.npz: stream file missing"):
        read_episode(tmp_path / "ep")


def test_mismatched_timestamps():
    ep = tiny_episode(np.random.default_rng(3))
    ep.cameras["ext2"].timestamps = ep.cameras["ext2"].timestamps + 0.5  # a clock half a second off
    with pytest.raises(ValueError, match=r"cameras\[ext2\].timestamps: timestamps do not match"):
        align_episode(ep)
    ep = tiny_episode(np.random.default_rng(3))
    ep.robot_timestamps = ep.robot_timestamps * 1.5  # robot log at another rate: drifts out of sync
    with pytest.raises(ValueError, match="robot.timestamps: timestamps do not match"):
        align_episode(ep)


def test_nan_joints_and_bad_fields():
    ep = tiny_episode(np.random.default_rng(4))
    q = ep.joint_positions.copy()
    q[5, 2] = np.nan
    with pytest.raises(ValueError, match=r"robot.joint_positions: NaN/inf at 1 frames \(first \[5\]\)"):
        dataclasses.replace(ep, joint_positions=q)
    with pytest.raises(ValueError, match="strictly"):
        dataclasses.replace(ep, robot_timestamps=np.zeros(len(ep.robot_timestamps)))
    cam = ep.cameras["ext1"]
    with pytest.raises(ValueError, match=r"cameras\[ext1\].right: stream missing"):
        dataclasses.replace(cam, right=None)
    with pytest.raises(ValueError, match=r"cameras\[ext1\].T_base_cam"):
        dataclasses.replace(cam, T_base_cam=None)
