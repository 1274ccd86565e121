"""DROID raw layout reader on a small fake episode written in that layout."""

import json

import cv2
import numpy as np
import pytest

from pointworld.annotate.droid import droid_pose_to_matrix, read_droid_episode

h5py = pytest.importorskip("h5py")


def _fake_droid(folder, n=6, missing_stereo=False):
    serials = {"111": 1, "222": 1, "333": 0}  # two external ("varied") cameras, one hand camera
    (folder / "recordings" / "MP4").mkdir(parents=True)
    (folder / "metadata_x.json").write_text(json.dumps({"uuid": "lab+user+time", "building": "b1"}))
    K = np.array([[520.0, 0, 639.5], [0, 520.0, 359.5], [0, 0, 1]])
    with h5py.File(folder / "trajectory.h5", "w") as h5:
        obs = h5.create_group("observation")
        rs = obs.create_group("robot_state")
        rs["joint_positions"] = np.linspace(0, 1, n * 7).reshape(n, 7)
        rs["gripper_position"] = np.linspace(0, 1, n)
        ts = obs.create_group("timestamp")
        r = ts.create_group("robot_state")
        r["robot_timestamp_seconds"] = np.full(n, 1000, np.int64) + np.arange(n) // 15
        r["robot_timestamp_nanos"] = (np.arange(n) % 15) * 66_666_667
        cams = ts.create_group("cameras")
        ct, ex, ki = obs.create_group("camera_type"), obs.create_group("camera_extrinsics"), \
            obs.create_group("camera_intrinsics")
        for s, kind in serials.items():
            ct[s] = np.full(n, kind)
            ex[f"{s}_left"] = np.tile([0.1, 0.2, 0.3, 0.0, 0.0, np.pi / 2], (n, 1))
            ki[f"{s}_left"] = np.tile(K, (n, 1, 1))
            cams[f"{s}_estimated_capture"] = 1000_000.0 + np.arange(n) * 1000 / 15 + 2.0
    for s in serials:
        if missing_stereo and s == "222":
            continue
        vw = cv2.VideoWriter(str(folder / "recordings" / "MP4" / f"{s}-stereo.mp4"), cv2.VideoWriter_fourcc(*"mp4v"),
                             15, (256, 72))
        for i in range(n):
            frame = np.zeros((72, 256, 3), np.uint8)
            frame[:, :128] = (40 * i, 0, 200)  # left half blue-ish (BGR), right half green
            frame[:, 128:] = (0, 200, 0)
            vw.write(frame)
        vw.release()


def test_reads_droid_layout(tmp_path):
    _fake_droid(tmp_path / "ep")
    ep = read_droid_episode(tmp_path / "ep", width=64)
    assert ep.external_cameras == ["ext1", "ext2"] and ep.wrist_camera == "wrist"
    c = ep.cameras["ext1"]
    assert c.left.shape == (6, 36, 64, 3) and c.baseline == 0.12 and ep.cameras["wrist"].baseline == 0.063
    assert c.left[0, 5, 5, 2] < 60 and c.left[0, 5, 5, 0] > 150  # RGB order: left half was BGR (0, 0, 200)
    assert c.right[0, 5, 5, 1] > 150
    np.testing.assert_allclose(c.intrinsics.fx, 520.0 * 64 / 1280)
    np.testing.assert_allclose(c.T_base_cam, droid_pose_to_matrix(np.array([0.1, 0.2, 0.3, 0, 0, np.pi / 2])))
    np.testing.assert_allclose(np.diff(ep.robot_timestamps), 1 / 15, atol=1e-6)
    np.testing.assert_allclose(c.timestamps - ep.robot_timestamps, 0.002, atol=1e-6)
    assert ep.metadata["building"] == "b1"


def test_pipeline_reads_droid_at_the_configured_width(tmp_path):
    """AnnotateConfig.droid_width reaches the reader: resized with scaled intrinsics, or (None) as recorded."""
    from pointworld.annotate.pipeline import load_episode

    _fake_droid(tmp_path / "ep")
    for width, shape in ((64, (36, 64)), (None, (72, 128))):
        c = load_episode(tmp_path / "ep", width).cameras["ext1"]
        assert c.left.shape[1:3] == shape and (c.intrinsics.width, c.intrinsics.height) == shape[::-1]
        np.testing.assert_allclose(c.intrinsics.fx, 520.0 * shape[1] / 1280)


def test_missing_stereo_stream(tmp_path):
    _fake_droid(tmp_path / "ep", missing_stereo=True)
    with pytest.raises(ValueError, match="stereo stream missing for camera 222"):
        read_droid_episode(tmp_path / "ep")


def test_pose_convention():
    T = droid_pose_to_matrix(np.array([1.0, 2.0, 3.0, 0.0, 0.0, np.pi / 2]))
    np.testing.assert_allclose(T[:3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-12)  # yaw +90 deg
    np.testing.assert_allclose(T[:3, 3], [1, 2, 3])
