"""Which frames the recorder lets Zenoh drop under congestion: its flags decide the frame publisher's kind."""
from __future__ import annotations

import pytest

from common.keys import Keys
from services.recorder.service import Streamer, build_parser


class RecordingService:
    """Just enough of common.runtime.Service for a Streamer: it notes each publisher the streamer asks for."""

    def __init__(self):
        self.keys, self.declared, self.asked = Keys(), [], []
        self.session = self

    def declare_subscriber(self, key, handler):
        return key

    def declare(self, handle):
        self.declared.append(handle)

    def publisher(self, stream, key, *, reliable, cache=0, block=False):
        self.asked.append((stream, key, reliable, block))


@pytest.mark.parametrize("flags, block", [
    (["--rate", "50"], False),                  # a camera's stream: a slow consumer must not stall it
    (["--rate", "recorded"], False),
    (["--rate", "max"], True),                  # paced on the tracker: a drop would only cost a stall
    (["--rate", "50", "--lossless"], True),     # a replay where every frame counts
    (["--rate", "recorded", "--lossless"], True),
])
def test_frames_are_dropped_under_congestion_only_on_a_lossy_paced_stream(flags, block):
    args = build_parser().parse_args(["--dataset", "core50", *flags])
    service = RecordingService()
    Streamer(service, args)._frames("cam1")
    assert service.asked == [("frames", "rws/cam1/frame", False, block)]
