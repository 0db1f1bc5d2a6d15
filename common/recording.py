"""MCAP recordings: one file per recording, msgpack messages on two topics.

``/rws/frame`` carries camera frames (schema ``rws.frame``); ``/rws/ground_truth``
carries instance masks and categories (schema ``rws.ground_truth``), which only
evaluation reads. A metadata record ``rws.recording`` holds the category names
and how the recording was made. The log time of a message is its frame's
timestamp, and a frame's ground truth is written right after the frame.
"""
from __future__ import annotations

import json
import logging
import os
from collections.abc import Iterator
from dataclasses import dataclass, field

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from common.codec import MessageError
from common.messages import (FRAME_SCHEMA, GROUND_TRUTH_SCHEMA, decode_frame, decode_ground_truth,
                             encode_frame, encode_ground_truth)
from common.types import Frame, GroundTruth

FRAME_TOPIC = "/rws/frame"
GROUND_TRUTH_TOPIC = "/rws/ground_truth"
METADATA_NAME = "rws.recording"

log = logging.getLogger(__name__)


class RecordingError(RuntimeError):
    """A recording that cannot be opened or read."""


@dataclass
class RecordingInfo:
    """What a recording's metadata says about it."""

    category_names: list[str] = field(default_factory=list)
    attributes: dict[str, str] = field(default_factory=dict)


class RecordingWriter:
    """Write frames (and optionally their ground truth) into one MCAP file."""

    def __init__(self, path: str | os.PathLike, info: RecordingInfo | None = None):
        self._file = open(path, "wb")
        self._writer = Writer(self._file, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library="rws")
        frame_schema = self._writer.register_schema(FRAME_SCHEMA, "msgpack", b"")
        gt_schema = self._writer.register_schema(GROUND_TRUTH_SCHEMA, "msgpack", b"")
        self._frame_channel = self._writer.register_channel(FRAME_TOPIC, "msgpack", frame_schema)
        self._gt_channel = self._writer.register_channel(GROUND_TRUTH_TOPIC, "msgpack", gt_schema)
        self._sequence = 0
        info = info or RecordingInfo()
        self._writer.add_metadata(METADATA_NAME, {"category_names": json.dumps(info.category_names),
                                                  **{k: str(v) for k, v in info.attributes.items()}})

    def write(self, frame: Frame, ground_truth: GroundTruth | None = None) -> None:
        t = int(frame.timestamp_ns)
        self._writer.add_message(self._frame_channel, t, encode_frame(frame), t, self._sequence)
        self._sequence += 1
        if ground_truth is not None:
            self._writer.add_message(self._gt_channel, t, encode_ground_truth(ground_truth), t, self._sequence)
            self._sequence += 1

    def close(self) -> None:
        if self._file.closed:
            return
        self._writer.finish()
        self._file.close()

    def __enter__(self) -> "RecordingWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


MCAP_MAGIC = b"\x89MCAP0\r\n"     # every complete MCAP file starts and ends with it


def _damage(path: str | os.PathLike, exc: Exception) -> str:
    """What is wrong with a file the MCAP reader failed on, in words: truncated, or corrupt."""
    try:
        with open(path, "rb") as f:
            f.seek(max(0, os.path.getsize(path) - len(MCAP_MAGIC)))
            complete = f.read() == MCAP_MAGIC
    except OSError:
        complete = True
    if not complete:
        return (f"the file is truncated: it stops after {os.path.getsize(path):,} bytes without MCAP's end "
                "marker (was the recording cut off while it was written?)")
    return f"the file is corrupt ({exc})"


def _open(path: str | os.PathLike):
    if not os.path.exists(path):
        raise RecordingError(f"{path}: no such recording")
    if os.path.getsize(path) == 0:
        raise RecordingError(f"{path}: the file is empty, not an MCAP recording")
    f = open(path, "rb")
    try:
        return f, make_reader(f)
    except (McapError, ValueError, OSError) as exc:
        f.close()
        raise RecordingError(f"{path}: not a readable MCAP file ({exc})") from None


def read_info(path: str | os.PathLike) -> RecordingInfo:
    """The recording's ``rws.recording`` metadata (empty if it has none)."""
    f, reader = _open(path)
    try:
        for record in reader.iter_metadata():
            if record.name == METADATA_NAME:
                attributes = dict(record.metadata)
                names = json.loads(attributes.pop("category_names", "[]"))
                return RecordingInfo(list(names), attributes)
    except (McapError, ValueError, OSError) as exc:
        raise RecordingError(f"{path}: cannot read its metadata: {_damage(path, exc)}") from None
    finally:
        f.close()
    return RecordingInfo()


@dataclass
class ReadStats:
    """What reading a recording skipped, by reason."""

    frames: int = 0
    rejected: dict[str, int] = field(default_factory=dict)

    def reject(self, reason: str) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1


def iter_recording(path: str | os.PathLike, with_ground_truth: bool = True,
                   stats: ReadStats | None = None) -> Iterator[tuple[Frame, GroundTruth | None]]:
    """Yield (frame, ground truth or None) in log-time order.

    Malformed messages are skipped, logged and counted in ``stats``; a file
    whose end is corrupt yields what was readable and then raises
    :class:`RecordingError`.
    """
    stats = stats if stats is not None else ReadStats()
    topics = [FRAME_TOPIC, GROUND_TRUTH_TOPIC] if with_ground_truth else [FRAME_TOPIC]
    f, reader = _open(path)
    pending: Frame | None = None
    try:
        try:
            for _, channel, message in reader.iter_messages(topics=topics):
                try:
                    if channel.topic == FRAME_TOPIC:
                        frame = decode_frame(message.data)
                    else:
                        gt = decode_ground_truth(message.data)
                except MessageError as exc:
                    log.warning("%s: skipped a message on %s: %s", path, channel.topic, exc)
                    stats.reject(f"malformed {channel.topic} message")
                    continue
                if channel.topic == FRAME_TOPIC:
                    if pending is not None:
                        stats.frames += 1
                        yield pending, None
                    if with_ground_truth:
                        pending = frame
                    else:
                        stats.frames += 1
                        yield frame, None
                elif pending is not None and (gt.video_id, gt.index) == (pending.video_id, pending.index):
                    stats.frames += 1
                    yield pending, gt
                    pending = None
                else:
                    stats.reject("ground truth without its frame")
        except (McapError, ValueError, OSError, EOFError) as exc:
            raise RecordingError(f"{path}: unreadable after {stats.frames} frames: {_damage(path, exc)}") from None
        if pending is not None:
            stats.frames += 1
            yield pending, None
    finally:
        f.close()
