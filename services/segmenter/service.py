"""Segmenter process: RGB-D frames in, the masks of each frame out (wiring only; see segment.py).

Frames come on ``<ns>/*/frame``, a lossy stream: if this stage falls behind,
at most ``--max-pending`` frames wait and later ones are dropped here and
counted, so the camera never stalls and memory stays bounded; frames lost
upstream show as holes in a video's indices and are counted too. Segments
are reliable (BLOCK, cached, miss detection): once a frame is segmented its
masks reach the featurizer, even across a featurizer restart within the
cache bound below.
"""
from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass

from common.params import add_params, param, params_from_args, positive_int
from common.runtime import SEGMENTS_CACHE, Received, Service, add_service_arguments, run_service
from common.streams import FrameGaps
from common.wire import append_trace, encode_segments, split_frame
from services.segmenter.segment import SegmenterParams, segment_frame


@dataclass(frozen=True)
class SegmenterOptions:
    """The segmenter service's own parameters (the segmentation's are SegmenterParams)."""

    max_pending: int = param(4, type=positive_int,
                             help="frames allowed to wait for the segmenter; more are dropped and counted")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="rws run segmenter", description="Segment RGB-D frames into object masks.")
    add_service_arguments(p)
    add_params(p, SegmenterOptions)
    add_params(p.add_argument_group("segmentation"), SegmenterParams)
    return p


class SegmenterWiring:
    def __init__(self, service: Service, args: argparse.Namespace):
        self.service, self.params = service, params_from_args(SegmenterParams, args)
        self.gaps = FrameGaps()
        service.subscribe("frames", service.keys.frame(), self.on_frame, reliable=False,
                          max_pending=params_from_args(SegmenterOptions, args).max_pending)

    def on_frame(self, received: Received) -> None:
        frame, packed_color = split_frame(received.payload)
        self.service.counters.drop("frames", "never arrived (holes in frame indices)",
                                   self.gaps.observe(frame.video_id, frame.index))
        segments = segment_frame(frame, self.params)
        publisher = self.service.publisher("segments", self.service.keys.segments(frame.camera_id), reliable=True,
                                           cache=SEGMENTS_CACHE)
        publisher.put(encode_segments(frame, packed_color, segments),
                      append_trace(received.attachment, "segmenter", received.received_ns, received.started_ns,
                                   time.time_ns()))
        self.service.info["frames_segmented"] = self.service.info.get("frames_segmented", 0) + 1


def main(argv: list[str] | None = None) -> int:
    return run_service("segmenter", build_parser, SegmenterWiring, argv)


if __name__ == "__main__":
    sys.exit(main())
