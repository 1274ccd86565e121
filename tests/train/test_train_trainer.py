"""Trainer: kill-and-resume equals an uninterrupted run; two-process DDP equals one process; logs, schedule."""

from __future__ import annotations

import csv
import dataclasses
import os
import sys

import numpy as np
import pytest
import torch
import torch.multiprocessing as mp

from pointworld.config import GBNDConfig, TrainConfig
from pointworld.data.features import with_robot_distance
from pointworld.train.checkpoint import list_checkpoints, load_checkpoint
from pointworld.train.data import ClipListDataset, worker_clip
from pointworld.train.schedule import learning_rate
from pointworld.train.trainer import Trainer
from pointworld.types import CameraIntrinsics, RGBDView
from tests.conftest import free_port, random_flow_clip

MODEL = GBNDConfig(hidden=16, rounds=2, k_scene=4, k_robot=4, robot_points_per_step=8, horizon=3)


def _clips(domain: str, n: int, seed: int):
    rng = np.random.default_rng(seed)
    return [random_flow_clip(rng, num_points=30, num_robot=12, horizon=3, domain=domain) for _ in range(n)]


def _sources(rank=None, world=None, num_sim=5):
    return [
        ClipListDataset(_clips("sim", num_sim, 1), seed=3, rank=rank, world_size=world),
        ClipListDataset(_clips("real", 3, 2), seed=4, rank=rank, world_size=world),
    ]


class _CrashingSource(torch.utils.data.IterableDataset):
    """Raises once more than `limit` clips were drawn in total: a crash in the middle of a step."""

    def __init__(self, inner, counter, limit):
        self.inner, self.counter, self.limit = inner, counter, limit

    def set_epoch(self, epoch):
        self.inner.set_epoch(epoch)

    def __iter__(self):
        for clip in self.inner:
            self.counter[0] += 1
            if self.counter[0] > self.limit:
                raise RuntimeError("simulated crash")
            yield clip


def _cfg(**kw):
    base = dict(model="gbnd", steps=6, batch_size=2, warmup_steps=2, checkpoint_every=3, log_every=1,
                domain_weights=(0.6, 0.4), seed=0)
    return TrainConfig(**{**base, **kw})


def _params(path):
    return load_checkpoint(path)[0]


def test_kill_and_resume_equals_uninterrupted(tmp_path):
    full = Trainer(_cfg(), tmp_path / "full", _sources(), model_cfg=MODEL, progress=False, device="cpu").run()
    assert full["steps"] == 6

    counter = [0]
    crashing = [_CrashingSource(s, counter, limit=9) for s in _sources()]  # dies while drawing step 5's batch
    with pytest.raises(RuntimeError, match="simulated crash"):
        Trainer(_cfg(), tmp_path / "run", crashing, model_cfg=MODEL, progress=False, device="cpu").run()
    assert [s for s, _ in list_checkpoints(tmp_path / "run" / "checkpoints")] == [3]

    resumed = Trainer(_cfg(), tmp_path / "run", _sources(), model_cfg=MODEL, progress=False, device="cpu").run()
    assert resumed["resumed_from"] == 3 and resumed["steps"] == 6
    a, b = _params(tmp_path / "full" / "model.safetensors"), _params(tmp_path / "run" / "model.safetensors")
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    # The optimiser state is identical too, and the log has every step exactly once.
    oa = load_checkpoint(tmp_path / "full" / "checkpoints" / "step_00000006.safetensors")[1]
    ob = load_checkpoint(tmp_path / "run" / "checkpoints" / "step_00000006.safetensors")[1]
    assert torch.equal(oa["state"][0]["exp_avg_sq"], ob["state"][0]["exp_avg_sq"])
    with open(tmp_path / "run" / "log.csv") as f:
        steps = [int(r["step"]) for r in csv.DictReader(f)]
    assert steps == [1, 2, 3, 4, 5, 6]
    # Rerunning a finished run does nothing more.
    again = Trainer(_cfg(), tmp_path / "run", _sources(), model_cfg=MODEL, progress=False, device="cpu").run()
    assert again["steps"] == 6 and again["resumed_from"] == 6


def test_resume_refuses_different_settings(tmp_path):
    Trainer(_cfg(steps=3), tmp_path / "r", _sources(), model_cfg=MODEL, progress=False, device="cpu").run()
    with pytest.raises(ValueError, match="lr"):
        Trainer(_cfg(steps=3, lr=1e-3), tmp_path / "r", _sources(), model_cfg=MODEL, progress=False,
                device="cpu").run()


def test_resume_of_a_run_older_than_new_config_fields(tmp_path):
    """A checkpoint written before a config field existed resumes: the field counts as its default there."""
    from pointworld.train.checkpoint import save_checkpoint

    Trainer(_cfg(steps=3), tmp_path / "r", _sources(), model_cfg=MODEL, progress=False, device="cpu").run()
    path = list_checkpoints(tmp_path / "r" / "checkpoints")[-1][1]
    model_state, optim_state, meta = load_checkpoint(path)
    meta.pop("torch_rng")  # save_checkpoint stores the RNG state itself
    for key in ("gate_weight", "motion_weight"):  # loss fields added after such a run, at their defaults here
        del meta["train_config"]["loss"][key]
    del meta["model"]["config"]["hidden"]  # a model field missing: its default (64) is not this run's 16
    save_checkpoint(path, model_state, optim_state, meta)
    with pytest.raises(ValueError, match="model differs"):
        Trainer(_cfg(steps=5), tmp_path / "r", _sources(), model_cfg=MODEL, progress=False, device="cpu").run()
    meta["model"]["config"]["hidden"] = MODEL.hidden
    save_checkpoint(path, model_state, optim_state, meta)
    summary = Trainer(_cfg(steps=5), tmp_path / "r", _sources(), model_cfg=MODEL, progress=False, device="cpu").run()
    assert summary["resumed_from"] == 3 and summary["steps"] == 5


def test_training_lowers_the_loss(tmp_path):
    cfg = _cfg(steps=20, lr=5e-3, warmup_steps=2, checkpoint_every=100, log_every=1)
    Trainer(cfg, tmp_path / "t", _sources(), model_cfg=MODEL, progress=False, device="cpu").run()
    with open(tmp_path / "t" / "log.csv") as f:
        losses = [float(r["loss"]) for r in csv.DictReader(f)]
    assert np.mean(losses[-5:]) < 0.8 * np.mean(losses[:5])


def test_schedule_warmup_then_cosine():
    lrs = [learning_rate(s, 1.0, 10, 2, 0.1) for s in range(10)]
    assert lrs[0] == pytest.approx(0.5) and lrs[1] == pytest.approx(1.0)
    assert lrs[2] == pytest.approx(1.0) and lrs[-1] == pytest.approx(0.1)
    assert all(a >= b for a, b in zip(lrs[1:], lrs[2:]))


def _mixed_source():
    clips = _clips("sim", 3, 1) + _clips("real", 3, 2)
    return [ClipListDataset([clips[i] for i in (0, 3, 1, 4, 2, 5)], seed=3)]


def _ddp_worker(rank: int, world: int, port: int, out: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world),
                      LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    try:
        cfg = _cfg(steps=3, batch_size=4, domain_weights=())
        Trainer(cfg, out, _mixed_source(), model_cfg=MODEL, progress=False, device="cpu").run()
    finally:
        torch.distributed.destroy_process_group()
    _leave_without_teardown()


def _leave_without_teardown() -> None:
    """A DDP worker that trained and shut down cleanly leaves without the interpreter's teardown, where gloo's
    threads sometimes abort it ("terminate called without an active exception", SIGABRT) after its run has
    finished. A failure before this still raises, and the parent compares what the run wrote."""
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


def test_two_process_ddp_equals_one_process(tmp_path):
    # 6 clips: each rank's epoch is 3 clips, so epochs roll over at the same global position. Sim and real
    # clips mixed in one source: the sim constant variance must be the global batch's on both ranks.
    single = Trainer(_cfg(steps=3, batch_size=4, domain_weights=()), tmp_path / "one", _mixed_source(),
                     model_cfg=MODEL, progress=False, device="cpu")
    single.run()
    mp.spawn(_ddp_worker, args=(2, free_port(), str(tmp_path / "two")), nprocs=2, join=True)
    a, b = _params(tmp_path / "one" / "model.safetensors"), _params(tmp_path / "two" / "model.safetensors")
    for k in a:
        torch.testing.assert_close(a[k], b[k], atol=1e-6, rtol=1e-5)
    assert any(not torch.equal(a[k], single_init) for k, single_init in _init_params().items())


def _init_params():
    torch.manual_seed(0)
    from pointworld.model.baselines import GBND

    return GBND(MODEL).state_dict()


def test_pointworld_model_trains_with_fitted_normalization(tmp_path):
    pytest.importorskip("pointworld.model.pointworld")
    cfg = _cfg(model="pointworld", preset="tiny", steps=1, normalization_clips=4, domain_weights=())
    trainer = Trainer(cfg, tmp_path / "pw", _sources()[:1], horizon=3, progress=False, device="cpu")
    assert torch.equal(trainer.model.scene_std, torch.ones_like(trainer.model.scene_std))
    summary = trainer.run()
    assert np.isfinite(summary["final_loss"])
    saved = _params(tmp_path / "pw" / "model.safetensors")
    assert not torch.equal(saved["scene_std"], torch.ones_like(saved["scene_std"]))  # fitted, then saved
    from pointworld.model.inference import load_model

    loaded = load_model(tmp_path / "pw")  # the MODEL helper's loader reads trainer checkpoints
    torch.testing.assert_close(loaded.scene_std, saved["scene_std"])


def test_a_data_worker_does_not_change_training(tmp_path):
    """--workers 1 trains the same model as --workers 0. Starting the worker iterator used to draw its seed from
    torch's global RNG right after the trainer seeded it for the step, which shifted the model's random order
    shuffling and DropPath on the first step of every epoch (the loss differed by ~3 % there)."""
    pytest.importorskip("pointworld.model.pointworld")
    rng = np.random.default_rng(5)
    # more points than the tiny model's 128-point patches: only then does the shuffled order change the output
    clips = [random_flow_clip(rng, num_points=400, num_robot=12, horizon=3, domain="sim") for _ in range(5)]
    losses = []
    for workers in (0, 1):
        # no normalization fit: the stream opens inside step 1 (as with --init-from), and again in step 3
        cfg = _cfg(model="pointworld", preset="tiny", steps=3, normalization_clips=0, domain_weights=(),
                   num_workers=workers, checkpoint_every=100)
        out = tmp_path / f"w{workers}"
        Trainer(cfg, out, [ClipListDataset(clips, seed=3)], horizon=3, progress=False, device="cpu").run()
        with open(out / "log.csv") as f:
            losses.append([float(r["loss"]) for r in csv.DictReader(f)])
    assert len(losses[0]) == 3
    assert losses[0] == losses[1]


def test_a_data_worker_sends_clips_without_views():
    """worker_clip, what a training worker sends: the clip less its RGB-D views (no training step reads them), with
    the robot distances for PointWorld only; everything else is the clip's own arrays."""
    clip = random_flow_clip(np.random.default_rng(4), num_points=40, num_robot=6, horizon=3)
    intr = CameraIntrinsics(fx=20.0, fy=20.0, cx=7.5, cy=5.5, width=16, height=12)
    view = RGBDView(name="a", rgb=np.zeros((12, 16, 3), np.uint8), depth=np.ones((12, 16), np.float32),
                    intrinsics=intr, T_world_cam=np.eye(4))
    clip = dataclasses.replace(clip, views=(view,))
    for robot_distance in (True, False):
        sent = worker_clip(clip, robot_distance=robot_distance)
        assert sent.views == () and clip.views == (view,)
        assert sent.scene is clip.scene and sent.future_positions is clip.future_positions
        if robot_distance:
            assert np.array_equal(sent.robot_distance, with_robot_distance(clip).robot_distance)
        else:
            assert sent.robot_distance is None


def test_autoregressive_training_modes_run_a_one_step_model(tmp_path):
    from pointworld.config import EvalConfig
    from pointworld.eval.runner import evaluate_models, make_strategy

    one_step = GBNDConfig(hidden=8, rounds=1, k_scene=4, k_robot=4, robot_points_per_step=8, horizon=1)
    for mode in ("teacher_forcing", "self_feeding"):
        cfg = _cfg(steps=2, rollout=mode, self_feeding_warmup=1, domain_weights=())
        trainer = Trainer(cfg, tmp_path / mode, _sources()[:1], model_cfg=one_step, progress=False, device="cpu")
        assert np.isfinite(trainer.run()["final_loss"])
    model = trainer.model.eval()
    res = evaluate_models({"m": model}, iter(_clips("sim", 2, 9)), EvalConfig(),
                          strategies={"m": make_strategy(model, None)})["m"]
    assert len(res["l2_per_step"]) == 3  # the one-step model rolled out over the clips' 3 steps
    with pytest.raises(ValueError, match="horizon"):
        Trainer(_cfg(steps=1, domain_weights=()), tmp_path / "bad", _sources()[:1], model_cfg=one_step,
                progress=False, device="cpu").run()


def test_camera_count_transform_picks_views():
    from pointworld.data.opening import CameraCountTransform

    names = ["a", "b", "c", "d"]
    assert CameraCountTransform(None, 2).camera_names(names, None) == ["a", "b"]
    assert CameraCountTransform(None, "random").camera_names(names, None) == ["a", "b", "c"]
    rng = np.random.default_rng(0)
    counts = {len(CameraCountTransform(None, "random").camera_names(names, rng)) for _ in range(50)}
    assert counts == {1, 2, 3}
    picked = CameraCountTransform(None, 1).camera_names(names, rng)
    assert len(picked) == 1 and picked[0] in names
    with pytest.raises(ValueError, match="num_cameras"):
        CameraCountTransform(None, 0)


_PW = dict(horizon=3, enc_depths=(1, 1), enc_channels=(8, 16), enc_heads=(2, 2), enc_strides=(1, 2),
           enc_patch_size=(32, 32), dec_depths=(1,), dec_channels=(8,), dec_heads=(2,), dec_patch_size=(32,),
           drop_path=0.0)  # fmt: skip


def _ddp_pointworld_worker(rank: int, world: int, port: int, out: str) -> None:
    from pointworld.config import ModelConfig

    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world),
                      LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    try:
        Trainer(_PW_CFG, out, _mixed_source(), model_cfg=ModelConfig(**_PW), progress=False, device="cpu").run()
    finally:
        torch.distributed.destroy_process_group()
    _leave_without_teardown()


_PW_CFG = _cfg(model="pointworld", steps=2, batch_size=4, domain_weights=(), normalization_clips=4)


def test_two_process_pointworld_training_equals_one_process(tmp_path):
    # PointWorld adds two things GBND lacks: input statistics fitted at the start (each rank reads half of
    # the clips; the sums are reduced) and random order shuffling per stage (the same draw on every rank).
    from pointworld.config import ModelConfig

    assert ModelConfig(**_PW).shuffle_orders
    Trainer(_PW_CFG, tmp_path / "one", _mixed_source(), model_cfg=ModelConfig(**_PW), progress=False,
            device="cpu").run()
    mp.spawn(_ddp_pointworld_worker, args=(2, free_port(), str(tmp_path / "two")), nprocs=2, join=True)
    a, b = _params(tmp_path / "one" / "model.safetensors"), _params(tmp_path / "two" / "model.safetensors")
    assert not torch.equal(a["scene_std"], torch.ones_like(a["scene_std"]))
    # atol 1e-5: attention key biases get zero gradient up to float noise, which Adam's normalised step
    # turns into updates of up to ~lr (1e-4) whose sign is noise; every other parameter agrees to 1e-6.
    for k in a:
        torch.testing.assert_close(a[k], b[k], atol=1e-5, rtol=1e-5)
    losses = []
    for run in ("one", "two"):
        with open(tmp_path / run / "log.csv") as f:
            losses.append([float(r["loss"]) for r in csv.DictReader(f)])
    np.testing.assert_allclose(losses[0], losses[1], rtol=1e-5)  # the same forward passes, step by step
