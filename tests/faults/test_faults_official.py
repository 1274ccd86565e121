"""Damaged official-format files (issue 12's readers): the release .pt, a converted checkpoint and an
official WebDataset shard each fail with a clear error naming the file."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from pointworld.cli import main
from pointworld.data.official_shards import read_official_shard
from pointworld.errors import CorruptFileError
from tests.faults import damage

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "official"
pytestmark = pytest.mark.skipif(not (FIXTURE / "checkpoint_tiny.pt").is_file(), reason="no official fixture")


@pytest.fixture(scope="module")
def converted(tmp_path_factory):
    out = tmp_path_factory.mktemp("official") / "converted"
    assert main(["convert", "official", "--checkpoint", str(FIXTURE / "checkpoint_tiny.pt"), "--out", str(out)]) == 0
    return out


@pytest.mark.parametrize("case", ["truncated", "flipped tensor byte", "random bytes"])
def test_damaged_converted_checkpoint_fails_eval_in_one_line(converted, tmp_path, capsys, case):
    folder = tmp_path / "conv"
    shutil.copytree(converted, folder)
    weights = folder / "model.safetensors"
    {"truncated": lambda: damage.truncate(weights, 0.5), "flipped tensor byte": lambda: damage.flip_byte(weights, -7),
     "random bytes": lambda: damage.random_bytes(weights, seed=1)}[case]()
    before = damage.snapshot(folder)
    capsys.readouterr()
    assert main(["eval", "--checkpoint", str(folder), "--data", str(FIXTURE / "sample_shard-000000.tar")]) == 1
    words = "checksum mismatch" if case == "flipped tensor byte" else "not a valid"
    damage.assert_one_line_error(capsys.readouterr().err, "eval", weights, words)
    assert damage.snapshot(folder) == before


def test_truncated_release_checkpoint_is_refused_by_name(tmp_path, capsys):
    src = tmp_path / "release.pt"
    shutil.copy(FIXTURE / "checkpoint_tiny.pt", src)
    damage.truncate(src, 0.5)
    assert main(["convert", "official", "--checkpoint", str(src), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert str(src) in err and "not a readable torch.save file" in err and "Traceback" not in err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("keep", [0.5, 0.97])
def test_truncated_official_shard_is_named(tmp_path, keep):
    shard = tmp_path / "sample_shard-000000.tar"
    shutil.copy(FIXTURE / "sample_shard-000000.tar", shard)
    damage.truncate(shard, keep)
    with pytest.raises(CorruptFileError, match=r"sample_shard-000000\.tar: truncated tar"):
        list(read_official_shard(shard))


@pytest.mark.parametrize("keep", [0.5, 0.97])
def test_truncated_official_shard_is_named_by_the_random_access_index(tmp_path, keep):
    """The index ShardDataset uses for official folders (issue 12) must not read a torn shard as shorter."""
    from pointworld.data.official_shards import OfficialShardIndex

    shutil.copy(FIXTURE / "sample_shard-000000.tar", tmp_path / "sample_shard-000000.tar")
    whole = len(OfficialShardIndex(tmp_path))
    assert whole > 0
    damage.truncate(tmp_path / "sample_shard-000000.tar", keep)
    with pytest.raises(CorruptFileError, match=r"sample_shard-000000\.tar: truncated tar"):
        OfficialShardIndex(tmp_path)
