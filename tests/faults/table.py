"""Print the fault table: file kind x damage -> command, exit status, first words of its message (markdown).

    OMP_NUM_THREADS=1 .venv/bin/python -m tests.faults.table

Builds the same tiny files as the fault tests (tests/faults/test_faults_*.py, which assert these outcomes),
damages a fresh copy for every row, runs the real CLI in this process and prints what a user sees.
Temporary paths are shown as <tmp>.
"""

from __future__ import annotations

import contextlib
import io
import shutil
import tempfile
from pathlib import Path

import numpy as np
import torch

from pointworld.cli import main
from tests.faults import damage


def _run(argv: list[str], tmp: Path) -> tuple[int, str]:
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = main(argv)
    lines = [line for line in err.getvalue().splitlines() if line.strip()]
    text = " / ".join(lines).replace(str(tmp), "<tmp>")
    return code, text if len(text) <= 230 else text[:227] + "..."


def _row(kind: str, hurt: str, command: str, code: int, message: str) -> str:
    return f"| {kind} | {hurt} | `{command}` | {code} | {message.replace('|', '/')} |"


def shard_rows(tmp: Path) -> list[str]:
    from tests.faults import test_faults_shards as t

    t._write(tmp / "pristine" / "good", "clip", 37, 1)
    t._write(tmp / "pristine" / "other", "else", 120, 2)
    rows = []
    for case, (hurt, _, _) in t.CASES.items():
        folder = tmp / "case"
        shutil.rmtree(folder, ignore_errors=True)
        shutil.copytree(tmp / "pristine" / "good", folder)
        hurt(folder, tmp / "pristine" / "other") if hurt is t._swapped_manifest else hurt(folder)
        for name, argv in (("data info", ["data", "info", str(folder)]),
                           ("data verify", ["data", "verify", str(folder)]),
                           ("eval", ["eval", "--data", str(folder), "--baselines", "zero_motion"])):
            code, msg = _run(argv, tmp)
            kind = "manifest" if "manifest" in case else "shard"
            rows.append(_row(kind, case, f"{name} DIR", code, msg or "(summary printed)"))
    from pointworld.data.shards import ShardWriter
    from pointworld.errors import CorruptFileError

    for case in ("truncated shard", "another folder's manifest"):  # what `sim generate` meets on resume
        folder = tmp / "case"
        shutil.rmtree(folder, ignore_errors=True)
        shutil.copytree(tmp / "pristine" / "good", folder)
        hurt = t.CASES[case][0]
        hurt(folder, tmp / "pristine" / "other") if hurt is t._swapped_manifest else hurt(folder)
        try:
            ShardWriter(folder, max_clips_per_shard=2)
            msg = "resumed"
        except CorruptFileError as exc:
            msg = f"CorruptFileError: {exc}".replace(str(tmp), "<tmp>")
        kind = "manifest" if "manifest" in case else "shard"
        rows.append(_row(kind, case, "ShardWriter resume (sim generate --out DIR)", "1", msg))
    return rows


def checkpoint_rows(tmp: Path) -> list[str]:
    from pointworld.config import model_preset
    from pointworld.model.inference import save_model
    from pointworld.model.pointworld import PointWorldModel
    from pointworld.train.checkpoint import list_checkpoints
    from tests.faults import test_faults_checkpoints as t
    from tests.faults.test_faults_shards import _write

    _write(tmp / "data", "clip", 40, 3)
    _run(t._train_argv(tmp / "data", tmp / "run"), tmp)
    torch.manual_seed(0)
    import dataclasses

    save_model(PointWorldModel(dataclasses.replace(model_preset("tiny"), horizon=3)).eval(), tmp / "pw")
    rows = []
    for fmt, src in (("training checkpoint", "run"), ("inference checkpoint", "pw")):
        for case, (hurt, _) in t.CHECKPOINT_DAMAGE.items():
            folder = tmp / "ck"
            shutil.rmtree(folder, ignore_errors=True)
            shutil.copytree(tmp / src, folder)
            hurt(folder / "model.safetensors")
            code, msg = _run(["eval", "--checkpoint", str(folder), "--data", str(tmp / "data")], tmp)
            rows.append(_row(fmt, case, "eval --checkpoint DIR", code, msg))
            if src == "pw":
                code, msg = _run(["demo", "--checkpoint", str(folder), "--out", str(tmp / "demo")], tmp)
                rows.append(_row(fmt, case, "demo --checkpoint DIR", code, msg))
                code, msg = _run(["plan", "run", "--family", "push_box", "--dynamics", "model", "--checkpoint",
                                  str(folder), "--out", str(tmp / "plan")], tmp)
                rows.append(_row(fmt, case, "plan run --checkpoint DIR", code, msg))
    for case in ("newest truncated, one before flipped", "every checkpoint truncated"):
        run = tmp / "resume"
        shutil.rmtree(run, ignore_errors=True)
        shutil.copytree(tmp / "run", run)
        (run / "model.safetensors").unlink()
        found = list_checkpoints(run / "checkpoints")
        if case.startswith("newest"):
            damage.truncate(found[-1][1], 0.7)
            t._flip_tensor_byte(found[-2][1])
        else:
            for _, path in found:
                damage.truncate(path, 0.9)
        code, msg = _run(t._train_argv(tmp / "data", run), tmp)
        rows.append(_row("training checkpoint (resume)", case, "train ... --out RUN", code, msg))
    for kind, case in (("final model.safetensors", "truncated (run finished)"),
                       ("log.csv", "NUL-filled and binary tail")):
        run = tmp / "resume"
        shutil.rmtree(run, ignore_errors=True)
        shutil.copytree(tmp / "run", run)
        if kind == "log.csv":
            (run / "model.safetensors").unlink()
            with open(run / "log.csv", "ab") as f:
                f.write(b"\x00" * 700 + b"5,1.0,\xff\xfe")
        else:
            damage.truncate(run / "model.safetensors", 0.5)
        code, msg = _run(t._train_argv(tmp / "data", run), tmp)
        rows.append(_row(kind, case, "train ... --out RUN", code, msg or "(resumed; complete rows kept)"))
    return rows


def input_rows(tmp: Path) -> list[str]:
    from pointworld.annotate.episode import read_episode, write_episode
    from pointworld.errors import CorruptFileError
    from pointworld.plan.families import default_task
    from pointworld.plan.task import save_task
    from tests.faults import test_faults_inputs as t

    rows = []
    for case, hurt in (("truncated", lambda p: damage.truncate(p, 0.5)),
                       ("random bytes", lambda p: damage.random_bytes(p, seed=2)),
                       ("JSON list", lambda p: damage.wrong_type(p, "json"))):
        path = save_task(default_task("push_box", 0, 0), tmp / "task.json")
        hurt(path)
        code, msg = _run(["plan", "run", "--task", str(path), "--dynamics", "zero_motion", "--out",
                          str(tmp / "o")], tmp)
        rows.append(_row("task file", case, "plan run --task FILE", code, msg))
    for case, (hurt, _) in t.EPISODE_DAMAGE.items():
        folder = tmp / "ep"
        shutil.rmtree(folder, ignore_errors=True)
        write_episode(t._episode(), folder)
        hurt(folder)
        try:
            read_episode(folder)
            msg = "read without error"
        except CorruptFileError as exc:
            msg = f"CorruptFileError: {exc}".replace(str(tmp), "<tmp>")
        rows.append(_row("episode folder", case, "read_episode (no CLI yet)", "-", msg))
    return rows


def main_table() -> None:
    torch.set_num_threads(1)
    np.seterr(all="ignore")
    print("| file kind | damage | command | exit | message (stderr) |")
    print("|---|---|---|---|---|")
    for rows in (shard_rows, checkpoint_rows, input_rows):
        with tempfile.TemporaryDirectory() as tmp:
            for row in rows(Path(tmp)):
                print(row, flush=True)


if __name__ == "__main__":
    main_table()
