"""The loop the watching clients share (rws.live_watch.PipelineWatcher), fed payloads without Zenoh."""
from types import SimpleNamespace

import numpy as np

from common.codec import pack_array
from common.types import Frame, Segment
from common.wire import TrackUpdate, encode_segments, encode_tracks
from rws.live_watch import PipelineWatcher


class Recorder(PipelineWatcher):
    def __init__(self, inbox_size=2):
        super().__init__(session=None, keys=None, inbox_size=inbox_size)
        self.seen_segments, self.frames = [], []

    def segments(self, message, packed):
        self.seen_segments.append(message.index)

    def frame(self, frame):
        self.frames.append((frame.key, frame.track_ids))


def segments_payload(index: int) -> bytes:
    color = np.zeros((20, 20, 3), np.uint8)
    segments = [Segment("v", index, (2, 2, 6, 6), np.ones((4, 4), bool))]
    return encode_segments(Frame("v", index, 100 + index, color, None, None, "cam0"), pack_array(color, "jpeg"),
                           segments)


def test_frames_are_joined_in_either_order_and_bad_payloads_counted_not_fatal():
    watcher = Recorder()
    watcher.handle("segments", segments_payload(1))
    assert watcher.seen_segments == [1] and watcher.frames == []          # waits for its tracks
    watcher.handle("tracks", encode_tracks(TrackUpdate("cam0", "v", 1, ["v/r-1"], [], 1)))
    watcher.handle("tracks", encode_tracks(TrackUpdate("cam0", "v", 2, ["v/r-2"], [], 1)))
    watcher.handle("segments", b"\x00not msgpack")
    watcher.handle("tracks", b"")
    watcher.handle("segments", segments_payload(2))
    assert watcher.frames == [(("cam0", "v", 1), ["v/r-1"]), (("cam0", "v", 2), ["v/r-2"])]
    assert watcher.rejected == 2 and watcher.seen_segments == [1, 2]


def test_a_full_inbox_counts_what_it_drops_instead_of_blocking():
    watcher = Recorder(inbox_size=2)
    sample = SimpleNamespace(payload=SimpleNamespace(to_bytes=lambda: b"x"))    # a zenoh.Sample's one used part
    for _ in range(5):
        watcher._offer("tracks", sample)
    assert watcher.inbox.qsize() == 2 and watcher.lost == 3
