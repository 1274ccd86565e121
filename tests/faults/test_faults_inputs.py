"""Damaged task files (issue 9's reader) and episode folders (issue 13's reader): clear errors naming the
file, and nothing on disk changes."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from pointworld.annotate.episode import Episode, EpisodeCamera, read_episode, write_episode
from pointworld.cli import main
from pointworld.errors import CorruptFileError
from pointworld.plan.families import default_task
from pointworld.plan.task import load_task, save_task
from pointworld.types import CameraIntrinsics
from tests.faults import damage


@pytest.fixture
def task_file(tmp_path):
    return save_task(default_task("push_box", 0, 0), tmp_path / "task.json")


@pytest.mark.parametrize("case,hurt,error,words", [
    ("truncated", lambda p: damage.truncate(p, 0.5), CorruptFileError, "not a valid task file"),
    ("random bytes", lambda p: damage.random_bytes(p, seed=2), CorruptFileError, "not a valid task file"),
    ("empty", lambda p: damage.wrong_type(p, "empty"), CorruptFileError, "not a valid task file"),
    ("json list", lambda p: damage.wrong_type(p, "json"), ValueError, "expected a JSON object"),
])
def test_damaged_task_file_is_named(task_file, capsys, tmp_path, case, hurt, error, words):
    assert load_task(task_file).scene.family == "push_box"  # intact, it loads
    hurt(task_file)
    before = damage.snapshot(tmp_path)
    with pytest.raises(error, match=words) as info:
        load_task(task_file)
    assert str(task_file) in str(info.value)
    code = main(["plan", "run", "--task", str(task_file), "--dynamics", "zero_motion", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == (1 if error is CorruptFileError else 2)
    assert err.count("\n") == 1 and str(task_file) in err and words in err and "Traceback" not in err
    assert damage.snapshot(tmp_path) == before  # the failed run wrote nothing


def _episode() -> Episode:
    rng = np.random.default_rng(0)
    n, h, w = 3, 4, 6
    intr = CameraIntrinsics(fx=5.0, fy=5.0, cx=2.5, cy=1.5, width=w, height=h)
    ts = np.arange(n) / 15.0
    cam = EpisodeCamera(name="ext1", kind="external", intrinsics=intr, baseline=0.12, timestamps=ts,
                        left=rng.integers(0, 255, (n, h, w, 3), dtype=np.uint8),
                        right=rng.integers(0, 255, (n, h, w, 3), dtype=np.uint8), T_base_cam=np.eye(4))
    return Episode("ep", "droid_panda_2f85", 15.0, ts, rng.normal(size=(n, 7)) * 0.1, np.zeros(n), {"ext1": cam})


def _hurt(relative, how):
    """A damage of the file `relative` in an episode folder; returns the damaged path."""
    def apply(folder):
        path = folder / relative
        how(path)
        return path
    return apply


def _missing_streams(path):
    np.savez_compressed(path, timestamps=np.arange(3.0))  # a well-formed .npz without the other streams


def _swap_with_camera(path):
    damage.swap(path, path.parent / "cameras" / "ext1.npz")


EPISODE_DAMAGE = {
    "truncated episode.json": (_hurt("episode.json", lambda p: damage.truncate(p, 0.5)), "not a valid episode.json"),
    "episode.json as a JSON list": (_hurt("episode.json", lambda p: damage.wrong_type(p, "json")), "expected format"),
    "truncated robot.npz": (_hurt("robot.npz", lambda p: damage.truncate(p, 0.5)), "not a valid episode stream"),
    "text as camera npz": (_hurt("cameras/ext1.npz", lambda p: damage.wrong_type(p, "text")),
                           "not a valid episode stream"),
    "robot.npz without its streams": (_hurt("robot.npz", _missing_streams), "missing stream"),
    "robot and camera npz swapped": (_hurt("robot.npz", _swap_with_camera), "missing stream"),
}


@pytest.mark.parametrize("case", list(EPISODE_DAMAGE))
def test_damaged_episode_is_named(tmp_path, case):
    folder = write_episode(_episode(), tmp_path / "ep")
    assert read_episode(folder).joint_positions.shape == (3, 7)  # intact, it reads
    hurt, words = EPISODE_DAMAGE[case]
    bad = hurt(folder)
    before = damage.snapshot(folder)
    with pytest.raises(CorruptFileError, match=words) as info:
        read_episode(folder)
    assert info.value.path == str(bad)
    assert damage.snapshot(folder) == before


def test_copied_episode_reads_the_same(tmp_path):
    """The control for the cases above: a byte copy of the folder is read back equal."""
    folder = write_episode(_episode(), tmp_path / "ep")
    shutil.copytree(folder, tmp_path / "copy")
    a, b = read_episode(folder), read_episode(tmp_path / "copy")
    np.testing.assert_array_equal(a.cameras["ext1"].left, b.cameras["ext1"].left)


@pytest.mark.parametrize("name,content", [("depth.npz", b"garbage"), ("extrinsics.json", b'{"T_base_cam": [[')])
def test_damaged_annotation_cache_is_named(tmp_path, name, content):
    """The annotation pipeline's per-episode caches (issue 13): named, with what to do, and left in place."""
    from pointworld.annotate.pipeline import AnnotateConfig, prepare_episode

    work = tmp_path / "work"
    work.mkdir()
    (work / name).write_bytes(content)
    if name == "extrinsics.json":  # reached after the depth cache: give it a whole one
        np.savez_compressed(work / "depth.npz", depth=np.ones((1, 2, 4, 6), np.float32),
                            valid=np.ones((1, 2, 4, 6), bool))
    before = damage.snapshot(work)
    with pytest.raises(CorruptFileError, match=f"{name}: not a valid .* cache .*; delete {name} to recompute it"):
        prepare_episode(_episode(), AnnotateConfig(), work)
    assert damage.snapshot(work) == before


def test_damaged_episode_summary_is_named(tmp_path):
    from pointworld.annotate.pipeline import annotate_episode

    out = tmp_path / "out"
    out.mkdir()
    (out / "done.json").write_text("{trunc")
    with pytest.raises(CorruptFileError, match="done.json: not a valid episode summary .*annotate the episode again"):
        annotate_episode(tmp_path / "no-episode", out, progress=False)


def test_benchmark_resume_skips_damaged_episode_lines(tmp_path):
    """`plan bench` resumes from its episodes file: torn, binary or non-object lines are skipped, whole
    ones with the same settings are kept."""
    import json

    from pointworld.plan.bench import _load_done

    good = {"family": "push_box", "index": 0, "dynamics": "oracle", "mode": "open_loop", "settings": {"k": 1}}
    other = dict(good, index=1, settings={"k": 2})
    path = tmp_path / "episodes.jsonl"
    path.write_bytes(json.dumps(good).encode() + b"\n[1, 2]\n\xff\xfe\x00garbage\n" + json.dumps(other).encode()
                     + b"\n" + json.dumps(dict(good, index=2)).encode()[:20])
    done = _load_done(path, {"k": 1})
    assert list(done) == [("push_box", 0, "oracle", "open_loop")]
