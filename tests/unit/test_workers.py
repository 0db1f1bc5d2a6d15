"""OrderedPool (common/workers.py): per-item work in spawned processes, results back in submission order."""
from __future__ import annotations

import dataclasses
import itertools
import os
import time

import numpy as np
import pytest

from common.workers import OrderedPool


def slow_square(item: tuple[int, float]) -> int:
    value, delay = item
    time.sleep(delay)
    if value < 0:
        raise ValueError(f"negative value {value}")
    if value == 99:
        os._exit(3)        # a worker process that dies
    return value * value


def test_results_keep_the_submission_order_when_later_items_finish_first():
    pool = OrderedPool(slow_square, 2)
    pool.start()
    # 2 workers: item 0 sleeps longest, so item 1 finishes first, yet comes back second
    items = [(0, 0.6), (1, 0.0), (2, 0.3), (3, 0.0), (4, 0.0)]
    done = []
    for number, item in enumerate(items):
        done += pool.submit(item, context=number)
        assert len(pool) <= 2      # never more in flight than workers: the submit waited for the oldest
    done += pool.close()
    assert [d.context for d in done] == [0, 1, 2, 3, 4]
    assert [d.result for d in done] == [0, 1, 4, 9, 16]
    assert all(d.error is None for d in done)


def test_an_item_that_raises_comes_back_with_its_error_and_the_others_go_on():
    pool = OrderedPool(slow_square, 2)
    done = []
    for number, value in enumerate([2, -1, 3]):
        done += pool.submit((value, 0.0), context=number)
    done += pool.close()
    assert [d.context for d in done] == [0, 1, 2]
    assert [d.result for d in done] == [4, None, 9]
    assert isinstance(done[1].error, ValueError) and "negative value -1" in str(done[1].error)


def test_a_dead_worker_fails_the_items_in_flight_and_a_fresh_pool_takes_the_next():
    pool = OrderedPool(slow_square, 2)
    first = pool.submit((99, 0.0), context="dies")
    while len(pool):
        first += pool.finished()
        time.sleep(0.05)
    assert [d.context for d in first] == ["dies"] and first[0].error is not None
    assert pool.restarts == 1
    later = pool.submit((5, 0.0), context="after") + pool.close()
    assert [(d.context, d.result) for d in later] == [("after", 25)]


def test_workers_must_be_a_positive_count():
    for bad in (0, -1, 1.5):
        with pytest.raises(ValueError):
            OrderedPool(slow_square, bad)


def test_segmenter_workers_give_the_masks_of_one_process_in_frame_order(tmp_path):
    from common.recording import iter_recording
    from rws.testing.live import tiny_recording
    from services.segmenter.parallel import segment_in_worker, start_worker
    from services.segmenter.segment import SegmenterParams, segment_frame
    from services.segmenter.shape import segment_shape_columns
    frames = [f for f, _ in itertools.islice(iter_recording(tiny_recording(tmp_path / "t.mcap", scenes=1)), 6)]
    no_depth = dataclasses.replace(frames[2], depth_mm=None)
    frames.insert(3, no_depth)
    params = SegmenterParams()
    pool = OrderedPool(segment_in_worker, 2, start_worker, (params, None))
    done = []
    for number, frame in enumerate(frames):
        done += pool.submit(frame, context=number)
    done += pool.close()
    assert [d.context for d in done] == list(range(len(frames)))
    assert isinstance(done[3].error, ValueError) and "has no depth image" in str(done[3].error)
    for d, frame in zip(done, frames):
        if d.context == 3:
            continue
        expected = segment_frame(frame, params)
        segments, shape = d.result
        assert d.error is None and len(segments) == len(expected) > 0
        for got, want in zip(segments, expected):
            assert got.box == want.box and np.array_equal(got.mask, want.mask)
        # and the depth-shape columns the segmenter sends with them
        np.testing.assert_array_equal(shape, segment_shape_columns(frame, expected))


def test_workers_end_with_their_parent_killed(tmp_path):
    # a service killed with SIGKILL cannot stop its pool: the workers must not outlive it
    import signal
    import subprocess
    import sys
    script = ("import sys, os; sys.path.insert(0, os.getcwd()); from common.workers import OrderedPool; "
              "pool = OrderedPool(os.getpid, 2); pool.start(); "
              "print(' '.join(str(p) for p in pool._executor._processes), flush=True); "
              "import time; time.sleep(600)")
    parent = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    workers = [int(p) for p in parent.stdout.readline().split()]
    assert len(workers) == 2 and all(os.path.exists(f"/proc/{p}") for p in workers)
    parent.send_signal(signal.SIGKILL)
    parent.wait()
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and any(_alive(p) for p in workers):
        time.sleep(0.1)
    assert not any(_alive(p) for p in workers)


def _alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie, dead but not yet reaped by init, counts as ended)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False
