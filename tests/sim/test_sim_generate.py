"""The generator: same seed -> same shard bytes (any worker count), and interrupted runs resume."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from pointworld.cli import main
from pointworld.data.shards import read_shards
from pointworld.sim import generate as gen
from pointworld.sim.clip import ClipConfig, category_for_index, clip_id_for, make_clip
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
    assert set(s["time_shares"]) == {"physics", "rendering", "flows", "other"}
    assert abs(sum(s["time_shares"].values()) - 1) < 1e-9
    # The preview command draws a stored clip (PNG and GIF).
    png = tmp_path / "preview.png"
    assert main(["sim", "preview", "--data", str(tmp_path / "a"), "--clip", clip_id_for(5, 1), "--out", str(png),
                 "--video"]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.with_suffix(".gif").read_bytes()[:3] == b"GIF"
    assert main(["sim", "preview", "--data", str(tmp_path / "a"), "--clip", "nope", "--out", str(png)]) == 2


def test_interrupted_run_resumes_without_duplicates_or_changes(tmp_path, capsys):
    out = tmp_path / "run"
    first = generate(out, 2, seed=9, workers=0, progress=False)
    before = _shard_hashes(first)
    old = {c.clip_id: c.cameras[0].flows.copy() for c in read_shards(out)}
    capsys.readouterr()
    second = generate(out, 4, seed=9, workers=0, progress=True)
    bar = capsys.readouterr().err.replace("\r", "\n").strip().splitlines()[-1]
    assert "4/4" in bar and "clip/s" in bar and "s/clip" not in bar  # resumed at 2/4; rate in clips/s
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


def test_clip_time_buckets_account_for_all_of_its_time():
    tic = time.perf_counter()
    res = make_clip(4, 5, "negative")
    wall = time.perf_counter() - tic
    assert set(res.timings) == {"physics", "rendering", "flows", "other"}
    assert min(res.timings.values()) >= 0 and res.timings["physics"] > 0 and res.timings["rendering"] > 0
    assert abs(sum(res.timings.values()) - wall) < 0.02 * wall


def test_bad_generate_arguments_name_the_option(tmp_path, capsys):
    a_file = tmp_path / "file"
    a_file.write_text("x")
    base = ["sim", "generate", "--no-progress", "--workers", "0"]
    for extra, word in ((["--out", str(a_file), "--num-clips", "1"], "out"),
                        (["--out", str(tmp_path / "o"), "--num-clips", "0"], "num_clips"),
                        (["--out", str(tmp_path / "o"), "--num-clips", "1", "--workers", "-1"], "workers"),
                        (["--out", str(tmp_path / "o"), "--num-clips", "1", "--seed", "-3"], "seed")):
        assert main(base + extra) == 2
        err = capsys.readouterr().err
        assert f"error: {word}:" in err and "Traceback" not in err
        assert not (tmp_path / "o").exists()  # nothing was created for bad input


def test_run_killed_with_a_shard_open_resumes_to_the_uninterrupted_bytes(tmp_path, monkeypatch):
    monkeypatch.setattr(gen, "CLIPS_PER_SHARD", 2)
    cfg = ClipConfig(pixel_stride=4)
    reference = generate(tmp_path / "ref", 3, seed=2, workers=0, cfg=cfg, progress=False)
    real_update = gen._update_stats
    calls = []

    def interrupt_at_second_clip(stats, res):
        calls.append(res.clip.clip_id)
        if len(calls) == 2:
            raise KeyboardInterrupt  # Ctrl-C while clip 0 sits in the open, unfinished shard
        real_update(stats, res)

    out = tmp_path / "run"
    monkeypatch.setattr(gen, "_update_stats", interrupt_at_second_clip)
    with pytest.raises(KeyboardInterrupt):
        generate(out, 3, seed=2, workers=0, cfg=cfg, progress=False)
    monkeypatch.setattr(gen, "_update_stats", real_update)
    on_disk = json.loads((out / "manifest.json").read_text())
    assert on_disk["num_clips"] == 0 and not list(out.glob("*.tar"))  # the open shard was discarded
    resumed = generate(out, 3, seed=2, workers=0, cfg=cfg, progress=False)
    assert _shard_hashes(resumed) == _shard_hashes(reference)
    assert [c.clip_id for c in read_shards(out)] == [clip_id_for(2, i) for i in range(3)]
    # Statistics count each clip once: the discarded clip is not counted twice.
    assert resumed["stats"]["generator"]["filter"]["accepted"] == 3
    assert resumed["stats"]["generator"]["categories"] == reference["stats"]["generator"]["categories"]
