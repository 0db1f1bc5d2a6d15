"""Tracker process: per-frame feature batches in, track updates and closed sequences out (wiring only).

Closed sequences are the pipeline's most precious stream: each is published
reliably (BLOCK, cached, miss detection) and a grapher or trainer that
restarts asks the cache for what it missed. Track updates are lossy: they
are progress reports (the recorder paces on them) and live views.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

from common.params import add_params, params_from_args
from common.runtime import SEQUENCES_CACHE, VIDEO_END_CACHE, Received, Service, add_service_arguments, run_service
from common.streams import reason_of
from common.types import ClosedSequence
from common.wire import TrackUpdate, append_trace, decode_features, decode_video_end, encode_sequence, encode_tracks
from services.tracker.live import LiveTracker, LiveTrackParams


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="rws run tracker", description="Link the masks of consecutive frames "
                                "into sequences and publish each sequence when it closes.")
    add_service_arguments(p)
    add_params(p, LiveTrackParams)
    return p


class TrackerWiring:
    def __init__(self, service: Service, args: argparse.Namespace):
        self.service = service
        self.tracker = LiveTracker(params_from_args(LiveTrackParams, args), run_tag=f"{int(time.time())}{os.getpid()}")
        # No history for features: replaying the last cached frames into a fresh
        # tracker would rebuild only the tail of a sequence. Recovery of samples
        # missed while running stays on.
        service.subscribe("features", service.keys.features(), self.on_features, reliable=True)
        service.subscribe("video_end", service.keys.video_end(), self.on_video_end, reliable=True,
                          history=VIDEO_END_CACHE)
        service.every(1.0, self.expire)

    def on_features(self, received: Received) -> None:
        batch = decode_features(received.payload)
        # declared at the camera's first frame, not at its first closed sequence: consumers that see a new
        # publisher ask for its cache, and a cache that already held the first sequences (several at once
        # when joined tracks are released together) sent them over the link a second time, to each consumer
        self._sequences_publisher(batch.camera_id)
        try:
            track_ids, closed = self.tracker.update(batch, time.monotonic())
        except ValueError as exc:  # a repeated, late or out-of-order frame: not malformed, just not usable
            self.service.counters.drop("features", f"frame not tracked: {reason_of(exc)}")
            return
        self._publish(closed)
        update = TrackUpdate(batch.camera_id, batch.video_id, batch.index, track_ids,
                             [c.sequence.sequence_id for c in closed], self.tracker.open_videos)
        self.service.publisher("tracks", self.service.keys.tracks(batch.camera_id), reliable=False).put(
            encode_tracks(update), append_trace(received.attachment, "tracker", received.received_ns,
                                                received.started_ns, time.time_ns()))

    def on_video_end(self, received: Received) -> None:
        end = decode_video_end(received.payload)
        self._publish(self.tracker.end_video(end.camera_id, end.video_id, end.last_index, end.n_frames,
                                             time.monotonic()))

    def expire(self) -> None:
        self._publish(self.tracker.expire(time.monotonic()))

    def _sequences_publisher(self, camera_id: str):
        return self.service.publisher("sequences", self.service.keys.sequences(camera_id), reliable=True,
                                      cache=SEQUENCES_CACHE)

    def _publish(self, closed: list[ClosedSequence]) -> None:
        for c in closed:
            self._sequences_publisher(c.camera_id).put(encode_sequence(c))
        self.service.info["sequences_closed"] = self.service.info.get("sequences_closed", 0) + len(closed)
        self.service.info["short_sequences_dropped"] = self.tracker.dropped_short
        self.service.info["frames_lost_before_tracking"] = self.tracker.frames_lost


def main(argv: list[str] | None = None) -> int:
    return run_service("tracker", build_parser, TrackerWiring, argv)


if __name__ == "__main__":
    sys.exit(main())
