"""The segmenter's worker processes (common.workers.OrderedPool): each segments whole frames with fixed parameters.

Kept out of service.py, which runs as ``__main__``: a spawned worker imports
this module by name.
"""
from __future__ import annotations

import numpy as np

from common.threads import LIGHT, apply_thread_policy
from common.types import Frame, Segment
from services.segmenter.segment import SegmenterParams
from services.segmenter.shape import segment_and_describe

_params: SegmenterParams | None = None


def start_worker(params: SegmenterParams, threads: int | None) -> None:
    """A worker's initializer: the parameters every frame is segmented with, and one thread (or ``threads``)."""
    global _params
    apply_thread_policy(LIGHT, threads)
    _params = params


def segment_in_worker(frame: Frame) -> tuple[list[Segment], np.ndarray]:
    """:func:`segment_and_describe` of ``frame`` with the worker's parameters: its segments and their
    depth-shape columns."""
    if _params is None:
        raise RuntimeError("segment_in_worker runs in a worker started with start_worker")
    return segment_and_describe(frame, _params)
