import numpy as np
import pytest

from common.types import Segment
from services.tracker.tracking import (IoUTracker, VideoTracks, box_iou, contact_pixels, match_boxes, touching_groups,
                                      track_video)


def seg(frame, box):
    x0, y0, x1, y1 = box
    return Segment("v", frame, box, np.ones((y1 - y0, x1 - x0), bool))


def test_box_iou_by_hand():
    # 10x10 boxes overlapping in a 5x10 strip: inter 50, union 150
    iou = box_iou([[0, 0, 10, 10]], [[5, 0, 15, 10], [20, 20, 30, 30], [0, 0, 10, 10]])
    assert iou[0] == pytest.approx([1 / 3, 0.0, 1.0])


def test_assignment_maximises_total_iou():
    # greedy on the best single pair (0->0, IoU 0.6) would force 1->1 (IoU 0);
    # the optimum pairs 0->1 and 1->0 for a total of 0.5 + 0.5 = 1.0 > 0.6
    prev = np.array([[0, 0, 10, 10], [8, 0, 18, 10]])
    cur = np.array([[3, 0, 13, 10], [0, 0, 10, 10]])
    iou = box_iou(prev, cur)
    assert iou[0, 1] == 1.0
    pairs = match_boxes(prev, cur, 0.1)
    assert sorted(pairs) == [(0, 1), (1, 0)]


def test_min_iou_gate_starts_and_ends_tracks():
    frames = [(0, [seg(0, (0, 0, 10, 10)), seg(0, (50, 50, 60, 60))]),
              (1, [seg(1, (1, 0, 11, 10)), seg(1, (100, 100, 110, 110))]),  # second object jumped away
              (2, [seg(2, (2, 0, 12, 10))])]
    sequences = track_video("v", frames, min_iou=0.3, max_gap=0)
    lengths = sorted(len(s) for s in sequences)
    assert lengths == [1, 1, 3]
    long = max(sequences, key=len)
    assert [s.frame_index for s in long.segments] == [0, 1, 2]


def test_gap_bridges_a_missed_frame():
    frames = [(0, [seg(0, (0, 0, 10, 10))]), (1, []), (2, [seg(2, (0, 0, 10, 10))])]
    assert [len(s) for s in track_video("v", frames, max_gap=1)] == [2]
    assert sorted(len(s) for s in track_video("v", frames, max_gap=0)) == [1, 1]


def test_out_of_order_frame_is_rejected():
    tracker = IoUTracker("v")
    tracker.update(3, [])
    with pytest.raises(ValueError, match="after frame 3"):
        tracker.update(2, [])


def test_video_tracks_carry_each_masks_payload_and_drop_short_sequences():
    tracks = VideoTracks("v", min_length=3)
    closed = []
    # a box moving slowly for 4 frames, and one seen in frame 0 only
    closed += tracks.add(0, [seg(0, (0, 0, 10, 10)), seg(0, (50, 50, 60, 60))], ["a0", "b0"])
    for f in (1, 2, 3):
        closed += tracks.add(f, [seg(f, (f, 0, 10 + f, 10))], [f"a{f}"])
    closed += tracks.finish()
    assert [(s.sequence_id, payloads) for s, payloads in closed] == [("v/0", ["a0", "a1", "a2", "a3"])]
    assert tracks.dropped_short == 1          # the one-frame track, closed after its gap of one frame
    with pytest.raises(ValueError, match="arrived after"):
        tracks.add(3, [seg(3, (0, 0, 10, 10))], ["late"])


def test_video_tracks_by_instance_link_masks_of_one_instance_whatever_their_boxes():
    tracks = VideoTracks("v", min_length=2, by_instance=True)
    assert tracks.add(0, [seg(0, (0, 0, 10, 10)), seg(0, (50, 50, 60, 60))], ["x0", "y0"], [7, 9]) == []
    assert tracks.add(1, [seg(1, (80, 80, 90, 90))], ["x1"], [7]) == []
    closed = tracks.finish()
    assert [(s.sequence_id, p) for s, p in closed] == [("v/7", ["x0", "x1"])]
    assert tracks.dropped_short == 1


def test_a_live_tracker_refuses_a_camera_beyond_its_limit_and_keeps_serving_the_others():
    from services.tracker.live import LiveTracker, LiveTrackParams
    from test_incremental_graph import batch
    tracker = LiveTracker(LiveTrackParams(min_sequence_length=2, max_cameras=2))
    tracker.update(batch("a", 0, [(0, 0, 10, 10)], camera="cam0"), now=0)
    tracker.update(batch("b", 0, [(0, 0, 10, 10)], camera="cam1"), now=0)
    with pytest.raises(ValueError, match="camera 'cam2' would be camera 3 of a tracker that serves at most 2"):
        tracker.update(batch("c", 0, [(0, 0, 10, 10)], camera="cam2"), now=0)
    ids, _ = tracker.update(batch("a", 1, [(0, 0, 10, 10)], camera="cam0"), now=1)
    assert ids == ["cam0/a/0"]
    tracker.end_video("cam1", "b", 0, 1, now=1)     # a camera whose video ended still counts: its cache is there
    with pytest.raises(ValueError, match="at most 2"):
        tracker.update(batch("c", 0, [(0, 0, 10, 10)], camera="cam2"), now=2)


def test_a_live_tracker_forgets_the_oldest_ended_videos_so_its_memory_is_bounded(monkeypatch):
    from services.tracker import live
    from test_incremental_graph import batch
    monkeypatch.setattr(live, "ENDED_VIDEOS_KEPT", 3)
    tracker = live.LiveTracker(live.LiveTrackParams(min_sequence_length=1, end_grace_s=0.0))
    for i in range(5):
        tracker.update(batch(f"v{i}", 0, [(0, 0, 10, 10)]), now=i)
        tracker.end_video("cam0", f"v{i}", 0, 1, now=i)
    assert list(tracker._ended) == [("cam0", "v2"), ("cam0", "v3"), ("cam0", "v4")]
    with pytest.raises(ValueError, match="came after the video ended"):
        tracker.update(batch("v4", 1, [(0, 0, 10, 10)]), now=6)


def test_contact_pixels_by_hand():
    # two 10-row rectangles side by side: the 2 columns of each within 2 px of the other are 2 x 10 = 20 pixels
    left, right = seg(0, (0, 0, 5, 10)), seg(0, (5, 0, 10, 10))
    assert contact_pixels(left, right) == 20
    # column 5 empty between them: only the last column of each is within 2 px of the other: 10 pixels
    assert contact_pixels(left, seg(0, (6, 0, 11, 10))) == 10
    # columns 5 and 6 empty: 3 px apart, no contact
    assert contact_pixels(left, seg(0, (7, 0, 12, 10))) == 0
    # the smaller side counts: a 3-row strip against the 10-row rectangle touches with 2 x 3 pixels of its own
    assert contact_pixels(left, seg(0, (5, 0, 8, 3))) == 6


def test_touching_groups_join_tracks_in_contact_in_most_shared_frames():
    from common.types import Sequence

    def track(name, boxes, video="v"):
        return Sequence(name, video, [Segment(video, f, b, np.ones((b[3] - b[1], b[2] - b[0]), bool))
                                      for f, b in enumerate(boxes)])
    # 20 x 20 parts: contact 2 x 20 = 40 px >= max(10, 0.5 * sqrt(400) = 10)
    barrel = track("a", [(0, 0, 20, 20)] * 10)
    grip = track("b", [(20, 0, 40, 20)] * 8 + [(30, 0, 50, 20)] * 2)      # in contact in 8 of 10 frames
    apart = track("c", [(20, 0, 40, 20)] * 7 + [(30, 0, 50, 20)] * 3)     # in contact in 7 of 10 frames
    elsewhere = track("d", [(0, 0, 20, 20)] * 10, video="w")              # the same place in another video
    assert touching_groups([barrel, grip]) == [[0, 1]]
    assert touching_groups([barrel, apart]) == [[0], [1]]
    assert touching_groups([barrel, elsewhere]) == [[0], [1]]
    assert touching_groups([barrel, track("e", [(20, 0, 40, 20)] * 3)]) == [[0], [1]]   # 3 shared frames < 4
    # linked components: a touches b, b touches a far-right part f, so all three join
    far = track("f", [(40, 0, 60, 20)] * 10)
    assert touching_groups([barrel, grip, far]) == [[0, 1, 2]]


def test_video_tracks_join_the_parts_of_one_object_and_hold_a_part_until_the_other_closes():
    tracks = VideoTracks("v", min_length=3, join_touching=True)
    out = []
    for f in range(12):
        segments = [seg(f, (0, 0, 20, 20)), seg(f, (60, 0, 80, 20))]       # an object, and another far away
        if f < 6:
            segments.append(seg(f, (20, 0, 40, 20)))                     # a part of the first, seen 6 frames
        out += tracks.add(f, segments, [(f, j) for j in range(len(segments))])
    assert out == []           # the part closed at frame 7, held: the object it touches is still open
    assert len(tracks.open_sequences()) == 3
    out += tracks.finish()
    lengths = sorted(len(sequence) for sequence, _ in out)
    assert lengths == [12, 18]                                            # 12 + 6 masks joined; the far one alone
    joined, payloads = max(out, key=lambda o: len(o[0]))
    assert payloads == [(s.frame_index, 0 if s.box[0] == 0 else 2) for s in joined.segments]
    assert [s.frame_index for s in joined.segments] == sorted(s.frame_index for s in joined.segments)
    # without joining: three sequences, and the part is emitted when it closes
    plain = VideoTracks("v", min_length=3)
    emitted = []
    for f in range(12):
        segments = [seg(f, (0, 0, 20, 20)), seg(f, (60, 0, 80, 20))] + ([seg(f, (20, 0, 40, 20))] if f < 6 else [])
        emitted.append(len(plain.add(f, segments, list(range(len(segments))))))
    assert emitted[7] == 1 and sorted(len(s) for s, _ in plain.finish()) == [12, 12]


def test_video_tracks_leave_three_touching_masks_of_one_frame_unjoined_but_join_parts_seen_in_turn():
    # three 20 x 20 masks in a row in every frame, each touching the next: objects standing together
    tracks = VideoTracks("v", min_length=3, join_touching=True)
    for f in range(10):
        segments = [seg(f, (0, 0, 20, 20)), seg(f, (20, 0, 40, 20)), seg(f, (40, 0, 60, 20))]
        assert tracks.add(f, segments, list(range(3))) == []
    out = tracks.finish()
    assert sorted(len(sequence) for sequence, _ in out) == [10, 10, 10]
    assert sorted(payloads[0] for _, payloads in out) == [0, 1, 2]      # each mask stays with its own track
    # one object's body with a part on its right for frames 0-4 and another on its left for frames 5-9: three
    # tracks, at most two masks a frame, so one sequence of 20 masks
    turning = VideoTracks("v", min_length=3, join_touching=True)
    for f in range(10):
        part = seg(f, (40, 0, 60, 20)) if f < 5 else seg(f, (0, 0, 20, 20))
        turning.add(f, [seg(f, (20, 0, 40, 20)), part], [0, 1])
    assert [len(sequence) for sequence, _ in turning.finish()] == [20]


def test_a_held_track_that_touches_no_open_track_is_released_when_it_closes():
    tracks = VideoTracks("v", min_length=3, join_touching=True)
    released = []
    for f in range(12):
        segments = [seg(f, (0, 0, 20, 20))] + ([seg(f, (60, 0, 80, 20))] if f < 6 else [])
        released.append([len(s) for s, _ in tracks.add(f, segments, list(range(len(segments))))])
    assert released[7] == [6] and sum(map(len, released)) == 1           # closed after 2 missed frames, not held
    assert [len(s) for s, _ in tracks.finish()] == [12]
