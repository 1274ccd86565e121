"""`pointworld eval --baselines gbnd` finds the GBND checkpoint shipped beside the model."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pointworld.cli import main
from pointworld.data.shards import ShardWriter
from pointworld.eval import commands
from tests.conftest import random_raw_clip


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    out = tmp_path_factory.mktemp("shards")
    rng = np.random.default_rng(3)
    with ShardWriter(out, max_clips_per_shard=2, compact=True) as writer:
        for i in range(2):  # 11 frames: the shipped models' horizon is 10
            writer.write(random_raw_clip(rng, f"clip{i:02d}", frames=11))
    return out


def test_eval_uses_the_shipped_gbnd_without_a_flag(shards, capsys, monkeypatch):
    shipped = commands.shipped_gbnd_checkpoint()
    assert shipped is not None and shipped.parent.name == "gbnd"  # committed beside pointworld/checkpoints/tiny
    assert main(["eval", "--data", str(shards), "--baselines", "zero_motion,gbnd", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["gbnd_checkpoint"] == str(shipped)
    gbnd, zero = result["baselines"]["gbnd"], result["baselines"]["zero_motion"]
    assert gbnd["num_clips"] == 2 and gbnd["l2"] != zero["l2"]  # a trained model that moves points, not a stand-in
    monkeypatch.setattr(commands, "shipped_gbnd_checkpoint", lambda: None)  # a bare install: the flag is named
    assert main(["eval", "--data", str(shards), "--baselines", "gbnd"]) == 2
    assert "--gbnd-checkpoint" in capsys.readouterr().err
