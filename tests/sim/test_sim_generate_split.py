"""`sim generate --rank/--world-size` + `sim merge`: the union of the ranks is a one-machine run's bytes."""

from __future__ import annotations

import json

import pytest

from pointworld.cli import main
from pointworld.data.shards import read_shards
from pointworld.sim import generate as gen
from pointworld.sim.clip import ClipConfig, clip_id_for
from pointworld.sim.generate import block_folder, generate, merge_parts

CFG = ClipConfig(pixel_stride=4)


def _tar_bytes(folder):
    return {p.name: p.read_bytes() for p in sorted(folder.glob("sim-*.tar"))}


def test_ranks_merged_equal_one_machine_run(tmp_path, monkeypatch):
    monkeypatch.setattr(gen, "CLIPS_PER_SHARD", 2)  # 5 clips: blocks of 2, 2, 1
    one = generate(tmp_path / "one", 5, seed=3, workers=0, cfg=CFG, progress=False)
    split = tmp_path / "split"
    reports = [generate(split, 5, seed=3, workers=0, cfg=CFG, progress=False, rank=r, world_size=2)
               for r in (1, 0)]  # any order
    assert [r["blocks"] for r in reports] == [[1], [0, 2]]
    assert not (split / "manifest.json").exists()  # nothing is visible before the merge
    merged = merge_parts(split)
    assert _tar_bytes(split) == _tar_bytes(tmp_path / "one") and len(_tar_bytes(split)) == 3
    assert merged["shards"] == one["shards"]  # names, sizes, sha256, clip ids, digests
    for key in ("num_clips", "num_shards", "total_bytes", "domains", "categories"):
        assert merged[key] == one[key]
    g1, g2 = one["stats"]["generator"], merged["stats"]["generator"]
    for key in ("categories", "behaviours", "filter", "points", "non_negative"):
        assert g2[key] == g1[key]
    assert [c.clip_id for c in read_shards(split)] == [clip_id_for(3, i) for i in range(5)]
    # Merging again is safe and gives the same folder; rerunning a finished rank does nothing.
    assert merge_parts(split)["shards"] == one["shards"]
    generate(split, 5, seed=3, workers=0, cfg=CFG, progress=False, rank=0, world_size=2)
    assert _tar_bytes(block_folder(split, 0)) == {"sim-000000.tar": _tar_bytes(tmp_path / "one")["sim-000000.tar"]}


def test_merge_refuses_missing_blocks_and_foreign_runs(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(gen, "CLIPS_PER_SHARD", 2)
    out = tmp_path / "split"
    generate(out, 3, seed=4, workers=0, cfg=CFG, progress=False, rank=0, world_size=2)
    with pytest.raises(ValueError, match=r"blocks \[1\] of 2 are missing .* rank b mod world_size"):
        merge_parts(out)
    assert main(["sim", "merge", "--out", str(out)]) == 2
    assert "error: --out: blocks [1]" in capsys.readouterr().err
    # a rank of another run (other seed) into the same folder is refused, naming the folder
    with pytest.raises(ValueError, match="belongs to another run"):
        generate(out, 3, seed=5, workers=0, cfg=CFG, progress=False, rank=0, world_size=2)
    # a one-machine folder is never overwritten by a merge
    generate(tmp_path / "one", 1, seed=4, workers=0, cfg=CFG, progress=False)
    (tmp_path / "one" / "parts").mkdir()
    with pytest.raises(ValueError, match="one-machine run, not a merge"):
        merge_parts(tmp_path / "one")
    with pytest.raises(ValueError, match="has no parts/ folder"):
        merge_parts(tmp_path / "nothing")


def test_split_cli_arguments(tmp_path, capsys):
    base = ["sim", "generate", "--no-progress", "--workers", "0", "--out", str(tmp_path / "o"), "--num-clips", "1"]
    for extra in (["--rank", "2", "--world-size", "2"], ["--rank", "-1", "--world-size", "2"],
                  ["--world-size", "0"]):
        assert main(base + extra) == 2
        err = capsys.readouterr().err
        assert "error: --rank/--world-size: need 0 <= rank < world_size" in err and "Traceback" not in err
        assert not (tmp_path / "o").exists()
    # rank 1 of 2 owns no block of a 1-clip run: it reports so and writes nothing visible
    assert main(base + ["--rank", "1", "--world-size", "2", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["blocks"] == [] and report["clips"] == 0 and "sim merge" in report["next"]
