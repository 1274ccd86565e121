"""End to end on a tiny synthetic episode: `sim episode` -> annotate -> real-domain shards; resume;
rank/world-size split + merge give the same bytes as one run; metrics against the exact truth."""

import dataclasses
import hashlib
import json
import shutil

import numpy as np
import pytest

from pointworld.annotate.clips import ClipFilterConfig
from pointworld.annotate.depth import StereoConfig
from pointworld.annotate.episode import read_episode
from pointworld.annotate.extrinsics import RefineConfig, pose_error
from pointworld.annotate.metrics import exact_trajectories, load_truth
from pointworld.annotate.pipeline import (
    AnnotateConfig,
    annotate,
    annotate_clip,
    config_json,
    merge_shards,
    prepare_episode,
    resumes,
    select_windows,
)
from pointworld.annotate.tracking import TrackConfig
from pointworld.data.shards import load_manifest, read_shards
from pointworld.sim.episode import EpisodeConfig, generate_episode

CFG = AnnotateConfig(
    clip_frames=3, max_clips=1, stereo=StereoConfig(num_disparities=32),
    refinement=RefineConfig(iterations=8, min_pixels=50, robot_points=4000, max_frames=2),
    clips=ClipFilterConfig(window=4, stride=1), tracking=TrackConfig(grid_stride=1),
)


@pytest.fixture(scope="module")
def episode(tmp_path_factory):
    out = tmp_path_factory.mktemp("ep") / "sim-ep"
    generate_episode(out, seed=7, category="rigid",
                     cfg=EpisodeConfig(fps=10.0, duration=1.6, width=128, height=72), progress=False)
    return out


def test_sim_episode_layout_and_truth(episode):
    ep = read_episode(episode)
    assert ep.external_cameras == ["ext1", "ext2"] and ep.wrist_camera == "wrist"
    assert ep.cameras["ext1"].left.shape == (16, 72, 128, 3) and ep.cameras["ext1"].baseline == 0.12
    truth = load_truth(episode)
    for cam in ("ext1", "ext2"):
        mm, deg = pose_error(ep.cameras[cam].T_base_cam, truth.T_base_cam(cam))
        assert mm == pytest.approx(30.0) and deg == pytest.approx(2.5)  # the documented dataset error
    d = truth.views["ext1"]["depth"][0]
    assert (d > 0).mean() > 0.3
    assert np.isfinite(ep.joint_positions).all() and ep.gripper_position.min() >= 0


def test_exact_truth_of_static_pixels(episode):
    ep = read_episode(episode)
    truth = load_truth(episode)
    intr = ep.cameras["ext1"].intrinsics
    query = np.array([[60, 20], [65, 100], [70, 64]])  # lower rows: the table, which does not move
    traj, has, body = exact_trajectories(truth, "ext1", intr, np.array([0, 5, 10]), query)
    static = has & (body >= 0)
    assert static.any()
    np.testing.assert_allclose(traj[1:, static], np.broadcast_to(traj[:1, static], traj[1:, static].shape),
                               atol=1e-9)


def _digest(folder):
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.glob("real-*.tar"))}


def test_annotate_resume_split_and_merge(episode, tmp_path):
    eps = []
    for name in ("ep_a", "ep_b"):
        shutil.copytree(episode, tmp_path / name)
        eps.append(tmp_path / name)
    single = annotate(eps, tmp_path / "single", CFG, progress=False)
    assert single["merged"]["episodes"] == 2 and single["merged"]["clips"] == 2
    clips = list(read_shards(tmp_path / "single"))
    assert [c.domain for c in clips] == ["real", "real"]
    c = clips[0]
    assert c.num_frames == 3 and c.robot.embodiment == "droid_panda_2f85" and len(c.cameras) == 2
    cam = c.cameras[0]
    assert cam.visibility[0].all() and cam.depth_valid.all() and cam.flows.shape[1] > 20
    assert c.metadata["extrinsics"] == "refined" and c.metadata["source_episode"] == "ep_a"
    # resume: a finished episode is not redone, shard bytes unchanged
    before = _digest(tmp_path / "single" / "episodes" / "ep_a")
    again = annotate(eps, tmp_path / "single", CFG, progress=False)
    assert again["episodes"][0]["clips"] == 1
    assert _digest(tmp_path / "single" / "episodes" / "ep_a") == before
    # two workers, then merge: the same bytes as the single run
    for rank in (0, 1):
        r = annotate(eps, tmp_path / "split", CFG, rank=rank, world_size=2, progress=False)
        assert len(r["episodes"]) == 1 and "merged" not in r
    merged = merge_shards(tmp_path / "split")
    assert merged["clips"] == 2
    assert _digest(tmp_path / "split") == _digest(tmp_path / "single")
    a, b = load_manifest(tmp_path / "split"), load_manifest(tmp_path / "single")
    assert a["shards"] == b["shards"] and a["domains"] == {"real": 2}
    ids = [c.clip_id for c in clips]
    assert len(set(ids)) == 2 and ids[0].startswith("real-ep_a-")  # copies of one episode do not collide


def test_stage_with_true_inputs_is_exact(episode):
    """Tracking + lifting with true depth and extrinsics reproduce the exact flows of static pixels."""
    ep = read_episode(episode)
    truth = load_truth(episode)
    prep = prepare_episode(ep, dataclasses.replace(CFG, refine=False))
    al = prep.aligned
    tdepth = np.stack([truth.views[c]["depth"][al.frames[c]] for c in prep.cameras]).astype(np.float32)
    T_true = np.stack([truth.T_base_cam(c) for c in prep.cameras])
    w = select_windows(prep, CFG)[0]
    _, traces = annotate_clip(prep, w, CFG, tdepth, tdepth > 0, T_true)
    tr = traces[0]
    true, has, _ = exact_trajectories(truth, "ext1", ep.cameras["ext1"].intrinsics, al.frames["ext1"][tr.frames],
                                      tr.tracks.query)
    err = np.linalg.norm(tr.positions - true, axis=-1)[tr.visible & has[None]]
    assert len(err) > 50
    assert np.median(err) < 1e-3  # sub-millimetre: what the 2D tracker alone costs on this clip


def test_both_views_right_depth_follows_the_right_camera(episode, tmp_path):
    """The right-referenced stereo depth of a sim episode shows the robot where the right camera (the true
    left pose moved by +baseline along its x axis) sees it; both-views refinement caches it and lowers
    the robot-depth L1."""
    from pointworld.annotate.pipeline import episode_depth
    from pointworld.robots.embodiments import get_embodiment
    from pointworld.robots.masks import robot_ray_depth

    ep = read_episode(episode)
    truth = load_truth(episode)
    cfg = dataclasses.replace(CFG, refinement=dataclasses.replace(CFG.refinement, both_views=True))
    prep = prepare_episode(ep, cfg, tmp_path)
    assert (tmp_path / "depth_right.npz").is_file()
    with np.load(tmp_path / "depth_right.npz") as z:
        right = z["depth"]
    np.testing.assert_array_equal(right, episode_depth(prep.aligned, prep.cameras, cfg, reference="right")[0])
    emb = get_embodiment(ep.embodiment)
    intr = ep.cameras["ext1"].intrinsics
    B = np.eye(4)
    B[0, 3] = ep.cameras["ext1"].baseline
    T = truth.T_base_cam("ext1")
    f = prep.aligned.num_frames // 2
    errs = {}
    for name, pose in (("right", T @ B), ("left", T)):
        rendered = robot_ray_depth(emb, prep.qpos[f], intr, pose)
        m = (rendered > 0) & (right[0, f] > 0)
        errs[name] = np.median(np.abs(right[0, f][m] - rendered[m]))
    assert errs["right"] < 0.01 < errs["left"], errs
    # accuracy is the unit tests' (tests/annotate/test_annotate_extrinsics.py); 128 x 72 px images say little
    assert prep.refinement["source"] == "refined" and prep.refinement["l1_after"] < prep.refinement["l1_before"]


def test_bad_episode_folder(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="neither episode.json"):
        annotate([tmp_path / "empty"], tmp_path / "out", CFG, progress=False)
    assert json.dumps(dataclasses.asdict(CFG))  # the config is JSON-serialisable (stored for resume checks)


def test_a_run_recorded_before_new_settings_resumes_unless_they_change():
    current = config_json(AnnotateConfig())
    older = json.loads(json.dumps(current))  # as written by a version without two of today's settings
    del older["refinement"]["both_views"]
    del older["stereo"]["mode"]
    assert resumes(older, AnnotateConfig())  # the same run: it resumes
    changed = AnnotateConfig(refinement=RefineConfig(min_pixels=1000, both_views=True))
    assert not resumes(older, changed)  # a new setting away from its default: a new --out
    assert not resumes(dict(older, unknown_setting=1), AnnotateConfig())  # from a newer version
    older["stereo"]["block_size"] += 2  # and a recorded setting that differs is never overwritten
    assert not resumes(older, AnnotateConfig())


def test_a_run_from_before_droid_width_was_read_at_320_pixels():
    older = config_json(AnnotateConfig())
    del older["droid_width"]
    assert not resumes(older, AnnotateConfig())  # today's default reads DROID at 640
    assert resumes(older, AnnotateConfig(droid_width=320))
