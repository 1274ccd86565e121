"""The training loop: AdamW + warm-up/cosine, mixed-domain batches, AMP, logs, checkpoints, exact resume, DDP.

A run folder holds:
    config.json                     resolved TrainConfig + model spec (written once, at the start)
    checkpoints/step_XXXXXXXX.safetensors   the last `keep_checkpoints` training checkpoints
    log.csv                         one row per `log_every` steps (always on)
    eval.csv                        one row per periodic evaluation (when eval data is given)
    tensorboard/                    TensorBoard event files (train/* and eval/* scalars), with the `tensorboard` extra
    model.safetensors               the final weights + config (no optimiser), for eval / demo / shipping

Optimiser: AdamW with the tables' single weight decay (1e-2) on every trainable parameter, norms and
biases included (Tables 3 and 5 name no exclusions); gradients are clipped to a global l2 norm of
`grad_clip` (5) after DDP has averaged them.

Exact resume: a checkpoint stores the model, AdamW state, the step (the schedule is a function of it),
each process's data position and domain-sampling RNG, and torch RNG states; the per-step torch seed is a
function of (seed, step). Restarting the same command after `kill -9` continues from the newest
checkpoint and ends with the same parameters as an uninterrupted run.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import io
import json
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from tqdm import tqdm

from pointworld.atomic import atomic_write_text
from pointworld.config import EvalConfig, TrainConfig, config_from_dict
from pointworld.data.collate import collate_clips
from pointworld.errors import CorruptFileError
from pointworld.model.allocator import keep_freed_memory
from pointworld.model.registry import build_model, default_model_config, model_config_class, model_spec
from pointworld.train.checkpoint import (
    checkpoint_path,
    list_checkpoints,
    load_checkpoint,
    prune_checkpoints,
    restore_torch_rng,
    save_checkpoint,
)
from pointworld.train.data import ClipStream, MixedClipSource, worker_clip
from pointworld.train.distributed import DistInfo, barrier, init_distributed, mean_over_processes
from pointworld.train.loss import pointworld_loss
from pointworld.train.rollout import rollout_forward, teacher_forced_windows
from pointworld.train.schedule import learning_rate
from pointworld.types import FlowClip

# TrainConfig fields that may change between a run and its resumption (bookkeeping, not optimisation).
RESUMABLE_CHANGES = frozenset(
    {"steps", "log_every", "checkpoint_every", "keep_checkpoints", "eval_every", "eval_max_clips", "num_workers",
     "normalization_clips", "precision", "distance_cache_mb"}
)
LOG_COLUMNS = ("step", "loss", "huber", "log_var", "sim_log_var", "supervised", "lr", "grad_norm", "clips_per_s",
               "elapsed_s", "gate", "motion")
EVAL_COLUMNS = ("step", "l2", "l2_moved", "l2_static", "num_clips")


def _canonical_spec(spec: dict[str, Any]) -> dict[str, Any]:
    """A saved model spec with the config fields added since it was written filled in with their defaults."""
    cfg = config_from_dict(model_config_class(spec["name"]), spec["config"])
    return json.loads(json.dumps(model_spec(spec["name"], cfg)))


class CsvLog:
    """Append-only CSV with a fixed header; `truncate_after(step)` drops rows a crash left past a checkpoint."""

    def __init__(self, path: Path, columns: Sequence[str]) -> None:
        self.path, self.columns = path, tuple(columns)

    def truncate_after(self, step: int) -> None:
        if not self.path.exists():
            return
        # A kill during an append can leave a torn last row, a power loss zero-filled blocks (NUL bytes, which
        # csv refuses): read what decodes, drop NULs, keep only complete rows up to `step`.
        text = self.path.read_text(encoding="utf-8", errors="replace").replace("\0", "")
        reader = csv.DictReader(io.StringIO(text, newline=""))
        rows = [r for r in reader if _complete(r, self.columns) and int(r["step"]) <= step]
        text = ",".join(self.columns) + "\n" + "".join(",".join(r[c] for c in self.columns) + "\n" for r in rows)
        atomic_write_text(self.path, text)

    def append(self, row: dict[str, Any]) -> None:
        new = not self.path.exists()
        with self.path.open("a", newline="") as f:
            writer = csv.writer(f)
            if new:
                writer.writerow(self.columns)
            writer.writerow([_fmt(row.get(c, "")) for c in self.columns])


def _complete(row: dict[str, Any], columns: Sequence[str]) -> bool:
    return all(row.get(c) is not None for c in columns) and str(row["step"]).isdigit()


def _fmt(value: Any) -> str:
    return f"{value:.6g}" if isinstance(value, float) else str(value)


def _tensorboard(folder: Path, step: int):
    """A SummaryWriter into `folder` that hides events past `step` (the resumed checkpoint's step) from
    earlier runs, or None."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # the `tensorboard` extra is optional; CSV is the always-on log
        return None
    return SummaryWriter(str(folder), purge_step=step + 1 if step > 0 else None)


class Trainer:
    """Trains one world model on one or more clip sources (see module docstring).

    sources: iterables of FlowClips (one per data folder / domain), each deterministic given its seed and
    epoch and already split across DDP ranks; eval_clips: a zero-argument callable returning an iterable
    of evaluation FlowClips, or None; model_cfg: overrides the default config of cfg.model.
    """

    def __init__(
        self,
        cfg: TrainConfig,
        out_dir: str | Path,
        sources: Sequence[Iterable[FlowClip]],
        eval_clips: Callable[[], Iterable[FlowClip]] | None = None,
        model_cfg: Any = None,
        horizon: int = 10,
        device: str | None = None,
        progress: bool = True,
        dist_info: DistInfo | None = None,
    ) -> None:
        self.cfg = cfg
        self.out = Path(out_dir)
        self.info = dist_info or init_distributed(device)
        if self.info.device.type == "cpu":
            keep_freed_memory()  # glibc would unmap and refault every large temporary of a step (model.allocator)
        if cfg.batch_size % self.info.world_size:
            raise ValueError(f"batch_size: {cfg.batch_size} is not divisible by {self.info.world_size} processes")
        if cfg.steps <= 0:
            raise ValueError(f"steps: must be positive, got {cfg.steps}")
        self.local_batch = cfg.batch_size // self.info.world_size
        self.progress = progress
        self.eval_clips = eval_clips
        # Autoregressive rollouts (A.2) train a one-step model applied H times.
        model_horizon = horizon if cfg.rollout == "chunked" else 1
        self.model_cfg = model_cfg if model_cfg is not None else default_model_config(
            cfg.model, cfg.preset, model_horizon
        )
        self.spec = model_spec(cfg.model, self.model_cfg)

        torch.manual_seed(cfg.seed)  # identical initialisation on every rank
        self.model = build_model(cfg.model, self.model_cfg).to(self.info.device)
        if not any(p.requires_grad for p in self.model.parameters()):
            raise ValueError(f"model: {cfg.model!r} has no trainable parameters")
        if cfg.displacement_scale is not None and not hasattr(self.model, "displacement_scale"):
            raise ValueError(f"displacement_scale: the {cfg.model!r} model has no displacement scale to set")
        self.optimizer = torch.optim.AdamW(
            [p for p in self.model.parameters() if p.requires_grad],
            lr=cfg.lr,
            betas=cfg.betas,
            weight_decay=cfg.weight_decay,
            # one fused kernel over all parameters instead of ~10 ops per parameter: 4.5x faster on one CPU thread
            # for tiny's 192 tensors (41 -> 9 ms a step), same update within float rounding
            fused=self.info.device.type in ("cpu", "cuda"),
        )
        self.ddp: nn.Module = self.model
        if self.info.distributed:
            ids = [self.info.device.index] if self.info.device.type == "cuda" else None
            self.ddp = DistributedDataParallel(self.model, device_ids=ids)
        # PointWorld's scene features need each clip's robot distances (kd-tree queries, ~10 % of a step): a
        # shard source with a distance cache brings them (train.commands), else data workers compute them beside
        # the training process. Workers send no RGB-D views: no step reads them (worker_clip)
        prepare = functools.partial(worker_clip, robot_distance=cfg.model == "pointworld")
        self.data = MixedClipSource(
            [ClipStream(s, cfg.num_workers, prepare) for s in sources], cfg.domain_weights, seed=cfg.seed
        )
        self.step = 0
        self.elapsed = 0.0
        self.resumed_from: int | None = None
        self.writer = None  # TensorBoard SummaryWriter while run() is running (main process, extra installed)

    # -- state -----------------------------------------------------------------------------------

    def _gather(self, obj: Any) -> list[Any]:
        if not self.info.distributed:
            return [obj]
        out: list[Any] = [None] * self.info.world_size
        dist.all_gather_object(out, obj)
        return out

    def _meta(self) -> dict[str, Any]:
        return {
            "step": self.step,
            "elapsed_s": self.elapsed,
            "train_config": dataclasses.asdict(self.cfg),
            "model": self.spec,
            "world_size": self.info.world_size,
            "data": self._gather(self.data.state_dict()),
        }

    def save(self) -> Path:
        """Write a checkpoint of the current state (collective under DDP; rank 0 writes)."""
        meta = self._meta()
        path = checkpoint_path(self.out / "checkpoints", self.step)
        if self.info.is_main:
            save_checkpoint(path, self.model.state_dict(), self.optimizer.state_dict(), meta)
            prune_checkpoints(self.out / "checkpoints", self.cfg.keep_checkpoints)
        barrier()
        return path

    def _check_resumable(self, saved: dict[str, Any]) -> None:
        now = dataclasses.asdict(self.cfg)
        # a field added after the run started holds its default there (new fields default to the old behaviour)
        saved = dataclasses.asdict(config_from_dict(TrainConfig, saved))
        changed = sorted(
            k for k in now if k not in RESUMABLE_CHANGES and json.dumps(now[k]) != json.dumps(saved.get(k))
        )
        if changed:
            raise ValueError(
                f"--out {self.out}: holds a run with different settings ({', '.join(changed)}); "
                "use a new --out folder or the same settings"
            )

    def _load_newest_good(self, folder: Path) -> tuple[Any, Any, dict[str, Any]] | None:
        """The newest checkpoint in `folder` that decodes, or None when there is none at all.

        A damaged one (truncated, flipped bytes, not a checkpoint) is reported on stderr, skipped and kept
        as `<name>.corrupt` (so pruning never keeps it in place of a good one, and it can still be
        inspected). Every rank reads the same files, so every rank falls back to the same step. All
        damaged: CorruptFileError, and nothing is renamed.
        """
        found = list_checkpoints(folder)
        damaged: list[tuple[Path, CorruptFileError]] = []
        for step, path in reversed(found):
            try:
                loaded = load_checkpoint(path)
            except CorruptFileError as exc:
                damaged.append((path, exc))
                continue
            barrier()  # every rank has listed the folder before rank 0 moves damaged files aside
            if damaged and self.info.is_main:
                for bad, exc in damaged:
                    bad.replace(bad.with_name(bad.name + ".corrupt"))
                    print(f"pointworld train: warning: damaged checkpoint {exc}; kept as {bad.name}.corrupt",
                          file=sys.stderr)
                print(f"pointworld train: resuming from the newest good checkpoint, {path.name} (step {step})",
                      file=sys.stderr)
            return loaded
        if damaged:
            raise CorruptFileError(
                folder, f"every checkpoint is damaged ({damaged[0][1]}); remove them to start over, or use a new "
                "--out"
            )
        return None

    def _final_model_intact(self) -> bool:
        """Whether the run folder's model.safetensors exists and decodes; a damaged one is written again from
        the final checkpoint (every rank reads the same file, so all decide alike)."""
        path = self.out / "model.safetensors"
        if not path.exists():
            return False
        try:
            load_checkpoint(path)
        except CorruptFileError as exc:
            if self.info.is_main:
                print(f"pointworld train: warning: damaged final model {exc}; writing it again", file=sys.stderr)
            return False
        return True

    def resume(self) -> bool:
        """Load the newest good checkpoint in the run folder, if any. Returns whether it resumed."""
        folder = self.out / "checkpoints"
        if self.info.is_main and folder.is_dir():
            for stale in folder.glob(".step_*.tmp"):  # temporary files of a write that a kill interrupted
                stale.unlink(missing_ok=True)
        barrier()
        loaded = self._load_newest_good(folder)
        if loaded is None:
            return False
        model_state, optim_state, meta = loaded
        self._check_resumable(meta["train_config"])
        if _canonical_spec(meta["model"]) != json.loads(json.dumps(self.spec)):
            raise ValueError(f"--out {self.out}: the checkpoint's model differs from this run's model")
        if meta["world_size"] != self.info.world_size:
            raise ValueError(
                f"--out {self.out}: checkpoint was written by {meta['world_size']} processes, this run has "
                f"{self.info.world_size}; exact resume needs the same process count: rerun with --processes "
                f"{meta['world_size']} (or that many torchrun processes), or train into a new --out"
            )
        self.model.load_state_dict(model_state)
        self.optimizer.load_state_dict(optim_state)
        self.data.load_state_dict(meta["data"][self.info.rank])
        restore_torch_rng(meta["torch_rng"])
        self.step, self.elapsed, self.resumed_from = int(meta["step"]), float(meta["elapsed_s"]), int(meta["step"])
        return True

    # -- loop ------------------------------------------------------------------------------------

    def _train_step(self) -> tuple[dict[str, float], float]:
        cfg = self.cfg
        lr = learning_rate(self.step, cfg.lr, cfg.steps, cfg.warmup_steps, cfg.min_lr_ratio)
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        # Per-step seed: randomness inside the model (order shuffling, DropPath) is a function of (seed, step)
        # alone. Not of the rank: every rank must draw the same order permutation as one process would for
        # the whole global batch, or W processes would not train as one (DDP equivalence).
        torch.manual_seed(cfg.seed * 1_000_003 + self.step * 7919)
        batch = collate_clips(self.data.next_clips(self.local_batch)).to(self.info.device, non_blocking=True)
        use_amp = (cfg.amp and self.info.device.type == "cuda") or cfg.precision == "bf16"
        with torch.autocast(device_type=self.info.device.type, dtype=torch.bfloat16, enabled=use_amp):
            positions, log_var = rollout_forward(self.ddp, batch, cfg.rollout, self.step, cfg.self_feeding_warmup)
        gate_aux = getattr(self.model, "gate_aux", None) if cfg.rollout == "chunked" else None
        loss, parts = pointworld_loss(positions, log_var, batch, cfg.loss, gate_aux=gate_aux)
        if not torch.isfinite(loss):
            raise FloatingPointError(f"training: non-finite loss at step {self.step}: {parts}")
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(self.model.parameters(), cfg.grad_clip)
        self.optimizer.step()
        self.step += 1
        return dict(parts, lr=lr, grad_norm=float(grad_norm)), float(batch.batch_size * self.info.world_size)

    def _evaluate(self) -> dict[str, Any] | None:
        if self.eval_clips is None:
            return None
        result = None
        if self.info.is_main:
            from pointworld.eval.runner import evaluate_models, make_strategy

            self.model.eval()
            with torch.no_grad():
                res = evaluate_models(
                    {"model": self.model}, self.eval_clips(), EvalConfig(), self.info.device,
                    max_clips=self.cfg.eval_max_clips,
                    strategies={"model": make_strategy(self.model, None)},  # a one-step model is rolled out
                )
            self.model.train()
            result = res["model"]
            row = {k: result[k] for k in EVAL_COLUMNS if k != "step"}
            CsvLog(self.out / "eval.csv", EVAL_COLUMNS).append(dict(row, step=self.step))
            if self.writer is not None:
                for k in ("l2", "l2_moved", "l2_static"):
                    self.writer.add_scalar(f"eval/{k}", result[k], self.step)
        barrier()
        return result

    def _fit_normalization(self) -> None:
        """Fit the model's input statistics (PointWorldModel.fit_normalization) on the first clips of each
        source, read through fresh iterators so the training streams' positions are untouched.

        Under DDP each rank reads the first normalization_clips / (sources · W) clips of its share and the
        statistics are summed over ranks; sources deal clips to ranks round-robin, so when W divides the
        per-source count every rank sets exactly the statistics one process would fit on its first clips.
        A fresh run() always calls this, replacing statistics set on the model beforehand; to keep your own,
        train with normalization_clips = 0.
        """
        fit = getattr(self.model, "fit_normalization", None)
        if fit is None or self.cfg.normalization_clips <= 0:
            return
        world = self.info.world_size
        per_source = max(1, self.cfg.normalization_clips // len(self.data.streams) // world)
        clips: list[FlowClip] = []
        for stream in self.data.streams:
            if hasattr(stream.source, "set_epoch"):
                stream.source.set_epoch(0)
            for n, clip in enumerate(stream.source):
                if n >= per_source:
                    break
                clips.append(clip)
        size = max(1, self.local_batch)
        batches = [collate_clips(clips[i : i + size]).to(self.info.device) for i in range(0, len(clips), size)]
        if getattr(self.model_cfg, "horizon", None) == 1 and batches and batches[0].horizon > 1:
            # A one-step model (autoregressive rollouts) is fitted on the one-step problems it trains on.
            batches = [window for batch in batches for window in teacher_forced_windows(batch)]
        fit(batches, reduce=self._sum_over_processes if self.info.distributed else None)

    def _sum_over_processes(self, values: torch.Tensor) -> torch.Tensor:
        out = values.to(self.info.device)  # NCCL reduces device tensors only
        dist.all_reduce(out)
        return out

    def run(self) -> dict[str, Any]:
        """Train to cfg.steps (resuming if the run folder has a checkpoint). Returns a summary dict."""
        cfg, main = self.cfg, self.info.is_main
        if not self.resume():
            self._fit_normalization()
            if cfg.init_from:  # after the fit: the checkpoint's statistics win, new channels keep the fitted ones
                from pointworld.train.warm_start import warm_start

                warm_start(self.model, cfg.init_from)
            if cfg.displacement_scale is not None:  # replaces the fitted RMS
                self.model.displacement_scale.fill_(cfg.displacement_scale)
        if main:
            self.out.mkdir(parents=True, exist_ok=True)
            atomic_write_text(self.out / "config.json", json.dumps(
                {"train_config": dataclasses.asdict(cfg), "model": self.spec}, indent=2))
        log = CsvLog(self.out / "log.csv", LOG_COLUMNS)
        if main:
            log.truncate_after(self.step)
            CsvLog(self.out / "eval.csv", EVAL_COLUMNS).truncate_after(self.step)
        # purge_step: on resume, TensorBoard hides what a killed run logged past the checkpoint (as the CSVs drop it).
        self.writer = writer = _tensorboard(self.out / "tensorboard", self.step) if main else None
        bar = tqdm(total=cfg.steps, initial=self.step, disable=not (self.progress and main), unit="step",
                   dynamic_ncols=True)
        self.model.train()
        rate, row, last_eval = 0.0, {}, None
        try:
            while self.step < cfg.steps:
                t0 = time.perf_counter()
                parts, clips = self._train_step()
                dt = time.perf_counter() - t0
                self.elapsed += dt
                rate = clips / dt if rate == 0 else 0.9 * rate + 0.1 * clips / dt
                bar.update(1)
                bar.set_postfix(loss=f"{parts['loss']:.4g}", clips_s=f"{rate:.3g}")
                if self.step % cfg.log_every == 0 or self.step == cfg.steps:
                    row = mean_over_processes(parts, self.info.device)
                    if main:
                        log.append(dict(row, step=self.step, clips_per_s=rate, elapsed_s=self.elapsed))
                        if writer is not None:
                            for k, v in row.items():
                                writer.add_scalar(f"train/{k}", v, self.step)
                if cfg.eval_every and self.step % cfg.eval_every == 0 and self.step < cfg.steps:
                    last_eval = self._evaluate()
                if self.step % cfg.checkpoint_every == 0 or self.step == cfg.steps:
                    self.save()
            if self.resumed_from != cfg.steps or not self._final_model_intact():
                last_eval = self._evaluate() or last_eval
                meta = {k: v for k, v in self._meta().items() if k != "data"}  # collective: every rank
                if main:
                    save_checkpoint(self.out / "model.safetensors", self.model.state_dict(), None, meta)
        finally:
            bar.close()
            if writer is not None:
                writer.close()
            self.writer = None
        barrier()
        return {
            "out": str(self.out),
            "steps": self.step,
            "resumed_from": self.resumed_from,
            "final_loss": row.get("loss", float("nan")),  # the last step's, averaged over processes (as logged)
            "clips_per_s": rate,
            "elapsed_s": self.elapsed,
            "eval": last_eval,
        }
