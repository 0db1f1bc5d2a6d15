"""Segmenter process: RGB-D frames in, the masks of each frame and their depth-shape columns out (wiring only;
see segment.py and shape.py).

Frames come on ``<ns>/*/frame``, a lossy stream: if this stage falls behind,
at most ``--max-pending`` frames wait and later ones are dropped here and
counted, so the camera never stalls and memory stays bounded; frames lost
upstream show as holes in a video's indices and are counted too. Segments
are reliable (BLOCK, cached, miss detection): once a frame is segmented its
masks reach the featurizer, even across a featurizer restart within the
cache bound below. With ``--workers`` above 1 the frames are segmented in
that many worker processes (common.workers.OrderedPool) and their masks
published in the order the frames came.
"""
from __future__ import annotations

import argparse
import logging
import sys
import time
from dataclasses import dataclass

import numpy as np

from common.params import add_params, non_negative_int, param, params_from_args, positive_int
from common.runtime import SEGMENTS_CACHE, Received, Service, add_service_arguments, run_service
from common.streams import FrameGaps
from common.threads import usable_cpus
from common.types import Frame, Segment
from common.wire import append_trace, encode_segments, split_frame
from common.workers import OrderedPool
from services.segmenter.parallel import segment_in_worker, start_worker
from services.segmenter.segment import SegmenterParams
from services.segmenter.shape import segment_and_describe

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SegmenterOptions:
    """The segmenter service's own parameters (the segmentation's are SegmenterParams)."""

    max_pending: int = param(4, type=positive_int,
                             help="frames allowed to wait for the segmenter; more are dropped and counted")
    workers: int = param(0, type=non_negative_int,
                         help="processes segmenting frames side by side, their masks published in frame order "
                              "(0: one per usable CPU, at most 2; 1: in this process). One frame's segmentation "
                              "is serial Python and numpy, so with one process the pipeline cannot run faster "
                              "than one core segments")


def worker_count(requested: int) -> int:
    """SegmenterOptions.workers resolved: ``requested`` itself, or for 0 one per usable CPU, at most 2."""
    return requested or min(2, usable_cpus())


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="rws run segmenter", description="Segment RGB-D frames into object masks.")
    add_service_arguments(p)
    add_params(p, SegmenterOptions)
    add_params(p.add_argument_group("segmentation"), SegmenterParams)
    return p


class SegmenterWiring:
    def __init__(self, service: Service, args: argparse.Namespace):
        self.service, self.params = service, params_from_args(SegmenterParams, args)
        options = params_from_args(SegmenterOptions, args)
        self.gaps = FrameGaps()
        workers = worker_count(options.workers)
        self.pool = None
        if workers > 1:
            self.pool = OrderedPool(segment_in_worker, workers, start_worker,
                                    (self.params, getattr(args, "threads", None)),
                                    on_done=lambda: service.call_soon(self.publish_finished))
            self.pool.start()
            service.on_stop(self.close)
        service.info["workers"] = workers
        service.subscribe("frames", service.keys.frame(), self.on_frame, reliable=False,
                          max_pending=options.max_pending)

    def on_frame(self, received: Received) -> None:
        frame, packed_color = split_frame(received.payload)
        self.service.counters.drop("frames", "never arrived (holes in frame indices)",
                                   self.gaps.observe(frame.video_id, frame.index))
        if self.pool is None:
            self.publish(frame, packed_color, received, *segment_and_describe(frame, self.params))
            return
        self.publish_all(self.pool.submit(frame, (frame, packed_color, received)))

    def publish_finished(self) -> None:
        """Publish the frames the workers finished, in the order they came (woken by each finish)."""
        self.publish_all(self.pool.finished())

    def close(self) -> None:
        """At a stop: the frames still in the workers are finished and published, then the workers stop."""
        self.publish_all(self.pool.close())

    def publish_all(self, done) -> None:
        for item in done:
            frame, packed_color, received = item.context
            if item.error is None:
                self.publish(frame, packed_color, received, *item.result)
            elif isinstance(item.error, ValueError):     # SegmentationError: a frame it cannot use
                self.service.counters.reject("frames", item.error)
            else:       # a bug, or a worker process that died: logged in full, the frame counted as rejected
                log.error("segmenting frame %s#%s failed: %r", frame.video_id, frame.index, item.error)
                self.service.counters.reject("frames", f"{type(item.error).__name__}: {item.error}")

    def publish(self, frame: Frame, packed_color, received: Received, segments: list[Segment],
                shape: np.ndarray) -> None:
        publisher = self.service.publisher("segments", self.service.keys.segments(frame.camera_id), reliable=True,
                                           cache=SEGMENTS_CACHE)
        # with each mask's depth-shape columns, computed here where the depth is, for the partition at the end
        publisher.put(encode_segments(frame, packed_color, segments, shape),
                      append_trace(received.attachment, "segmenter", received.received_ns, received.started_ns,
                                   time.time_ns()))
        self.service.info["frames_segmented"] = self.service.info.get("frames_segmented", 0) + 1


def main(argv: list[str] | None = None) -> int:
    return run_service("segmenter", build_parser, SegmenterWiring, argv)


if __name__ == "__main__":
    sys.exit(main())
