"""Bookkeeping every service keeps about its streams, without any Zenoh in it.

- :class:`StreamCounters`: received, published, rejected (by reason),
  dropped and missed messages per stream, reported in the status reply.
  Rejects are counted by category (:data:`REJECT_REASONS`, a fixed set),
  never by the error text, which may quote what a sender chose; the last
  few full messages are kept (``recent_rejects``) for the status reply.
- :class:`FrameGaps`: frames that never arrived, from holes in a video's
  frame indices (raw frames may be dropped under load; they are counted).
- :class:`SourceGaps`: sequence numbers never received from each
  publisher, persisted by services that keep state, so that samples lost
  while the service was down (beyond the publisher's cache) are detected
  and counted instead of silently missing.
"""
from __future__ import annotations

import logging
import threading
from collections import defaultdict, deque

from common.codec import MAX_INDEX, REASONS, MessageError

log = logging.getLogger(__name__)

_FIRST_LOGGED = 10
_LOG_EVERY = 100

# Reasons beyond the decoders' (common.codec.REASONS): a handler's ValueError
# about input it cannot use, and any other exception a handler raised.
UNUSABLE_INPUT = "unusable input"
HANDLER_ERROR = "handler error"
REJECT_REASONS = REASONS + (UNUSABLE_INPUT, HANDLER_ERROR)
# full reject messages kept per service (all streams together), and the length each is cut to
RECENT_REJECTS = 20
_MESSAGE_CHARS = 300


def reason_of(error: Exception | str) -> str:
    """The category of a reject, one of :data:`REJECT_REASONS` (never text a sender chose).

    A MessageError carries its category; another ValueError is a handler's
    word that it cannot use the input; any other exception is a handler
    error. A string counts as itself if it is one of the categories, else as
    a handler error (the runtime passes a crashed handler's exception text).
    """
    if isinstance(error, MessageError):
        return error.reason if error.reason in REJECT_REASONS else HANDLER_ERROR
    if isinstance(error, ValueError):
        return UNUSABLE_INPUT
    if isinstance(error, str) and error in REJECT_REASONS:
        return error
    return HANDLER_ERROR


def _cut(text: str) -> str:
    return text if len(text) <= _MESSAGE_CHARS else text[:_MESSAGE_CHARS] + "..."


class StreamCounters:
    """Per-stream message counts; ``as_dict`` is what a status reply shows.

    Zenoh callbacks (miss notifications, status queries) run on Zenoh's
    threads while the service counts on its own, hence the lock.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.received: dict[str, int] = defaultdict(int)
        self.published: dict[str, int] = defaultdict(int)
        self.rejected: dict[str, dict[str, int]] = defaultdict(lambda: defaultdict(int))
        self.dropped: dict[str, dict[str, int]] = defaultdict(lambda: defaultdict(int))
        self.missed: dict[str, int] = defaultdict(int)
        self.recent_rejects: deque[str] = deque(maxlen=RECENT_REJECTS)

    def receive(self, stream: str) -> None:
        with self._lock:
            self.received[stream] += 1

    def publish(self, stream: str) -> None:
        with self._lock:
            self.published[stream] += 1

    def reject(self, stream: str, error: Exception | str) -> None:
        """Count a message that failed validation under its category (:func:`reason_of`).

        The full text goes to ``recent_rejects`` (the last few, cut short) and
        to the log for the first few rejects of a stream and then every hundredth.
        """
        reason = reason_of(error)
        text = _cut(str(error))
        with self._lock:
            self.rejected[stream][reason] += 1
            self.recent_rejects.append(f"{stream}: {reason}: {text}")
        total = self.rejected_total(stream)
        if total <= _FIRST_LOGGED or total % _LOG_EVERY == 0:
            log.warning("rejected a message on %s (%d so far, %s): %s", stream, total, reason, text)

    def drop(self, stream: str, reason: str, n: int = 1) -> None:
        """Count messages deliberately not processed (load shedding, duplicates, filters)."""
        if n > 0:
            with self._lock:
                self.dropped[stream][reason] += n

    def miss(self, stream: str, n: int) -> None:
        """Count samples a publisher sent that never reached us."""
        if n > 0:
            with self._lock:
                self.missed[stream] += n
            log.warning("%d message(s) on %s were lost (%d so far)", n, stream, self.missed[stream])

    def rejected_total(self, stream: str | None = None) -> int:
        with self._lock:
            streams = [stream] if stream is not None else list(self.rejected)
            return sum(sum(self.rejected[s].values()) for s in streams if s in self.rejected)

    def as_dict(self) -> dict:
        with self._lock:
            return {"received": dict(self.received), "published": dict(self.published),
                    "rejected": {s: dict(r) for s, r in self.rejected.items()},
                    "dropped": {s: dict(r) for s, r in self.dropped.items()}, "missed": dict(self.missed),
                    "recent_rejects": list(self.recent_rejects)}


# A jump ahead by more than this many frames within one video (55 minutes at
# 30 fps) is not a run of lost frames but a sender that restarted or skipped
# ahead: it is counted in FrameGaps.jumps and the video goes on from the new
# index as if it were a new stream, instead of adding (up to 2^31) "never
# arrived" frames in one step.
MAX_FRAME_GAP = 100_000
# Likewise for publisher sequence numbers in SourceGaps: a jump of more than
# this many samples opens no holes (one per skipped number would be an
# unbounded set); it is counted in SourceGaps.jumps and logged.
MAX_SOURCE_GAP = 100_000


class FrameGaps:
    """Counts frame indices skipped within each video (frames lost before they reached us).

    ``missing`` is the number of frames that never arrived; ``jumps`` the
    number of times a video skipped ahead by more than :data:`MAX_FRAME_GAP`
    frames (not counted as missing). Indices outside [0, MAX_INDEX) (which
    decoders reject) are ignored.
    """

    def __init__(self) -> None:
        self._last: dict[str, int] = {}
        self.missing = 0
        self.jumps = 0

    def observe(self, video_id: str, index: int) -> int:
        """Record a frame; returns how many frames of its video were skipped just before it."""
        if not 0 <= index < MAX_INDEX:
            return 0
        last = self._last.get(video_id)
        gap = index - last - 1 if last is not None and index > last else 0
        if last is None or index > last:
            self._last[video_id] = index
        if gap > MAX_FRAME_GAP:
            log.warning("video %.80s jumped from frame %d to %d; counted as a new stream, not as %d lost frames",
                        video_id, last, index, gap)
            self.jumps += 1
            gap = 0
        self.missing += gap
        return gap

    def forget(self, video_id: str) -> None:
        self._last.pop(video_id, None)


class SourceGaps:
    """Sequence numbers never received from each publisher (keyed by its global id).

    A sample past the last one seen opens a hole for every number skipped; a
    later sample with a skipped number (a cache replay arriving after newer
    samples) closes its hole. Holes still open are samples lost for good,
    e.g. published while this service was down beyond the publisher's
    cache. Deduplication is not done here: consumers recognise a repeated
    message by its content id (sequence id, batch id). A jump ahead by more
    than :data:`MAX_SOURCE_GAP` numbers opens no holes (a restarted or
    hostile publisher must not make the set unbounded); it counts in ``jumps``.
    """

    def __init__(self, state: dict | None = None) -> None:
        self._last: dict[str, int] = {k: int(v["last"]) for k, v in (state or {}).items()}
        self._holes: dict[str, set[int]] = {k: set(v["holes"]) for k, v in (state or {}).items()}
        self.jumps = 0   # jumps ahead by more than MAX_SOURCE_GAP (no holes opened), since this object was made

    def observe(self, source: str, sn: int) -> None:
        last = self._last.get(source)
        if last is None or sn > last:
            if last is not None and sn - last - 1 > MAX_SOURCE_GAP:
                log.warning("publisher %s: sequence number %d follows %d; counted as a restart, not as %d "
                            "missing samples", source, sn, last, sn - last - 1)
                self.jumps += 1
            elif last is not None and sn > last + 1:
                log.warning("publisher %s: sequence number %d follows %d, %d sample(s) missing so far",
                            source, sn, last, sn - last - 1)
                self._holes.setdefault(source, set()).update(range(last + 1, sn))
            self._last[source] = sn
        else:
            self._holes.get(source, set()).discard(sn)

    @property
    def open_holes(self) -> int:
        return sum(len(h) for h in self._holes.values())

    def state(self) -> dict:
        """JSON-able state for a snapshot or checkpoint."""
        return {k: {"last": v, "holes": sorted(self._holes.get(k, ()))} for k, v in self._last.items()}
