"""Our shards are plain WebDataset tars: the `webdataset` library reads them without our code."""

from __future__ import annotations

import io

import numpy as np
import webdataset as wds
from tests.conftest import random_raw_clip

from pointworld.data.shards import ShardWriter, load_manifest


def test_webdataset_library_reads_our_shards(tmp_path, rng):
    clips = [random_raw_clip(rng, f"clip{i}") for i in range(3)]
    with ShardWriter(tmp_path, max_clips_per_shard=2) as writer:
        for clip in clips:
            writer.write(clip)
    shards = [str(tmp_path / s["file"]) for s in load_manifest(tmp_path)["shards"]]
    samples = list(wds.WebDataset(shards, shardshuffle=False))
    assert [s["__key__"] for s in samples] == [c.clip_id for c in clips]
    for sample, clip in zip(samples, clips):
        for camera in clip.cameras:
            flows = np.load(io.BytesIO(sample[f"{camera.name}_scene_flows.npy"]), allow_pickle=False)
            np.testing.assert_array_equal(flows, camera.flows)
        qpos = np.load(io.BytesIO(sample["robot_qpos.npy"]), allow_pickle=False)
        np.testing.assert_array_equal(qpos, clip.robot.qpos)
