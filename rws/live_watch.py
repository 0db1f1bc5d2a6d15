"""The Zenoh wiring of the clients that watch a running pipeline (`rws view`, `rws ros2 publish`).

:class:`PipelineWatcher` subscribes to the segmenter's ``segments``, the tracker's ``tracks`` and the grapher's
label events. Zenoh's callbacks only queue the payloads (bounded; what does not fit is counted in ``lost``, so a
slow client never holds up the pipeline's publishers); one loop decodes them, pairs each frame's masks with
their tracks (rws.live_join.FrameJoin), keeps the tracks' categories current from the label table (fetched
again at every label event) and hands every complete frame to the client. A malformed message is counted in
``rejected`` and logged; the rest goes on.

A client overrides :meth:`frame` (a complete frame) and, where it needs them, :meth:`segments` (a segments
message as soon as it is decoded), :meth:`started` (after the subscribers exist), :meth:`turn` (once per turn
of the loop) and :meth:`finished` (after the last turn, subscribers still declared).
"""
from __future__ import annotations

import logging
import queue
import signal
import threading
import time

from common.codec import MessageError
from common.wire import SegmentsMessage
from rws.live_join import FrameJoin, JoinedFrame, TrackCategories

log = logging.getLogger(__name__)

POLL_S = 0.05     # the loop waits at most this long for a payload before its turn's other work


class PipelineWatcher:
    """Queue in Zenoh's threads, decode, join and categorise in one loop (see the module docstring)."""

    def __init__(self, session, keys, inbox_size: int):
        self.session, self.keys = session, keys
        self.join = FrameJoin()
        self.categories = TrackCategories()
        self.inbox: queue.Queue = queue.Queue(inbox_size)
        self.lost = self.rejected = 0
        self.stop = threading.Event()
        self.refresh = threading.Event()

    def _offer(self, kind: str, sample) -> None:
        try:
            self.inbox.put_nowait((kind, sample.payload.to_bytes()))
        except queue.Full:        # never block Zenoh's thread: the pipeline's publishers must not wait for a client
            self.lost += 1

    def get_labels(self) -> None:
        from rws.live import get_labels, labels_selector
        try:
            self.categories.update(get_labels(self.session, labels_selector(self.keys, masks=True), 5.0))
        except ValueError as exc:   # no grapher yet, or no labels yet
            log.info("%s", exc)

    def handle(self, kind: str, payload: bytes) -> None:
        from common.wire import decode_segments_packed, decode_tracks
        now = time.monotonic()
        try:
            if kind == "segments":
                message, packed = decode_segments_packed(payload)
                self.segments(message, packed)
                joined = self.join.add_segments(message, packed, now)
            else:
                joined = self.join.add_tracks(decode_tracks(payload), now)
        except MessageError as exc:
            self.rejected += 1
            log.warning("rejected a %s message: %s", kind, exc)
            return
        if joined is not None:
            self.frame(joined)

    def segments(self, message: SegmentsMessage, packed: dict) -> None:
        """A decoded segments message, before it is paired with its tracks."""

    def frame(self, frame: JoinedFrame) -> None:
        raise NotImplementedError

    def started(self) -> None:
        """The subscribers are declared; the first label table is asked for next."""

    def turn(self, refreshed: bool) -> None:
        """Once per turn of the loop, after the queued payloads; ``refreshed``: the labels were fetched again."""

    def finished(self) -> None:
        """After the last turn (stop asked or duration over), before the subscribers are undeclared."""

    def watch(self, duration: float | None = None) -> None:
        """Run until SIGTERM/SIGINT (in the main thread), ``stop`` is set, or ``duration`` seconds have passed."""
        subscribers = [self.session.declare_subscriber(self.keys.segments(), lambda s: self._offer("segments", s)),
                       self.session.declare_subscriber(self.keys.tracks(), lambda s: self._offer("tracks", s)),
                       self.session.declare_subscriber(self.keys.label_events, lambda s: self.refresh.set())]
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGTERM, lambda *_: self.stop.set())
            signal.signal(signal.SIGINT, lambda *_: self.stop.set())
        try:
            self.started()
            self.get_labels()
            deadline = time.monotonic() + duration if duration else None
            while not self.stop.is_set() and (deadline is None or time.monotonic() < deadline):
                try:
                    self.handle(*self.inbox.get(timeout=POLL_S))
                    while True:
                        self.handle(*self.inbox.get_nowait())
                except queue.Empty:
                    pass
                refreshed = self.refresh.is_set()
                if refreshed:
                    self.refresh.clear()
                    self.get_labels()
                self.turn(refreshed)
            self.finished()
        finally:
            for subscriber in subscribers:
                subscriber.undeclare()
