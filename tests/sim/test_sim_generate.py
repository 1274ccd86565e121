"""The generator: same seed -> same shard bytes (any worker count), and interrupted runs resume."""

from __future__ import annotations

import json

import numpy as np

from pointworld.cli import main
from pointworld.data.shards import read_shards
from pointworld.sim.clip import category_for_index, clip_id_for
from pointworld.sim.generate import generate


def _shard_hashes(manifest):
    return [(s["file"], s["sha256"]) for s in manifest["shards"]]


def test_same_seed_gives_identical_shards_in_process_and_with_workers(tmp_path):
    a = generate(tmp_path / "a", 2, seed=5, workers=0, progress=False)
    b = generate(tmp_path / "b", 2, seed=5, workers=2, progress=False)
    assert _shard_hashes(a) == _shard_hashes(b)
    assert a["num_clips"] == 2
    clips = list(read_shards(tmp_path / "a"))
    assert [c.clip_id for c in clips] == [clip_id_for(5, 0), clip_id_for(5, 1)]
    assert [c.metadata["category"] for c in clips] == [category_for_index(0), category_for_index(1)]
    for c in clips:
        assert c.domain == "sim" and c.robot.embodiment == "free_2f85"
        assert c.robot.qpos.shape == (11, 13) and c.robot.gripper.shape == (11, 1)
        assert len(c.cameras) == 3 and all(cam.flows.shape[0] == 11 for cam in c.cameras)
    s = a["summary"]
    assert s["clips"] == 2 and s["acceptance_rate"] > 0
    assert set(s["time_shares"]) == {"physics", "rendering", "flows"}
    assert abs(sum(s["time_shares"].values()) - 1) < 1e-9
    # The preview command draws a stored clip (PNG and GIF).
    png = tmp_path / "preview.png"
    assert main(["sim", "preview", "--data", str(tmp_path / "a"), "--clip", clip_id_for(5, 1), "--out", str(png),
                 "--video"]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.with_suffix(".gif").read_bytes()[:3] == b"GIF"
    assert main(["sim", "preview", "--data", str(tmp_path / "a"), "--clip", "nope", "--out", str(png)]) == 2


def test_interrupted_run_resumes_without_duplicates_or_changes(tmp_path):
    out = tmp_path / "run"
    first = generate(out, 2, seed=9, workers=0, progress=False)
    before = _shard_hashes(first)
    old = {c.clip_id: c.cameras[0].flows.copy() for c in read_shards(out)}
    second = generate(out, 4, seed=9, workers=0, progress=False)
    ids = [c.clip_id for c in read_shards(out)]
    assert ids == [clip_id_for(9, i) for i in range(4)]  # 4 unique clips, in index order
    assert _shard_hashes(second)[: len(before)] == before  # the first clips' shard is untouched
    for c in read_shards(out):
        if c.clip_id in old:
            np.testing.assert_array_equal(c.cameras[0].flows, old[c.clip_id])
    stats = json.loads((out / "manifest.json").read_text())["stats"]["generator"]
    assert stats["filter"]["accepted"] == 4 and sum(stats["categories"].values()) == 4
    # Asking again for what is there does nothing.
    third = generate(out, 4, seed=9, workers=0, progress=False)
    assert _shard_hashes(third) == _shard_hashes(second)
