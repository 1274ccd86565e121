"""The official WebDataset layout: decoding matches what the release's loader fed its model; round trips."""

from __future__ import annotations

import io
import json
import tarfile

import numpy as np
import pytest
import torch
from fixture_data import SHARD, meta, reference, shard_array

from pointworld.cli import main as cli_main
from pointworld.data.official_shards import (
    decode_record,
    encode_record,
    from_raw_clip,
    is_official_layout,
    read_official_shard,
    to_raw_clip,
    write_official_shard,
)
from pointworld.data.shards import ShardWriter, read_shards
from pointworld.types import CameraFlows, CameraIntrinsics, RawClip, RGBDView, RobotTrajectory


def _clips() -> dict[str, object]:
    return {c.key: c for c in read_official_shard(SHARD)}


def _original_members() -> dict[str, dict[str, bytes]]:
    out: dict[str, dict[str, bytes]] = {}
    with tarfile.open(SHARD) as tar:
        for m in tar:
            key, field = m.name.split(".", 1)
            out.setdefault(key, {})[field] = tar.extractfile(m).read()
    return out


@pytest.mark.parametrize("clip", ["clip0", "clip1"])
def test_decoded_points_are_what_the_official_loader_fed_the_model(clip):
    ref, m = reference(), meta()["clips"][clip]
    rec = _clips()[m["key"]]
    shift = ref[f"{clip}/in/shift_amount"].numpy()
    cam_idx = ref[f"{clip}/sel/scene_src_camera"].numpy()
    pt_idx = ref[f"{clip}/sel/scene_src_point"].numpy()
    cams = [rec.camera(s) for s in m["camera_order_serials"]]
    assert [c.scene_flows.shape[1] for c in cams] == m["camera_point_counts"]
    flows0 = [c.flows()[0] for c in cams]  # (N_cam, 3) per camera
    pos = np.stack([flows0[c][p] for c, p in zip(cam_idx, pt_idx)])
    feat = ref[f"{clip}/in/scene_features_raw"].numpy()
    np.testing.assert_allclose(pos + shift, ref[f"{clip}/in/scene_coord0"].numpy(), atol=2e-6, rtol=0)
    colours = np.stack([cams[c].scene_colors[0, p] for c, p in zip(cam_idx, pt_idx)]).astype(np.float32) / 255
    np.testing.assert_array_equal(colours, feat[:, 3:6])
    normals0 = [c.normals()[0] for c in cams]
    normals = np.stack([normals0[c][p] for c, p in zip(cam_idx, pt_idx)])
    np.testing.assert_array_equal(normals, feat[:, 6:9])
    np.testing.assert_array_equal(np.broadcast_to(rec.gripper_open.astype(np.float32), (len(pos), 11)), feat[:, 9:20])
    for c, cam in enumerate(cams):
        np.testing.assert_array_equal(cam.rgb(), ref[f"{clip}/in/cam{c}_initial_rgb"].numpy())
        np.testing.assert_array_equal(cam.intrinsic, ref[f"{clip}/in/cam{c}_intrinsic"].numpy())
        # The loader's extrinsic is world -> camera for the centred frame (world + shift).
        moved = cam.extrinsic.astype(np.float64).copy()
        moved[:3, 3] -= moved[:3, :3] @ shift
        np.testing.assert_allclose(moved, ref[f"{clip}/in/cam{c}_extrinsic"].numpy(), atol=2e-6, rtol=0)


def test_decoded_arrays_equal_the_stored_members():
    """flows (float16 -> float32), visibility, depth-valid flags and depth in metres, member by member."""
    key = meta()["clips"]["clip1"]["key"]
    cam = _clips()[key].camera("camera_29838012")
    p = f"{key}.camera_29838012_"
    np.testing.assert_array_equal(cam.flows(), shard_array(p + "scene_flows.npy").astype(np.float32))
    np.testing.assert_array_equal(cam.scene_visibility, shard_array(p + "scene_visibility.npy"))
    assert cam.scene_visibility[1:].mean() < 1.0 and cam.scene_visibility[0].all()  # the fixture drops 3% for t > 0
    np.testing.assert_array_equal(cam.scene_depth_valid_mask, shard_array(p + "scene_depth_valid_mask.npy"))
    np.testing.assert_array_equal(cam.depth(), shard_array(p + "initial_depth.npy").astype(np.float32) / 1000)
    # the push clip: the red box moves +3 cm in y over the clip, which the flows carry
    moved = np.linalg.norm(cam.flows()[-1] - cam.flows()[0], axis=1)
    assert moved.max() > 0.02


def test_read_write_round_trip_is_exact(tmp_path):
    original = _original_members()
    out = tmp_path / "copy.tar"
    assert write_official_shard(out, read_official_shard(SHARD)) == 2
    again = {c.key: encode_record(c) for c in read_official_shard(out)}
    assert again.keys() == original.keys()
    for key in original:
        assert again[key] == original[key], key  # every member, byte for byte
    assert is_official_layout(out) and is_official_layout(tmp_path)


def test_export_import_through_our_shards_is_exact(tmp_path):
    """official -> our RawClip -> our shard format -> RawClip -> official gives the same records."""
    original = _original_members()
    with ShardWriter(tmp_path / "ours") as writer:
        for rec in read_official_shard(SHARD):
            writer.write(to_raw_clip(rec))
    assert not is_official_layout(tmp_path / "ours")
    back = {}
    for clip in read_shards(tmp_path / "ours"):
        rec = from_raw_clip(clip)
        back[rec.key] = encode_record(rec)
    for key in original:
        assert back[key] == original[key], key


def test_raw_clip_frames_and_units():
    rec = _clips()[meta()["clips"]["clip0"]["key"]]
    raw = to_raw_clip(rec)
    cam = raw.cameras[0]
    # T_world_cam is the inverse of the stored world -> camera extrinsic: a camera-frame point lands in the world.
    world = cam.flows[0, :5].astype(np.float64)
    in_cam = (rec.camera(cam.name).extrinsic.astype(np.float64) @ np.c_[world, np.ones(5)].T).T[:, :3]
    np.testing.assert_allclose((cam.view.T_world_cam @ np.c_[in_cam, np.ones(5)].T).T[:, :3], world, atol=1e-6)
    assert raw.robot.embodiment == "droid_panda_2f85" and raw.robot.qpos.shape == (11, 7)
    assert ((raw.robot.gripper >= 0) & (raw.robot.gripper <= 1)).all()


def _our_clip(rng: np.random.Generator) -> RawClip:
    T, n, h, w = 11, 40, 18, 32
    intr = CameraIntrinsics(30.0, 30.0, 16.0, 9.0, w, h)
    pose = np.eye(4)
    pose[:3, 3] = [0.5, -0.2, 0.8]
    yy, xx = np.mgrid[0:h, 0:w]
    rgb = np.stack([xx * 255 // (w - 1), yy * 255 // (h - 1), np.full_like(xx, 128)], -1).astype(np.uint8)
    view = RGBDView("front", rgb,
                    rng.uniform(0.3, 2.0, (h, w)).astype(np.float32), intr, pose)  # fmt: skip
    normals = rng.normal(size=(n, 3)).astype(np.float32)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    flows = (rng.uniform(-0.5, 0.5, (1, n, 3)) + np.linspace(0, 0.05, T)[:, None, None]).astype(np.float32)
    cam = CameraFlows(view, flows, rng.integers(0, 256, (n, 3), dtype=np.uint8), normals,
                      rng.random((T, n)) > 0.1, rng.random(n) > 0.05)  # fmt: skip
    qpos = np.tile([0.0, -0.5, 0.0, -2.0, 0.0, 1.6, 0.8], (T, 1)) + np.linspace(0, 0.2, T)[:, None]
    robot = RobotTrajectory("droid_panda_2f85", qpos, np.linspace(1, 0.2, T, dtype=np.float32)[:, None])
    return RawClip("ours-0", "real", (cam,), robot)


def test_export_of_our_clip_quantises_and_then_round_trips(tmp_path):
    ours = _our_clip(np.random.default_rng(0))
    exported = from_raw_clip(ours)
    write_official_shard(tmp_path / "ours.tar", [exported])
    imported = to_raw_clip(next(read_official_shard(tmp_path / "ours.tar")))
    cam0, cam1 = ours.cameras[0], imported.cameras[0]
    np.testing.assert_allclose(cam1.flows, cam0.flows, atol=5e-4)  # float16 at < 1 m
    np.testing.assert_allclose(cam1.normals, cam0.normals, atol=0.5 / 127 + 1e-6)
    np.testing.assert_allclose(cam1.view.depth, cam0.view.depth, atol=0.5e-3 + 1e-6)
    np.testing.assert_allclose(cam1.view.T_world_cam, cam0.view.T_world_cam, atol=1e-6)
    np.testing.assert_array_equal(cam1.visibility, cam0.visibility)
    np.testing.assert_array_equal(cam1.colors, cam0.colors)
    np.testing.assert_allclose(imported.robot.gripper, ours.robot.gripper, atol=1e-6)
    assert np.abs(cam1.view.rgb.astype(int) - cam0.view.rgb.astype(int)).mean() < 3  # JPEG quality 95
    # After the one quantisation, export -> import -> export writes the same record.
    assert encode_record(from_raw_clip(imported)) == encode_record(exported)


def test_pickled_members_are_refused():
    fields = _original_members()[meta()["clips"]["clip0"]["key"]]
    fields["camera_20521388_scene_mesh_trajectories.pyd"] = b"\x80\x04N."
    with pytest.raises(ValueError, match="pickled members"):
        decode_record("k", fields)


def test_missing_member_is_named():
    fields = _original_members()[meta()["clips"]["clip0"]["key"]]
    del fields["camera_29838012_extrinsic.npy"]
    with pytest.raises(ValueError, match="camera_29838012_extrinsic.npy"):
        decode_record("k", fields)


def test_webdataset_library_reads_an_exported_shard(tmp_path):
    import webdataset as wds

    write_official_shard(tmp_path / "x.tar", [from_raw_clip(_our_clip(np.random.default_rng(1)))])
    sample = next(iter(wds.WebDataset(str(tmp_path / "x.tar"), shardshuffle=False)))
    assert sample["__key__"] == "ours-0"
    flows = np.load(io.BytesIO(sample["front_scene_flows.npy"]))
    assert flows.dtype == np.float16 and flows.shape == (11, 40, 3)
    assert torch.from_numpy(np.load(io.BytesIO(sample["gripper_open.npy"]))).dtype == torch.bool


def test_cli_data_export_official(tmp_path, capsys):
    clips = [_our_clip(np.random.default_rng(s)) for s in range(3)]
    with ShardWriter(tmp_path / "ours") as writer:
        for i, clip in enumerate(clips):
            clip.clip_id = f"ours-{i}"
            writer.write(clip)
    argv = ["data", "export", str(tmp_path / "ours"), str(tmp_path / "off"), "--format", "official"]
    assert cli_main(argv + ["--max-clips-per-shard", "2", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["shards"] == 2
    back = [c for f in sorted((tmp_path / "off").glob("official-*.tar")) for c in read_official_shard(f)]
    assert [c.key for c in back] == ["ours-0", "ours-1", "ours-2"]
    assert encode_record(back[1]) == encode_record(from_raw_clip(clips[1]))
    assert is_official_layout(tmp_path / "off")


def test_our_dataset_reads_an_official_folder_directly(tmp_path):
    """ShardDataset detects the layout: our preprocessing and models can train/evaluate on released shards."""
    from pointworld.data.dataset import ShardDataset
    from pointworld.data.official_shards import OfficialShardIndex

    (tmp_path / "test").mkdir()
    write_official_shard(tmp_path / "test" / "test-rank00-000000.tar", read_official_shard(SHARD))
    index = OfficialShardIndex(tmp_path)
    assert len(index) == 2 and index.clip_ids[0] == "FIXTURE-0000synt-2026-01-01-00h-00m-00s-100-111"
    assert encode_record(index.read_official(1)) == _original_members()[index.locate(1)[1]]
    ds = ShardDataset(tmp_path, shuffle=False, augment=False)
    clips = list(ds)
    assert len(clips) == 2 and clips[0].robot.num_frames == 11
    assert clips[0].future_positions.shape[0] == 10 and clips[0].scene.points.shape[0] > 100


def test_viewer_opens_an_official_folder(tmp_path):
    from pointworld.data.opening import open_index

    write_official_shard(tmp_path / "x.tar", read_official_shard(SHARD))
    index = open_index(tmp_path)
    assert len(index) == 2 and index.read(0).cameras[0].view.rgb.shape == (180, 320, 3)
