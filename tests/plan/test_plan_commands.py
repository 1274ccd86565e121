"""`pointworld plan run` and `pointworld plan bench --quick` end to end in simulation (oracle and baselines)."""

from __future__ import annotations

import json

from pointworld.cli import main


def test_plan_run_with_the_oracle_writes_a_picture_and_a_report(tmp_path, capsys):
    out = tmp_path / "run"
    rc = main(["plan", "run", "--family", "push_box", "--index", "0", "--dynamics", "oracle", "--profile", "quick",
               "--samples", "4", "--iterations", "1", "--out", str(out), "--json"])  # fmt: skip
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    report = json.loads((out / "report.json").read_text())
    assert (out / "plan.png").stat().st_size > 10_000
    assert set(report["plans"][0]["costs"]) == {"task", "task_all", "proximity", "path_length", "reachability",
                                                "total"}  # fmt: skip
    assert summary["dynamics_calls"] > 0 and summary["planning_s"] > 0
    # the oracle predicts what execution then does (the same simulator and executor)
    assert abs(report["predicted_error_m"] - report["final_error_m"]) < 0.01


def test_plan_bench_quick_runs_and_resumes(tmp_path, capsys):
    out = tmp_path / "bench.json"
    args = ["plan", "bench", "--quick", "--tasks", "push_box", "--dynamics", "zero_motion", "gripper_follow",
            "--out", str(out), "--json", "--no-progress"]  # fmt: skip
    assert main(args) == 0
    result = json.loads(out.read_text())
    rows = {(r["dynamics"], r["mode"]): r for r in result["table"]}
    assert set(rows) == {("zero_motion", "open_loop"), ("gripper_follow", "open_loop")}
    for r in rows.values():
        assert r["n"] == 1 and 0.0 <= r["success_rate"] <= 1.0 and r["final_error_m"] > 0
    episodes = out.with_name(out.name + ".episodes.jsonl").read_text().splitlines()
    assert len(episodes) == 2
    capsys.readouterr()
    assert main(args) == 0  # resumed: nothing left to run, nothing appended
    assert len(out.with_name(out.name + ".episodes.jsonl").read_text().splitlines()) == 2


def test_bad_arguments_name_the_option(tmp_path, capsys):
    cases = [
        (["plan", "run", "--family", "push_box", "--dynamics", "physics", "--out", str(tmp_path)], "--dynamics"),
        (["plan", "run", "--dynamics", "oracle", "--out", str(tmp_path)], "--task / --family"),
        (["plan", "bench", "--quick", "--tasks", "juggle", "--out", str(tmp_path / "b.json")], "--tasks"),
        (["plan", "run", "--task", str(tmp_path / "none.json"), "--dynamics", "oracle", "--out", str(tmp_path)],
         "--task: no such file"),
    ]  # fmt: skip
    for argv, field in cases:
        assert main(argv) == 2
        assert field in capsys.readouterr().err
