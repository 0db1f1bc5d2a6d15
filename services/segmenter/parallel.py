"""Frames segmented in worker processes (common.workers.OrderedPool), in the order they came.

The live segmenter service and ``rws eval``'s automatic segmentation both
use it: one frame's segmentation is serial Python and numpy, so in one
process a 2-core machine segments on one core. Kept out of service.py, which
runs as ``__main__``: a spawned worker imports this module by name.
"""
from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import TypeVar

from common.params import non_negative_int, param
from common.threads import LIGHT, apply_thread_policy, usable_cpus
from common.types import Frame, Segment
from common.workers import OrderedPool
from services.segmenter.segment import SegmenterParams, segment_frame

Item = TypeVar("Item")
MAX_AUTO_WORKERS = 2


@dataclass(frozen=True)
class SegmentWorkers:
    """How many processes segment frames (the segmenter service's and rws eval's --segment-workers)."""

    segment_workers: int = param(0, type=non_negative_int,
                         help="processes segmenting frames side by side, in frame order (0: one per usable CPU, "
                              "at most 2; 1: in this process). One frame's segmentation is serial Python and "
                              "numpy, so one process segments on one core")


def worker_count(requested: int) -> int:
    """SegmentWorkers.segment_workers resolved: ``requested`` itself, or for 0 one per usable CPU, at most 2."""
    return requested or min(MAX_AUTO_WORKERS, usable_cpus())


_params: SegmenterParams | None = None


def start_worker(params: SegmenterParams, threads: int | None) -> None:
    """A worker's initializer: the parameters every frame is segmented with, and one thread (or ``threads``)."""
    global _params
    apply_thread_policy(LIGHT, threads)
    _params = params


def segment_in_worker(frame: Frame) -> list[Segment]:
    """:func:`segment_frame` of ``frame`` with the worker's parameters."""
    if _params is None:
        raise RuntimeError("segment_in_worker runs in a worker started with start_worker")
    return segment_frame(frame, _params)


def segmented_in_order(items: Iterable[Item], frame_of: Callable[[Item], Frame | None], params: SegmenterParams,
                       workers: int) -> Iterator[tuple[Item, list[Segment] | None]]:
    """Each item with the segments of its frame, in the order of ``items``; None where ``frame_of`` gives None.

    With ``workers`` 1 the frames are segmented here, one after the other; with
    more, in that many worker processes, at most ``workers`` frames ahead of
    what was yielded. An error segmenting a frame is raised here, as in one
    process.
    """
    if workers <= 1:
        for item in items:
            frame = frame_of(item)
            yield item, None if frame is None else segment_frame(frame, params)
        return
    pool = OrderedPool(segment_in_worker, workers, start_worker, (params, None))
    try:
        for item in items:
            frame = frame_of(item)
            done = pool.submit(frame, item) if frame is not None else pool.finished(wait_for=len(pool))
            for finished in done:
                if finished.error is not None:
                    raise finished.error
                yield finished.context, finished.result
            if frame is None:
                yield item, None
        for finished in pool.close():
            if finished.error is not None:
                raise finished.error
            yield finished.context, finished.result
    finally:
        pool.close()
