"""The lossless compact shard encoding: exact round trips, mixed folders, damage detection."""

from __future__ import annotations

import io

import numpy as np
import pytest
from tests.conftest import random_raw_clip

from pointworld.data.flow_codec import compact_fields, decode_member, encode_member, expand_fields
from pointworld.data.shards import ShardWriter, decode_clip, encode_clip, read_shards, scan_shard


def _npy(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=False)
    return buf.getvalue()


@pytest.mark.parametrize("dtype", ["<f4", ">f4", "<f8", "<u2", "bool"])
def test_members_round_trip_bit_exactly(dtype, rng):
    flows = rng.normal(size=(11, 500, 3)).astype(np.float32)
    flows[1:, :400] = flows[0, :400]  # static points: exact zeros after the XOR
    flows[1:, 400:] += np.cumsum(rng.normal(scale=1e-3, size=(10, 100, 3)), axis=0).astype(np.float32)
    flows[3, 7, 1] = np.nan  # odd bit patterns survive too
    flows[4, 8, 2] = -0.0
    flows[5, 9, 0] = np.float32(1e-42)  # subnormal
    data = _npy(flows.astype(dtype) if dtype[1] == "f" else (np.abs(np.nan_to_num(flows)) * 100).astype(dtype))
    payload = encode_member(data)
    assert decode_member(payload) == data
    if dtype == "<f4":
        assert payload[4] == 1 and len(payload) < len(data) / 3  # the XOR + shuffle path, and it pays
    assert decode_member(encode_member(b"not an npy at all")) == b"not an npy at all"


def make_clip(clip_id: str = "c0", seed: int = 0):
    return random_raw_clip(np.random.default_rng(seed), clip_id)


def test_a_clip_decodes_identically_from_plain_and_compact_records():
    clip = make_clip()
    plain = encode_clip(clip)
    compact = compact_fields(plain)
    assert any(name.endswith(".npy.z") for name in compact)
    assert expand_fields(compact) == plain
    a, b = decode_clip(clip.clip_id, plain), decode_clip(clip.clip_id, compact)
    for ca, cb in zip(a.cameras, b.cameras):
        assert ca.flows.tobytes() == cb.flows.tobytes() and np.array_equal(ca.view.depth, cb.view.depth)
    assert a.metadata == b.metadata and np.array_equal(a.robot.qpos, b.robot.qpos)


def test_a_folder_mixing_plain_and_compact_shards_reads_back_exactly(tmp_path):
    clips = [make_clip(f"c{i}", seed=i) for i in range(4)]
    with ShardWriter(tmp_path, prefix="s", max_clips_per_shard=2) as w:  # plain shard
        for c in clips[:2]:
            w.write(c)
    with ShardWriter(tmp_path, prefix="s", max_clips_per_shard=2, compact=True) as w:  # resumed, compact
        for c in clips[2:]:
            w.write(c)
    members = scan_shard(tmp_path / "s-000001.tar")
    assert "left_scene_flows.npy.z" in members["c2"] and "left_scene_flows.npy" in scan_shard(
        tmp_path / "s-000000.tar")["c0"]
    back = list(read_shards(tmp_path))
    assert [c.clip_id for c in back] == [c.clip_id for c in clips]
    for orig, got in zip(clips, back):
        assert encode_clip(got) == encode_clip(orig)  # the stored form is lossless: same bytes re-encoded


def test_damaged_compact_members_raise_value_errors_naming_the_member():
    payload = encode_member(_npy(np.zeros((3, 4, 3), np.float32)))
    with pytest.raises(ValueError, match="flows.npy.z: damaged"):
        decode_member(payload[:-3], "flows.npy.z")
    with pytest.raises(ValueError, match="not a compact member"):
        decode_member(b"XXXX" + payload[4:], "flows.npy.z")
    with pytest.raises(ValueError, match="both plain and compact"):
        expand_fields({"a.npy": b"1", "a.npy.z": payload})
