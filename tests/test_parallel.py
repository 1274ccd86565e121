"""pointworld.parallel: batches that keep every thread busy, and a thread map that keeps order, sets each worker's
torch threads and leaves the caller's alone."""

from __future__ import annotations

import threading

import pytest
import torch

from pointworld.parallel import available_cpus, default_threads, split, thread_map


def test_split_keeps_one_threads_batches_and_gives_every_thread_work():
    sizes = lambda parts: [p.stop - p.start for p in parts]  # noqa: E731
    assert sizes(split(40, 16, 1)) == [16, 16, 8]  # one thread: the plain batches
    assert sizes(split(8, 8, 2)) == [4, 4]
    assert sizes(split(5, 16, 2)) == [3, 2]
    assert sizes(split(100, 16, 2)) == [16] * 6 + [4]  # enough for both threads already
    assert sizes(split(1, 16, 4)) == [1] and split(0, 16, 2) == []
    parts = split(37, 8, 3)
    assert parts[0].start == 0 and parts[-1].stop == 37
    assert all(a.stop == b.start for a, b in zip(parts, parts[1:]))


def test_thread_map_keeps_order_and_sets_torch_threads_per_worker_only():
    before = torch.get_num_threads()
    seen = []

    def work(x):
        seen.append((threading.get_ident(), torch.get_num_threads()))
        return x * x

    assert thread_map(work, list(range(7)), 2) == [x * x for x in range(7)]
    assert {n for _, n in seen} == {max(1, available_cpus() // 2)}
    assert threading.get_ident() not in {t for t, _ in seen}
    assert torch.get_num_threads() == before
    seen.clear()
    assert thread_map(work, [3], 4) == [9] and seen[0][0] == threading.get_ident()  # one item: no pool


def test_thread_map_raises_a_workers_error():
    def work(x):
        if x == 2:
            raise ValueError("bad item 2")
        return x

    with pytest.raises(ValueError, match="bad item 2"):
        thread_map(work, [0, 1, 2, 3], 2)


def test_default_threads_uses_the_cpus_on_cpu_and_one_thread_elsewhere():
    assert default_threads("cpu") == max(1, min(available_cpus(), 8))
    assert default_threads("meta") == 1


def test_thread_map_runs_work_under_the_callers_grad_and_autocast_modes():
    def modes(_):
        return torch.is_grad_enabled(), torch.is_inference_mode_enabled(), torch.is_autocast_enabled("cpu")

    with torch.no_grad():
        assert set(thread_map(modes, [0, 1, 2], 2)) == {(False, False, False)}
    with torch.inference_mode():
        assert set(thread_map(modes, [0, 1, 2], 2)) == {(False, True, False)}
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert set(thread_map(modes, [0, 1, 2], 2)) == {(True, False, True)}
        dtypes = thread_map(lambda _: torch.get_autocast_dtype("cpu"), [0, 1], 2)
        assert dtypes == [torch.bfloat16] * 2
    assert set(thread_map(modes, [0, 1, 2], 2)) == {(True, False, False)}
