"""Link the masks of consecutive frames into sequences by optimal box-IoU assignment.

The paper states the matching as "minimize sum M(j,k) IoU(j,k)"; matching
masks of the same object means *maximising* the total IoU, which is what is
solved here (scipy's linear_sum_assignment on -IoU). A pair below ``min_iou``
is never linked: the older track ends (after ``max_gap`` frames without a
match) and the newer mask starts a track of its own.

With automatic segmentation, an object of two colours or of two convex parts
(a drill's barrel and grip, a mug's handle) often comes out of the segmenter
as two masks in every frame, so two tracks. Tracks of one video that touch in
the image in most of the frames they share are then joined into one sequence
(:func:`touching_groups`): parts of one object stay in contact as it turns
or the camera moves. Two objects standing against each other stay in contact
too, so this trades some sequences of two objects for whole ones. A group with
more than two of its masks in one frame is left unjoined: in clutter such groups
are mostly several objects standing together, chained through their contacts,
where the parts of one object come as at most two masks at a time. The README
gives the measured effect.
"""
from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage
from scipy.optimize import linear_sum_assignment

from common.types import Segment, Sequence

# Tracks shorter than this many frames are not kept as sequences. Segmentation flicker (a fragment
# or a background strip seen for a few frames) makes most short tracks; on the default turntable
# with automatic segmentation, dropping tracks under 8 frames took the weighted graph from 64.2%
# to 81.5% ACC (tracks under 2, 4, 6, 8, 12 frames dropped: 64.2, 66.2, 76.8, 81.5, 82.4%) while
# keeping 85% of the object masks. A viewpoint comparison (5 centroids) also needs several frames.
MIN_TRACK_LENGTH = 8


# Joining touching tracks (touching_groups). Chosen on the synthetic turntable (ideal and Kinect sensor) and
# tabletop recordings with automatic segmentation, re-tracking the same masks, 3 seeds: with these values the
# default method went from 81.1 to 94.2 (ideal turntable), 68.3 to 79.8 (Kinect turntable) and 67.5 to 74.0%
# ACC (tabletop), while 95.5% instead of 99.3% of the tabletop's tracked masks stayed with their sequence's
# majority category (the README has the figures of the code as committed, over more seeds).
# Requiring contact in half the shared frames instead of 80% made tabletop sequences of several objects
# (purity 0.880, ACC 56.9); a depth-continuity test at the contact (which the tracker cannot see) kept
# purity but joined almost nothing (68.4).
CONTACT_BAND_PX = 2            # a pixel within this many pixels (square neighbourhood) of the other mask is contact
MIN_CONTACT_PX = 10            # contact pixels on each side, at least, and ...
CONTACT_PER_SQRT_AREA = 0.5    # ... at least this times the square root of the smaller mask's area
MIN_CONTACT_FRACTION = 0.8     # of the shared frames, in which the two tracks must touch
MIN_SHARED_FRAMES = 4
MAX_COMPARED_FRAMES = 64     # evenly spaced shared frames compared, at most
# A group of touching tracks is joined only if no frame holds more than this many of its masks. On the masks rws eval
# collects (ours, K = 10, 5 seeds): tabletop ACC 71.4 -> 76.5 and purity 0.951 -> 0.980, while the turntables'
# sequences stay bit for bit (their groups of three are one object's parts seen in turn). In the tabletop's
# tracks, 8 of the 13 groups of three or more held several objects, all chained by contacts. Leaving every group of
# more than two tracks unjoined gave the tabletop 75.4 but split turntable objects (ideal turntable 94.0 -> 91.1,
# 10 seeds); joining at most pairs, by strongest contact, gave 71.8 on the tabletop (re-tracking script).
MAX_MASKS_A_FRAME_JOINED = 2


def box_iou(boxes_a: np.ndarray, boxes_b: np.ndarray) -> np.ndarray:
    """IoU of every pair of boxes.

    Parameters: ``boxes_a`` (n, 4) and ``boxes_b`` (m, 4), rows (x0, y0, x1, y1)
    with x1, y1 exclusive. Returns an (n, m) float array in [0, 1]; boxes of
    zero area have IoU 0 with everything.
    """
    a = np.asarray(boxes_a, dtype=float).reshape(-1, 4)
    b = np.asarray(boxes_b, dtype=float).reshape(-1, 4)
    ix = np.clip(np.minimum(a[:, None, 2], b[None, :, 2]) - np.maximum(a[:, None, 0], b[None, :, 0]), 0, None)
    iy = np.clip(np.minimum(a[:, None, 3], b[None, :, 3]) - np.maximum(a[:, None, 1], b[None, :, 1]), 0, None)
    inter = ix * iy
    area_a = np.clip(a[:, 2] - a[:, 0], 0, None) * np.clip(a[:, 3] - a[:, 1], 0, None)
    area_b = np.clip(b[:, 2] - b[:, 0], 0, None) * np.clip(b[:, 3] - b[:, 1], 0, None)
    union = area_a[:, None] + area_b[None, :] - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)


def match_boxes(previous: np.ndarray, current: np.ndarray, min_iou: float) -> list[tuple[int, int]]:
    """Pairs (i, j) of the assignment that maximises total IoU, keeping IoU >= min_iou."""
    if len(previous) == 0 or len(current) == 0:
        return []
    iou = box_iou(previous, current)
    rows, cols = linear_sum_assignment(-iou)
    return [(int(i), int(j)) for i, j in zip(rows, cols) if iou[i, j] >= min_iou]


def contact_pixels(a: Segment, b: Segment, band: int = CONTACT_BAND_PX) -> int:
    """Pixels of the smaller side of the contact between two masks of one frame: the number of pixels of ``a``
    within ``band`` pixels (a square neighbourhood) of ``b``, or of ``b`` near ``a``, whichever is fewer."""
    ax0, ay0, ax1, ay1 = a.box
    bx0, by0, bx1, by1 = b.box
    if max(ax0, bx0) - min(ax1, bx1) >= band or max(ay0, by0) - min(ay1, by1) >= band:
        return 0   # the boxes are farther apart than the band
    x0, y0 = min(ax0, bx0), min(ay0, by0)   # both masks in the window of their joint box
    window = np.zeros((2, max(ay1, by1) - y0, max(ax1, bx1) - x0), dtype=bool)
    window[0, ay0 - y0:ay1 - y0, ax0 - x0:ax1 - x0] = a.mask
    window[1, by0 - y0:by1 - y0, bx0 - x0:bx1 - x0] = b.mask
    square = np.ones((2 * band + 1, 2 * band + 1), dtype=bool)
    near_b = ndimage.binary_dilation(window[1], square)
    near_a = ndimage.binary_dilation(window[0], square)
    return int(min(np.count_nonzero(window[0] & near_b), np.count_nonzero(window[1] & near_a)))


def touching(a: Segment, b: Segment) -> bool:
    """Whether two masks of one frame are in contact along enough of their outlines (the thresholds above)."""
    need = max(MIN_CONTACT_PX, CONTACT_PER_SQRT_AREA * np.sqrt(min(a.area, b.area)))
    return contact_pixels(a, b) >= need


def tracks_touch(a: Sequence, b: Sequence, min_fraction: float = MIN_CONTACT_FRACTION,
                 min_shared_frames: int = MIN_SHARED_FRAMES) -> bool:
    """Whether two tracks of one video share at least ``min_shared_frames`` frames and their masks touch
    (:func:`touching`) in at least ``min_fraction`` of those."""
    if a.video_id != b.video_id:
        return False
    in_a = {s.frame_index: s for s in a.segments}
    in_b = {s.frame_index: s for s in b.segments}
    shared = sorted(in_a.keys() & in_b.keys())
    if len(shared) < min_shared_frames:
        return False
    # tracks of a long live video share thousands of frames: compare evenly spaced ones
    shared = [shared[k] for k in np.unique(np.linspace(0, len(shared) - 1, MAX_COMPARED_FRAMES).astype(int))]
    return sum(touching(in_a[f], in_b[f]) for f in shared) >= min_fraction * len(shared)


def touching_groups(sequences: list[Sequence], linked: Callable[[int, int], bool] | None = None) -> list[list[int]]:
    """Groups (indices into ``sequences``, each group ascending, groups by first index) of tracks to join: the
    connected components of ``linked(i, j)`` (default: :func:`tracks_touch` of the two)."""
    linked = linked or (lambda i, j: tracks_touch(sequences[i], sequences[j]))
    parent = list(range(len(sequences)))

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i in range(len(sequences)):
        for j in range(i + 1, len(sequences)):
            if linked(i, j):
                parent[root(j)] = root(i)
    groups: dict[int, list[int]] = {}
    for i in range(len(sequences)):
        groups.setdefault(root(i), []).append(i)
    return sorted(groups.values())


def most_masks_in_a_frame(sequences: list[Sequence]) -> int:
    """The largest number of masks that the given tracks hold in any one frame (0 for no masks)."""
    counts = Counter(segment.frame_index for sequence in sequences for segment in sequence.segments)
    return max(counts.values(), default=0)


def join_sequences(sequences: list[Sequence]) -> Sequence:
    """One sequence of the segments of several tracks, in frame order (a frame's masks in track order); it keeps
    the first track's id."""
    segments = sorted((s for sequence in sequences for s in sequence.segments), key=lambda s: s.frame_index)
    return Sequence(sequences[0].sequence_id, sequences[0].video_id, segments)


@dataclass
class _OpenTrack:
    sequence: Sequence
    last_frame: int


@dataclass
class IoUTracker:
    """Incremental tracker for one video.

    Parameters
    ----------
    video_id : the video whose frames are fed, in order.
    min_iou : float, default 0.3
        Smallest box IoU that links a mask to a track; below it a new track starts.
    max_gap : int, default 1
        Frames a track may go unmatched (missed detection) before it is closed.

    Call :meth:`update` with each frame's segments; it returns the sequences
    that closed. :meth:`finish` closes the rest at the end of the video.
    """

    video_id: str
    min_iou: float = 0.3
    max_gap: int = 1
    _open: list[_OpenTrack] = field(default_factory=list, init=False)
    _next_id: int = field(default=0, init=False)
    _last_frame: int | None = field(default=None, init=False)

    def __post_init__(self) -> None:
        if not 0.0 < self.min_iou <= 1.0:
            raise ValueError(f"min_iou must be in (0, 1], got {self.min_iou}")
        if self.max_gap < 0:
            raise ValueError(f"max_gap must be >= 0, got {self.max_gap}")

    def update(self, frame_index: int, segments: list[Segment]) -> list[Sequence]:
        if self._last_frame is not None and frame_index <= self._last_frame:
            raise ValueError(f"{self.video_id}: frame {frame_index} arrived after frame {self._last_frame}")
        self._last_frame = frame_index
        previous = np.array([t.sequence.segments[-1].box for t in self._open]).reshape(-1, 4)
        current = np.array([s.box for s in segments]).reshape(-1, 4)
        matched_tracks, matched_segments = set(), set()
        for i, j in match_boxes(previous, current, self.min_iou):
            self._open[i].sequence.segments.append(segments[j])
            self._open[i].last_frame = frame_index
            matched_tracks.add(i)
            matched_segments.add(j)
        closed, still_open = [], []
        for i, track in enumerate(self._open):
            if i not in matched_tracks and frame_index - track.last_frame > self.max_gap:
                closed.append(track.sequence)
            else:
                still_open.append(track)
        self._open = still_open
        for j, segment in enumerate(segments):
            if j not in matched_segments:
                sequence = Sequence(f"{self.video_id}/{self._next_id}", self.video_id, [segment])
                self._next_id += 1
                self._open.append(_OpenTrack(sequence, frame_index))
        return closed

    def open_sequences(self) -> list[Sequence]:
        """The sequences still being tracked; a track matched in the latest frame ends with its segment."""
        return [t.sequence for t in self._open]

    def finish(self) -> list[Sequence]:
        closed = [t.sequence for t in self._open]
        self._open = []
        return closed


def track_video(video_id: str, segments_per_frame: list[tuple[int, list[Segment]]],
                min_iou: float = 0.3, max_gap: int = 1) -> list[Sequence]:
    """All sequences of one video, given (frame index, segments) in frame order."""
    tracker = IoUTracker(video_id, min_iou=min_iou, max_gap=max_gap)
    sequences: list[Sequence] = []
    for frame_index, segments in segments_per_frame:
        sequences.extend(tracker.update(frame_index, segments))
    sequences.extend(tracker.finish())
    return sorted(sequences, key=lambda s: int(s.sequence_id.rsplit("/", 1)[1]))


class VideoTracks:
    """One video's tracks with a payload carried along for every mask: masks in, closed sequences out.

    The glue between a tracker and what a caller keeps per mask (the live
    tracker its feature row, the offline experiment its crop and ground truth),
    shared so that live and offline turn masks into sequences the same way.

    Parameters
    ----------
    video_id : the video whose frames are fed, in order.
    min_iou, max_gap : the :class:`IoUTracker`'s.
    min_length : closed sequences with fewer masks are dropped (their payloads
        too) and counted in ``dropped_short``.
    by_instance : link masks by a given instance id instead of box IoU (a data
        set whose videos are one tracked object each); its sequences, named
        ``<video>/<instance>``, close only at :meth:`finish`, in order of first sight.
    join_touching : join tracks that touch in most of their shared frames
        (:func:`tracks_touch`), for automatic segmentation: a kept track
        (``min_length`` or longer) that closes is held while it touches a
        track that is still open (directly or through other held tracks),
        then released, joined with the tracks it touches unless more than
        ``MAX_MASKS_A_FRAME_JOINED`` of their masks share a frame (then each
        on its own).

    :meth:`add` returns the sequences that closed with that frame,
    :meth:`finish` the rest; each comes as (sequence, payloads in mask order).
    """

    def __init__(self, video_id: str, min_iou: float = 0.3, max_gap: int = 1, min_length: int = MIN_TRACK_LENGTH,
                 by_instance: bool = False, join_touching: bool = False):
        self.video_id, self.min_length, self.by_instance = video_id, min_length, by_instance
        self.join_touching = join_touching and not by_instance
        self.tracker = IoUTracker(video_id, min_iou, max_gap)
        self.dropped_short = 0
        self._held: list[Sequence] = []                # closed kept tracks waiting for the tracks beside them
        self._touch: dict[tuple[str, str], bool] = {}  # (held track, other track) ids -> tracks_touch
        self._payloads: dict[int, object] = {}         # id(segment) -> payload
        self._by_instance: dict[int, Sequence] = {}

    def add(self, frame_index: int, segments: list[Segment], payloads: list,
            instances: list[int] | None = None) -> list[tuple[Sequence, list]]:
        """Track one frame's masks; ValueError (before anything changes) for a frame at or before the last one."""
        if len(payloads) != len(segments):
            raise ValueError(f"{len(segments)} segments but {len(payloads)} payloads")
        if self.by_instance:
            if instances is None or len(instances) != len(segments):
                raise ValueError("linking by instance needs one instance id per segment")
            for segment, instance in zip(segments, instances):
                if instance not in self._by_instance:
                    self._by_instance[instance] = Sequence(f"{self.video_id}/{instance}", self.video_id)
                self._by_instance[instance].segments.append(segment)
            closed: list[Sequence] = []
        else:
            closed = self.tracker.update(frame_index, segments)
        for segment, payload in zip(segments, payloads):
            self._payloads[id(segment)] = payload
        return self._emit(closed)

    def open_sequences(self) -> list[Sequence]:
        """Sequences not yet emitted: open tracks, and closed ones held to be joined."""
        return list(self._by_instance.values()) if self.by_instance else self.tracker.open_sequences() + self._held

    def finish(self) -> list[tuple[Sequence, list]]:
        """Close every open sequence (the end of the video)."""
        if self.by_instance:
            closed, self._by_instance = list(self._by_instance.values()), {}
        else:
            closed = self.tracker.finish()
        return self._emit(closed, finished=True)

    def _emit(self, sequences: list[Sequence], finished: bool = False) -> list[tuple[Sequence, list]]:
        kept = []
        for sequence in sequences:
            if len(sequence) < self.min_length:
                for segment in sequence.segments:
                    del self._payloads[id(segment)]
                self.dropped_short += 1
            else:
                kept.append(sequence)
        if self.join_touching and (sequences or finished):
            kept = self._release(kept, finished)
        return [(sequence, [self._payloads.pop(id(segment)) for segment in sequence.segments]) for sequence in kept]

    def _release(self, closed: list[Sequence], finished: bool) -> list[Sequence]:
        """Hold the newly closed tracks; return the held ones that touch no open track, joined where they touch.

        A closed track shares with an open one only frames that are past, so whether the two touch is already
        decided; a group that holds an open track waits for it to close."""
        self._held.extend(closed)
        still_open = [] if finished else self.tracker.open_sequences()
        tracks = self._held + still_open

        def linked(i: int, j: int) -> bool:
            if i >= len(self._held):
                return False    # two open tracks: whether they touch does not decide what can be released
            key = (tracks[i].sequence_id, tracks[j].sequence_id)
            if key not in self._touch:   # final once one of the two is closed: the frames they share are past
                self._touch[key] = tracks_touch(tracks[i], tracks[j])
            return self._touch[key]
        groups = touching_groups(tracks, linked)
        out, held = [], []
        for group in groups:
            if group[-1] >= len(self._held):     # an open track in the group
                held.extend(self._held[i] for i in group if i < len(self._held))
            elif most_masks_in_a_frame([self._held[i] for i in group]) > MAX_MASKS_A_FRAME_JOINED:
                out.extend(self._held[i] for i in group)    # likely several objects chained by contact: not joined
            else:
                members = [self._held[i] for i in group]
                out.append(join_sequences(members) if len(members) > 1 else members[0])
        self._held = held
        kept_ids = {t.sequence_id for t in self._held + still_open}
        self._touch = {k: v for k, v in self._touch.items() if k[0] in kept_ids and k[1] in kept_ids}
        return out
