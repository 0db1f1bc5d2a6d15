"""Link the masks of consecutive frames into sequences by optimal box-IoU assignment.

The paper states the matching as "minimize sum M(j,k) IoU(j,k)"; matching
masks of the same object means *maximising* the total IoU, which is what is
solved here (scipy's linear_sum_assignment on -IoU). A pair below ``min_iou``
is never linked: the older track ends (after ``max_gap`` frames without a
match) and the newer mask starts a track of its own.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

from common.types import Segment, Sequence

# Tracks shorter than this many frames are not kept as sequences. Segmentation flicker (a fragment
# or a background strip seen for a few frames) makes most short tracks; on the default turntable
# with automatic segmentation, dropping tracks under 8 frames took the weighted graph from 64.2%
# to 81.5% ACC (tracks under 2, 4, 6, 8, 12 frames dropped: 64.2, 66.2, 76.8, 81.5, 82.4%) while
# keeping 85% of the object masks. A viewpoint comparison (5 centroids) also needs several frames.
MIN_TRACK_LENGTH = 8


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

    :meth:`add` returns the sequences that closed with that frame,
    :meth:`finish` the rest; each comes as (sequence, payloads in mask order).
    """

    def __init__(self, video_id: str, min_iou: float = 0.3, max_gap: int = 1, min_length: int = MIN_TRACK_LENGTH,
                 by_instance: bool = False):
        self.video_id, self.min_length, self.by_instance = video_id, min_length, by_instance
        self.tracker = IoUTracker(video_id, min_iou, max_gap)
        self.dropped_short = 0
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
        return list(self._by_instance.values()) if self.by_instance else self.tracker.open_sequences()

    def finish(self) -> list[tuple[Sequence, list]]:
        """Close every open sequence (the end of the video)."""
        if self.by_instance:
            closed, self._by_instance = list(self._by_instance.values()), {}
        else:
            closed = self.tracker.finish()
        return self._emit(closed)

    def _emit(self, sequences: list[Sequence]) -> list[tuple[Sequence, list]]:
        out = []
        for sequence in sequences:
            payloads = [self._payloads.pop(id(segment)) for segment in sequence.segments]
            if len(sequence) < self.min_length:
                self.dropped_short += 1
                continue
            out.append((sequence, payloads))
        return out
