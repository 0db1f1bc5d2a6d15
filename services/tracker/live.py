"""Tracking for the live pipeline: feature batches in, closed sequences with their features out.

Keeps one :class:`VideoTracks` per video (the offline experiment's glue around
the IoU tracker, so masks become sequences the same way) and adds what a
stream needs and a recording does not:

- a camera shows one video at a time, so a frame of a new video on a camera
  closes that camera's previous video (as offline, where a new video id in
  the recording closes the others);
- a video also ends when the recorder says so (``end_video``) and its last
  frame was tracked, or when no frame of it came for ``idle_s`` seconds
  (a camera that went away, or a last frame lost on the way); the
  recorder's count of frames sent tells how many never reached the tracker
  (``frames_lost``: frames are a lossy stream, but their loss is counted);
- sequences shorter than ``min_sequence_length`` are dropped and counted,
  exactly as offline;
- frames that come twice (a history replay after a restart) or out of
  order, and frames of a video that already ended, are refused with a
  ValueError that says so;
- video ids are only unique per camera (two recorders may stream
  recordings that both name their first video ``tb-0000``), so videos are
  keyed by (camera, video) and sequences are named ``<camera>/<video>/<n>``;
- a tracker that joins a video after its first frame (it was restarted
  mid-video) cannot know which sequence numbers the previous run gave out,
  so its sequences of that video are named ``<camera>/<video>/<run_tag>-<n>``:
  a new sequence never takes the id of an old one.
"""
from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from common.params import param, positive_int
from common.types import ClosedSequence, Sequence
from common.wire import FeatureBatch
from services.tracker.tracking import MIN_TRACK_LENGTH, VideoTracks

ENDED_VIDEOS_KEPT = 4096   # late frames of a video older than this many ended videos start a new video


@dataclass
class LiveTrackParams:
    """min_iou, max_gap: the offline tracker's; min_sequence_length: shorter sequences are dropped;
    idle_s: a video with no frame for this long is closed; end_grace_s: after the recorder's
    end-of-video, how long to wait for frames still on their way."""

    min_iou: float = param(0.3, help="box IoU to link masks of consecutive frames")
    max_gap: int = param(1, help="frames a track may miss")
    min_sequence_length: int = param(MIN_TRACK_LENGTH, type=positive_int,
                                     help="tracks shorter than this many frames are dropped, as offline: with "
                                          "automatic segmentation they are mostly flicker; a data set's own "
                                          "per-object videos need only 2")
    join_touching: bool = param(True, help="join the tracks of one video whose masks touch in most of the frames "
                                           "they share (the parts of an object the segmenter cut in two; automatic "
                                           "segmentation only); a kept track that closes waits for the open tracks "
                                           "it touches")
    idle_s: float = param(30.0, flag="--idle", help="close a video after this many seconds without a frame")
    end_grace_s: float = param(5.0, flag="--end-grace", help="after the recorder's end of a video, seconds to "
                                                             "wait for its frames still on their way")
    max_cameras: int = param(8, type=positive_int,
                             help="cameras one tracker serves; frames of one more are refused and counted. Each "
                                  "camera's closed sequences wait in a publisher cache for consumers that restart, "
                                  "so this bounds the tracker's memory (run one tracker per robot)")


@dataclass
class _Video:
    camera_id: str
    extractor: str
    dim: int
    tracks: VideoTracks       # its feature row is each mask's payload
    last_seen: float
    joined_late: bool
    last_index: int = -1
    frames_seen: int = 0
    end_index: int | None = None
    end_frames: int | None = None      # frames the recorder says it sent
    end_seen: float | None = None


class LiveTracker:
    """Feed :meth:`update` with each frame's feature batch; closed sequences come back."""

    def __init__(self, params: LiveTrackParams = LiveTrackParams(), run_tag: str = "r"):
        self.params, self.run_tag = params, run_tag
        self._videos: dict[tuple[str, str], _Video] = {}          # by (camera, video)
        self._camera_video: dict[str, str] = {}
        self._cameras: set[str] = set()     # every camera served so far (each has its publisher cache)
        # videos that ended, to refuse their late frames; the oldest are forgotten past ENDED_VIDEOS_KEPT
        self._ended: OrderedDict[tuple[str, str], None] = OrderedDict()
        self._early_ends: dict[tuple[str, str], tuple[int, int, float]] = {}   # (last index, frames, when) of an
        # end-of-video that overtook the video's frames
        self._dropped_short_ended = 0   # short sequences dropped in videos that ended
        self.frames_lost = 0    # frames the recorder sent that never reached the tracker

    def _mark_ended(self, key: tuple[str, str]) -> None:
        self._ended[key] = None
        self._ended.move_to_end(key)
        while len(self._ended) > ENDED_VIDEOS_KEPT:
            self._ended.popitem(last=False)

    @property
    def dropped_short(self) -> int:
        """Closed sequences dropped for being shorter than ``min_sequence_length``."""
        return self._dropped_short_ended + sum(v.tracks.dropped_short for v in self._videos.values())

    @property
    def open_videos(self) -> int:
        return len(self._videos)

    def update(self, batch: FeatureBatch, now: float) -> tuple[list[str], list[ClosedSequence]]:
        """Track one frame. Returns (sequence id of each of its masks, sequences closed)."""
        key = (batch.camera_id, batch.video_id)
        if key in self._ended:
            raise ValueError(f"frame {batch.index} of video {batch.video_id!r} on {batch.camera_id!r} came after "
                             "the video ended")
        if batch.camera_id not in self._cameras:
            if len(self._cameras) >= self.params.max_cameras:
                raise ValueError(f"camera {batch.camera_id!r} would be camera {len(self._cameras) + 1} of a "
                                 f"tracker that serves at most {self.params.max_cameras} (--max-cameras)")
            self._cameras.add(batch.camera_id)
        closed: list[ClosedSequence] = []
        current = self._camera_video.get(batch.camera_id)
        if current is not None and current != batch.video_id:
            closed += self._finish((batch.camera_id, current))
        video = self._videos.get(key)
        if video is None:
            video = _Video(batch.camera_id, batch.extractor, batch.features.shape[1],
                           VideoTracks(batch.video_id, self.params.min_iou, self.params.max_gap,
                                       self.params.min_sequence_length, join_touching=self.params.join_touching), now,
                           joined_late=batch.index > 0)
            if key in self._early_ends:
                video.end_index, video.end_frames, video.end_seen = self._early_ends.pop(key)
            self._videos[key] = video
            self._camera_video[batch.camera_id] = batch.video_id
        if (batch.extractor, batch.features.shape[1]) != (video.extractor, video.dim):
            raise ValueError(f"frame {batch.index} of {batch.video_id!r} has {batch.extractor!r} features of "
                             f"dimension {batch.features.shape[1]}, the video so far {video.extractor!r} of {video.dim}")
        # raises ValueError for a frame at or before the last one, before changing anything
        finished = video.tracks.add(batch.index, batch.segments, list(batch.features))
        video.last_seen, video.last_index = now, batch.index
        video.frames_seen += 1
        closed += self._emit(video, finished)
        last_segment = {id(s.segments[-1]): self._public_id(video, s.sequence_id)
                        for s in video.tracks.open_sequences()}
        track_ids = [last_segment.get(id(segment), "") for segment in batch.segments]
        if video.end_index is not None and batch.index >= video.end_index:
            closed += self._finish(key)
        return track_ids, closed

    def end_video(self, camera_id: str, video_id: str, last_index: int, n_frames: int,
                  now: float) -> list[ClosedSequence]:
        """The recorder sent the last frame (``last_index``) of a video, ``n_frames`` frames in all."""
        key = (camera_id, video_id)
        video = self._videos.get(key)
        if video is None:
            if key not in self._ended:
                self._early_ends[key] = (last_index, n_frames, now)
            return []
        video.end_index, video.end_frames, video.end_seen = last_index, n_frames, now
        return self._finish(key) if video.last_index >= last_index else []

    def expire(self, now: float) -> list[ClosedSequence]:
        """Close videos that went quiet, or whose end was announced and whose last frames never came."""
        closed = []
        for key, video in list(self._videos.items()):
            quiet = now - video.last_seen
            if quiet >= self.params.idle_s or (video.end_seen is not None and now - video.end_seen >= self.params.end_grace_s
                                               and quiet >= self.params.end_grace_s):
                closed += self._finish(key)
        for key, (_, n_frames, since) in list(self._early_ends.items()):
            if now - since >= self.params.idle_s:    # an announced video none of whose frames came
                del self._early_ends[key]
                self._mark_ended(key)
                self.frames_lost += n_frames
        return closed

    def _finish(self, key: tuple[str, str]) -> list[ClosedSequence]:
        video = self._videos.pop(key)
        if self._camera_video.get(video.camera_id) == key[1]:
            del self._camera_video[video.camera_id]
        self._mark_ended(key)
        if video.end_frames is not None:
            self.frames_lost += max(0, video.end_frames - video.frames_seen)
        closed = self._emit(video, video.tracks.finish())
        self._dropped_short_ended += video.tracks.dropped_short
        return closed

    def _emit(self, video: _Video, sequences: list[tuple[Sequence, list]]) -> list[ClosedSequence]:
        out = []
        for sequence, rows in sequences:
            sequence.sequence_id = self._public_id(video, sequence.sequence_id)
            out.append(ClosedSequence(video.camera_id, sequence, np.stack(rows).astype(np.float32), video.extractor))
        return out

    def _public_id(self, video: _Video, tracker_id: str) -> str:
        """``<camera>/<video>/<n>`` from the IoUTracker's ``<video>/<n>`` (with the run tag after a late join)."""
        if not video.joined_late:
            return f"{video.camera_id}/{tracker_id}"
        video_id, number = tracker_id.rsplit("/", 1)
        return f"{video.camera_id}/{video_id}/{self.run_tag}-{number}"
