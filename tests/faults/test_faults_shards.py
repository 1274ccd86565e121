"""Damaged shard folders: every reader stops with one line naming the file, and changes nothing on disk.

Damage: a truncated shard, a flipped byte in a member's data or in a tar header, two shards swapped,
a shard of random bytes or of another file type, and a truncated, wrong-typed or swapped manifest.
Readers: `data info` (manifest + sizes), `data verify` (everything), `eval` (the streaming dataset).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

from pointworld.cli import main
from pointworld.data.dataset import ShardDataset
from pointworld.data.shards import MANIFEST_NAME, ShardWriter, read_shard, read_shards, scan_shard
from pointworld.errors import CorruptFileError
from tests.conftest import random_raw_clip
from tests.faults import damage

SHARD0, SHARD1 = "shard-000000.tar", "shard-000001.tar"


def _write(folder, prefix_id, points, seed, compact=False):
    rng = np.random.default_rng(seed)
    with ShardWriter(folder, max_clips_per_shard=2, compact=compact) as writer:
        for i in range(3):
            writer.write(random_raw_clip(rng, f"{prefix_id}{i}", frames=4, points=points, size=(8, 6)))


@pytest.fixture(scope="module")
def pristine(tmp_path_factory):
    """Two intact shard folders: 'good' (3 clips in 2 shards) and 'other' (other clips, other sizes)."""
    root = tmp_path_factory.mktemp("pristine")
    _write(root / "good", "clip", 37, 1)
    _write(root / "other", "else", 120, 2)
    return root


@pytest.fixture
def folder(pristine, tmp_path):
    shutil.copytree(pristine / "good", tmp_path / "good")
    return tmp_path / "good"


def _flip_member_data(folder):
    spans = scan_shard(folder / SHARD0)
    offset, size = spans["clip0"]["head_scene_flows.npy"]
    damage.flip_byte(folder / SHARD0, offset + size - 3)  # inside the float data, past the .npy header
    return SHARD0


def _flip_header(folder):
    damage.flip_byte(folder / SHARD0, 0)  # the first member's name: the tar header checksum fails
    return SHARD0


def _truncate_shard(folder):
    damage.truncate(folder / SHARD0, 0.6)
    return SHARD0


def _swap_shards(folder):
    damage.swap(folder / SHARD0, folder / SHARD1)
    return SHARD0


def _random_shard(folder):
    damage.random_bytes(folder / SHARD0, seed=3)  # same size: only reading can tell
    return SHARD0


def _json_shard(folder):
    damage.wrong_type(folder / SHARD0, "json")
    return SHARD0


def _truncate_manifest(folder):
    damage.truncate(folder / MANIFEST_NAME, 0.5)
    return MANIFEST_NAME


def _json_list_manifest(folder):
    damage.wrong_type(folder / MANIFEST_NAME, "json")
    return MANIFEST_NAME


def _binary_manifest(folder):
    damage.random_bytes(folder / MANIFEST_NAME, seed=4)
    return MANIFEST_NAME


def _swapped_manifest(folder, other):
    shutil.copy(other / MANIFEST_NAME, folder / MANIFEST_NAME)  # another folder's manifest
    return SHARD0


# damage -> (exit code of data info, words of its message or None for success); eval and verify always fail.
CASES = {
    "truncated shard": (_truncate_shard, 1, "truncated"),
    "flipped member byte": (_flip_member_data, 0, None),  # info reads no data: verify and readers catch it
    "flipped header byte": (_flip_header, 0, None),
    "swapped shards": (_swap_shards, 1, "the manifest says"),
    "random-byte shard": (_random_shard, 0, None),
    "json as shard": (_json_shard, 1, "truncated"),
    "truncated manifest": (_truncate_manifest, 1, "not valid JSON"),
    "json list as manifest": (_json_list_manifest, 1, "not a pointworld-shards manifest"),
    "random-byte manifest": (_binary_manifest, 1, "not valid JSON"),
    "another folder's manifest": (_swapped_manifest, 1, "the manifest says"),
}
EVAL_WORDS = {
    "truncated shard": "truncated",
    "flipped member byte": "record checksum mismatch",
    "flipped header byte": "corrupt tar",
    "swapped shards": "do not match the clip ids",
    "random-byte shard": "corrupt tar",
    "json as shard": "truncated or corrupt tar",
    "truncated manifest": "not valid JSON",
    "json list as manifest": "not a pointworld-shards manifest",
    "random-byte manifest": "not valid JSON",
    "another folder's manifest": "do not match the clip ids",
}


@pytest.mark.parametrize("case", list(CASES))
def test_damaged_shard_folder_fails_clearly_and_changes_nothing(case, folder, pristine, capsys):
    hurt, info_code, info_words = CASES[case]
    bad = hurt(folder, pristine / "other") if hurt is _swapped_manifest else hurt(folder)
    before = damage.snapshot(folder)

    code = main(["data", "info", str(folder), "--json"])
    out, err = capsys.readouterr()
    assert code == info_code, (case, err)
    if info_words:
        damage.assert_one_line_error(err, "data info", folder / bad, info_words)
    else:
        assert json.loads(out)["num_clips"] == 3  # the manifest is whole; info reads no shard data

    assert main(["data", "verify", str(folder)]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err and (bad in err or MANIFEST_NAME in err), err

    code = main(["eval", "--data", str(folder), "--baselines", "zero_motion", "--json"])
    out, err = capsys.readouterr()
    assert code == 1 and out == "", (case, out)
    damage.assert_one_line_error(err, "eval", folder / bad, EVAL_WORDS[case])
    assert damage.snapshot(folder) == before  # no reader wrote, renamed or removed anything


def test_streaming_dataset_refuses_a_flipped_byte_that_would_change_the_numbers(folder):
    """Without the per-record digest this clip decodes fine, with different flows (what eval printed)."""
    clean = {c.clip_id: c.cameras[1].flows.copy() for c in read_shards(folder)}
    _flip_member_data(folder)
    dataset = ShardDataset(folder, transform=None, shuffle=False)
    with pytest.raises(CorruptFileError, match=r"shard-000000\.tar: clip clip0: record checksum mismatch"):
        list(dataset)
    manifest = json.loads((folder / MANIFEST_NAME).read_text())
    for entry in manifest["shards"]:  # the same folder as an old manifest without digests...
        del entry["clip_digests"]
    (folder / MANIFEST_NAME).write_text(json.dumps(manifest))
    unchecked = {c.clip_id: c.cameras[1].flows for c in ShardDataset(folder, transform=None, shuffle=False)}
    assert not np.array_equal(unchecked["clip0"], clean["clip0"])  # ...reads silently different numbers,
    assert main(["data", "verify", str(folder)]) == 1  # which the whole-shard sha256 of `verify` still finds


def test_a_real_process_prints_one_line_and_debug_shows_the_traceback(folder, capsys):
    damage.truncate(folder / SHARD1, 0.5)
    cmd = [sys.executable, "-m", "pointworld.cli", "data", "info", str(folder)]
    plain = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert plain.returncode == 1 and plain.stdout == ""
    damage.assert_one_line_error(plain.stderr, "data info", folder / SHARD1, "truncated")
    assert main(["--debug", "data", "info", str(folder)]) == 1  # in-process: the same handler, traceback on
    err = capsys.readouterr().err
    assert "Traceback" in err and "CorruptFileError" in err
    assert err.strip().splitlines()[-1] == plain.stderr.strip()
    assert main(["data", "info", str(folder), "--debug"]) == 1  # also accepted after the command
    assert "Traceback" in capsys.readouterr().err


def test_compact_records_are_checked_on_their_stored_bytes(tmp_path, capsys):
    """`sim generate` writes compact records (data.flow_codec): the digest covers the stored bytes, and
    without a digest the codec's own checks still name the file."""
    folder = tmp_path / "compact"
    _write(folder, "clip", 37, 1, compact=True)
    spans = scan_shard(folder / SHARD0)
    offset, size = spans["clip0"]["head_scene_flows.npy.z"]
    damage.flip_byte(folder / SHARD0, offset + size // 2)
    before = damage.snapshot(folder)
    assert main(["eval", "--data", str(folder), "--baselines", "zero_motion"]) == 1
    damage.assert_one_line_error(capsys.readouterr().err, "eval", folder / SHARD0, "record checksum mismatch")
    assert damage.snapshot(folder) == before
    with pytest.raises(CorruptFileError, match=r"shard-000000\.tar: clip clip0: .*damaged compact member"):
        list(read_shard(folder / SHARD0))  # no digests: a shard read without its manifest


@pytest.mark.parametrize("case", ["truncated listed shard", "another folder's manifest"])
def test_resuming_a_writer_on_a_damaged_folder_deletes_nothing(folder, pristine, case):
    """Resume removes shards the manifest does not list (a crash before the manifest update); with a damaged
    or foreign manifest that would delete good shards, so the listed ones are checked first."""
    (folder / "shard-000002.tar").write_bytes((folder / SHARD1).read_bytes())  # an unlisted shard, as a crash leaves
    if case == "truncated listed shard":
        damage.truncate(folder / SHARD1, 0.5)
    else:
        _swapped_manifest(folder, pristine / "other")
    before = damage.snapshot(folder)
    with pytest.raises(CorruptFileError, match="cannot resume"):
        ShardWriter(folder, max_clips_per_shard=2)
    assert damage.snapshot(folder) == before  # the unlisted shard and the manifest are untouched
