"""Shard format: lossless round trip, deterministic bytes, manifest, corruption errors, writer resume."""

from __future__ import annotations

import hashlib
import io
import json
import os
import shutil
import tarfile
from pathlib import Path

import numpy as np
import pytest
from tests.conftest import random_raw_clip

from pointworld.data.shards import (
    MANIFEST_NAME,
    ShardWriter,
    encode_clip,
    list_clip_ids,
    load_manifest,
    read_shard,
    read_shards,
    verify_shards,
)
from pointworld.geometry.cameras import unproject_depth
from pointworld.types import RawClip


def make_clips(n: int, seed: int = 0) -> list[RawClip]:
    rng = np.random.default_rng(seed)
    return [
        random_raw_clip(rng, f"clip{i:03d}", domain="real" if i % 3 == 2 else "sim",
                        category=("rigid", "articulated", None)[i % 3])
        for i in range(n)
    ]


def write_all(out: Path, clips: list[RawClip], max_clips: int = 2, stats: dict | None = None) -> dict:
    with ShardWriter(out, max_clips_per_shard=max_clips) as writer:
        for clip in clips:
            writer.write(clip)
        return writer.close(stats=stats)


def quantized_depth(depth: np.ndarray) -> np.ndarray:
    mm = np.rint(depth.astype(np.float64) * 1000)
    mm[(depth > 0) & (mm == 0)] = 1
    return (mm.astype(np.uint16).astype(np.float32) / np.float32(1000)).astype(np.float32)


# ----------------------------------------------------------------------------------------------


def test_round_trip_is_lossless_with_documented_dtypes(tmp_path):
    clips = make_clips(3)
    write_all(tmp_path, clips, max_clips=2)
    back = list(read_shards(tmp_path))
    assert [c.clip_id for c in back] == [c.clip_id for c in clips]
    for orig, got in zip(clips, back):
        assert got.domain == orig.domain
        assert got.metadata == orig.metadata
        assert got.robot.embodiment == orig.robot.embodiment
        assert got.robot.qpos.dtype == np.float64 and np.array_equal(got.robot.qpos, orig.robot.qpos)
        assert got.robot.gripper.dtype == np.float32 and np.array_equal(got.robot.gripper, orig.robot.gripper)
        assert [c.name for c in got.cameras] == [c.name for c in orig.cameras]
        for a, b in zip(orig.cameras, got.cameras):
            assert b.flows.dtype == np.float32 and np.array_equal(b.flows, a.flows)
            assert b.colors.dtype == np.uint8 and np.array_equal(b.colors, a.colors)
            assert b.visibility.dtype == bool and np.array_equal(b.visibility, a.visibility)
            assert b.depth_valid.dtype == bool and np.array_equal(b.depth_valid, a.depth_valid)
            # normals are stored as float16: equal to the float16-rounded input, within the doc's bound
            assert b.normals.dtype == np.float32
            assert np.array_equal(b.normals, a.normals.astype(np.float16).astype(np.float32))
            assert np.abs(b.normals - a.normals).max() <= 2.0**-12
            va, vb = a.view, b.view
            assert vb.rgb.dtype == np.uint8 and np.array_equal(vb.rgb, va.rgb)
            assert vb.intrinsics == va.intrinsics
            assert vb.T_world_cam.dtype == np.float64 and np.array_equal(vb.T_world_cam, va.T_world_cam)
            assert np.array_equal(vb.depth_valid, va.depth_valid)
            assert vb.depth.dtype == np.float32 and np.array_equal(vb.depth, quantized_depth(va.depth))
            assert np.abs(vb.depth - va.depth)[va.depth >= 0.0005].max() <= 0.0005 + 1e-6
            assert np.array_equal(vb.depth > 0, va.depth > 0)  # tiny positive depths stay valid
            if va.segmentation is None:
                assert vb.segmentation is None
            else:
                assert vb.segmentation.dtype == np.int32 and np.array_equal(vb.segmentation, va.segmentation)
            # back-projection moves by at most 0.5 mm times the pixel ray's length (module docstring)
            pa = unproject_depth(va.depth, va.intrinsics, va.T_world_cam)
            pb = unproject_depth(vb.depth, vb.intrinsics, vb.T_world_cam)
            u, v = np.meshgrid(np.arange(va.intrinsics.width), np.arange(va.intrinsics.height))
            ray = np.sqrt(((u - va.intrinsics.cx) / va.intrinsics.fx) ** 2
                          + ((v - va.intrinsics.cy) / va.intrinsics.fy) ** 2 + 1)
            ok = va.depth >= 0.0005
            err = np.linalg.norm(pa - pb, axis=-1)
            assert (err[ok] <= 0.0005 * ray[ok] + 1e-6).all()


def test_record_members_follow_the_release_style_keys(tmp_path):
    clip = make_clips(1)[0]
    write_all(tmp_path, [clip])
    with tarfile.open(tmp_path / "shard-000000.tar") as tar:
        names = tar.getnames()
        infos = tar.getmembers()
    assert names == sorted(names)
    for key in ("scene_flows", "scene_colors", "scene_normals", "scene_visibility", "scene_depth_valid_mask",
                "initial_rgb", "initial_depth", "intrinsic", "extrinsic"):
        assert f"clip000.left_{key}.npy" in names and f"clip000.head_{key}.npy" in names
    for key in ("robot_qpos.npy", "robot_gripper.npy", "robot_embodiment.txt", "domain.txt", "metadata.json"):
        assert f"clip000.{key}" in names
    assert "clip000.left_initial_segmentation.npy" in names
    assert "clip000.head_initial_segmentation.npy" not in names
    assert all(i.mtime == 0 and i.uid == 0 and i.gid == 0 and i.uname == "" for i in infos)


def test_same_clips_give_byte_identical_shards_and_a_correct_manifest(tmp_path):
    clips = make_clips(5)
    stats = {"accepted": 5, "rejected": {"arm_contact": 2}}
    m1 = write_all(tmp_path / "a", clips, max_clips=2, stats=stats)
    m2 = write_all(tmp_path / "b", make_clips(5), max_clips=2, stats=stats)
    files = sorted(p.name for p in (tmp_path / "a").glob("*.tar"))
    assert files == ["shard-000000.tar", "shard-000001.tar", "shard-000002.tar"]
    for name in files:
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()
    assert m1 == m2
    manifest = load_manifest(tmp_path / "a")
    assert manifest == json.loads(json.dumps(m1))
    assert manifest["num_clips"] == 5 and manifest["num_shards"] == 3
    assert [s["num_clips"] for s in manifest["shards"]] == [2, 2, 1]
    assert [cid for s in manifest["shards"] for cid in s["clip_ids"]] == [c.clip_id for c in clips]
    assert list_clip_ids(tmp_path / "a") == [c.clip_id for c in clips]
    for entry in manifest["shards"]:
        data = (tmp_path / "a" / entry["file"]).read_bytes()
        assert entry["bytes"] == len(data)
        assert entry["sha256"] == hashlib.sha256(data).hexdigest()
    assert manifest["total_bytes"] == sum(s["bytes"] for s in manifest["shards"])
    assert manifest["domains"] == {"real": 1, "sim": 4}
    assert manifest["categories"] == {"articulated": 2, "rigid": 2}
    assert manifest["stats"] == stats
    assert verify_shards(tmp_path / "a")["num_clips"] == 5
    # a different clip changes the bytes (the determinism test above could not pass by accident)
    write_all(tmp_path / "c", make_clips(5, seed=1), max_clips=2)
    assert (tmp_path / "c" / files[0]).read_bytes() != (tmp_path / "a" / files[0]).read_bytes()


def test_truncated_shard_raises_a_clear_value_error(tmp_path):
    write_all(tmp_path, make_clips(2), max_clips=2)
    path = tmp_path / "shard-000000.tar"
    data = path.read_bytes()
    with tarfile.open(path) as tar:
        boundary = tar.getmembers()[5].offset  # a cut exactly between two members
        end = tar.offset  # where the end-of-archive marker (two zero blocks) starts
    for cut in (len(data) // 2, boundary, end, end + 512):
        path.write_bytes(data[:cut])
        with pytest.raises(ValueError, match=r"shard-000000\.tar: truncated"):
            list(read_shard(path))
        with pytest.raises(ValueError, match=r"shard-000000\.tar"):
            verify_shards(tmp_path)


def test_flipped_byte_is_a_checksum_error(tmp_path):
    write_all(tmp_path, make_clips(3), max_clips=2)
    path = tmp_path / "shard-000001.tar"
    data = bytearray(path.read_bytes())
    with tarfile.open(path) as tar:
        flows = next(m for m in tar.getmembers() if m.name.endswith("left_scene_flows.npy"))
    data[flows.offset_data + 200] ^= 0x40  # inside float data: still a well-formed tar and .npy
    path.write_bytes(bytes(data))
    assert len(list(read_shard(path))) == 1  # the tar itself cannot tell
    with pytest.raises(ValueError, match=r"shard-000001\.tar: checksum mismatch"):
        verify_shards(tmp_path)

    data[flows.offset_data + 200] ^= 0x40
    data[flows.offset + 3] ^= 0x01  # inside the member header: its checksum fails, the tar can tell
    path.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"shard-000001\.tar: truncated or corrupt tar"):
        list(read_shard(path))


def _write_raw_tar(path: Path, records: dict[str, dict[str, bytes]]) -> None:
    with tarfile.open(path, "w") as tar:
        for key, fields in records.items():
            for field in sorted(fields):
                info = tarfile.TarInfo(f"{key}.{field}")
                info.size = len(fields[field])
                tar.addfile(info, io.BytesIO(fields[field]))


def _npy(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, array)
    return buf.getvalue()


def test_missing_key_bad_shape_and_garbage_are_named(tmp_path):
    clip = make_clips(1)[0]
    path = tmp_path / "bad.tar"

    fields = encode_clip(clip)
    del fields["head_scene_flows.npy"]
    _write_raw_tar(path, {"clip000": fields})
    with pytest.raises(ValueError, match=r"bad\.tar: clip clip000: missing key 'head_scene_flows\.npy'"):
        list(read_shard(path))

    fields = encode_clip(clip)
    fields["left_scene_colors.npy"] = _npy(np.zeros((5, 3), np.uint8))
    _write_raw_tar(path, {"clip000": fields})
    with pytest.raises(ValueError, match=r"clip000: left_scene_colors\.npy has bad array shape \(5, 3\)"):
        list(read_shard(path))

    fields = encode_clip(clip)
    fields["robot_qpos.npy"] = b"\x93NUMPY garbage"
    _write_raw_tar(path, {"clip000": fields})
    with pytest.raises(ValueError, match=r"clip000: robot_qpos\.npy is not a valid \.npy array"):
        list(read_shard(path))

    fields = encode_clip(clip)
    fields["metadata.json"] = _npy(np.array([object()], dtype=object))  # pickled objects are refused
    fields["robot_gripper.npy"] = _npy(np.array([None, 1], dtype=object))
    _write_raw_tar(path, {"clip000": fields})
    with pytest.raises(ValueError, match=r"bad\.tar: clip clip000"):
        list(read_shard(path))

    path.write_bytes(b"this is not a tar file" * 100)
    with pytest.raises(ValueError, match=r"bad\.tar: truncated or corrupt tar"):
        list(read_shard(path))


def test_writer_refuses_bad_input(tmp_path):
    clips = make_clips(2)
    writer = ShardWriter(tmp_path / "w", max_clips_per_shard=4)
    writer.write(clips[0])
    with pytest.raises(ValueError, match="already in"):
        writer.write(clips[0])
    far = make_clips(1)[0]
    far.clip_id = "far"
    far.cameras[0].view.depth[0, 0] = 70.0
    with pytest.raises(ValueError, match=r"camera\[left\]\.view\.depth: depth 70\.000 m exceeds"):
        writer.write(far)
    wide = make_clips(1)[0]
    wide.clip_id = "wide"
    wide.cameras[1].view.rgb = wide.cameras[1].view.rgb.astype(np.int64)
    wide.cameras[1].view.rgb[0, 0, 0] = 300  # a uint8 cast would silently store 44
    with pytest.raises(ValueError, match=r"camera\[head\]\.view\.rgb: values must lie in 0\.\.255"):
        writer.write(wide)
    writer.write(clips[1])  # the failed writes left the writer usable
    writer.close()
    assert list_clip_ids(tmp_path / "w") == ["clip000", "clip001"]
    with pytest.raises(FileExistsError):
        ShardWriter(tmp_path / "w", max_clips_per_shard=4, resume=False)
    with pytest.raises(ValueError, match="max_clips_per_shard is 4"):
        ShardWriter(tmp_path / "w", max_clips_per_shard=3)


def test_writer_resumes_after_a_crash_without_duplicates(tmp_path):
    clips = make_clips(7)
    write_all(tmp_path / "ref", clips, max_clips=2)
    out = tmp_path / "run"

    pid = os.fork()
    if pid == 0:  # child: write 5 clips (2 full shards + 1 open), then die without any clean-up
        try:
            writer = ShardWriter(out, max_clips_per_shard=2)
            for clip in clips[:5]:
                writer.write(clip)
        finally:
            os._exit(0)
    os.waitpid(pid, 0)
    leftovers = [p.name for p in out.iterdir() if p.name.endswith(".tmp")]
    assert len(leftovers) == 1 and leftovers[0].startswith(".shard-000002.tar.")
    assert list_clip_ids(out) == [c.clip_id for c in clips[:4]]
    # a shard renamed into place whose manifest update never happened
    shutil.copy(out / "shard-000001.tar", out / "shard-000002.tar")

    writer = ShardWriter(out, max_clips_per_shard=2)
    assert writer.existing_clip_ids == {c.clip_id for c in clips[:4]}
    assert not any(p.name.endswith(".tmp") for p in out.iterdir())
    assert not (out / "shard-000002.tar").exists()
    for clip in clips:
        if clip.clip_id not in writer:
            writer.write(clip)
    writer.close()

    assert list_clip_ids(out) == [c.clip_id for c in clips]
    assert verify_shards(out)["num_clips"] == 7
    for p in sorted((tmp_path / "ref").iterdir()):
        assert (out / p.name).read_bytes() == p.read_bytes(), p.name
    assert (out / MANIFEST_NAME).read_text() == (tmp_path / "ref" / MANIFEST_NAME).read_text()


def test_exception_inside_writer_context_discards_the_open_shard(tmp_path):
    clips = make_clips(3)
    with pytest.raises(RuntimeError), ShardWriter(tmp_path, max_clips_per_shard=2) as writer:
        for clip in clips:
            writer.write(clip)
        raise RuntimeError("generator failed")
    assert sorted(p.name for p in tmp_path.iterdir()) == [MANIFEST_NAME, "shard-000000.tar"]
    assert list_clip_ids(tmp_path) == ["clip000", "clip001"]


def test_data_info_and_verify_commands(tmp_path, capsys):
    from pointworld.cli import main

    write_all(tmp_path, make_clips(3), max_clips=2, stats={"accepted": 3})
    assert main(["data", "info", str(tmp_path), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["num_shards"] == 2 and info["num_clips"] == 3
    assert info["domains"] == {"real": 1, "sim": 2} and info["stats"] == {"accepted": 3}
    assert info["shards"]["shard-000001.tar"]["num_clips"] == 1

    assert main(["data", "verify", str(tmp_path), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["ok"] is True

    path = tmp_path / "shard-000000.tar"
    path.write_bytes(path.read_bytes()[:3000])
    assert main(["data", "verify", str(tmp_path), "--json"]) == 1
    report = json.loads(capsys.readouterr().out)
    assert report["ok"] is False and "shard-000000.tar" in report["error"]
    assert main(["data", "verify", str(tmp_path)]) == 1
    assert "shard-000000.tar: size 3000 bytes" in capsys.readouterr().err

    assert main(["data", "info", str(tmp_path / "nowhere")]) == 2
    assert "not a shard folder" in capsys.readouterr().err
    # not a shard folder at all: bad input (exit 2), one error line naming the path, for both commands
    for command in ("info", "verify"):
        assert main(["data", command, str(tmp_path / "nowhere")]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "nowhere" in err and "not a shard folder" in err
