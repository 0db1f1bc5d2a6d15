"""Schemas of the live pipeline's streams (frames and ground truth are in common.messages).

Every message is a msgpack map with ``schema`` and ``version`` (see
common.codec); arrays carry dtype and shape. Each ``decode_*`` checks what it
reads (envelope, field types, array dtypes and shapes, finiteness of
features and weights, index ranges) and raises
:class:`common.codec.MessageError` naming the field, so a subscriber can
count the reject and go on.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import msgpack
import numpy as np

from common.codec import (BAD_ARRAY, BAD_FIELD, INCONSISTENT, MAX_INDEX, NON_FINITE, OUT_OF_RANGE, MessageError,
                          decode, encode, pack_array, require, require_count, require_index, require_int,
                          unpack_array)
from common.descriptors import SHAPE_COLUMNS
from common.messages import decode_frame
from common.types import ClosedSequence, Frame, Segment, Sequence

VIDEO_END_SCHEMA = "rws.video_end"
SEGMENTS_SCHEMA = "rws.segments"
FEATURES_SCHEMA = "rws.features"
TRACKS_SCHEMA = "rws.tracks"
SEQUENCE_SCHEMA = "rws.sequence"
TRIPLETS_SCHEMA = "rws.triplets"
MODEL_SCHEMA = "rws.model"
LABELS_SCHEMA = "rws.labels"
LABELS_EVENT_SCHEMA = "rws.labels_event"
STATUS_SCHEMA = "rws.status"

# The projection's tensors, in the order Projection.state_dict() lists them.
MODEL_TENSORS = ("first.weight", "first.bias", "second.weight", "second.bias", "mean", "scale")


def _str_list(m: dict, key: str, schema: str) -> list[str]:
    values = require(m, key, list, schema)
    if not all(isinstance(v, str) for v in values):
        raise MessageError(f"{schema}: field {key!r} must be a list of strings")
    return values


def _finite(array: np.ndarray, name: str) -> np.ndarray:
    if np.issubdtype(array.dtype, np.floating) and not np.all(np.isfinite(array)):
        bad = int((~np.isfinite(array)).sum())
        raise MessageError(f"{name}: {bad} values are NaN or infinite", NON_FINITE)
    return array


# ------------------------------------------------------------------ frames

def split_frame(payload: bytes) -> tuple[Frame, dict]:
    """The decoded frame and its colour image still packed as received.

    The segmenter forwards the packed colour to the featurizer unchanged, so
    the featurizer crops exactly the pixels the offline path decodes from the
    recording (re-encoding a JPEG would change them).
    """
    frame = decode_frame(payload)
    return frame, msgpack.unpackb(bytes(payload), raw=False, strict_map_key=False)["color"]


@dataclass
class VideoEnd:
    """The recorder sent the last frame of a video."""

    camera_id: str
    video_id: str
    last_index: int
    n_frames: int


def encode_video_end(end: VideoEnd) -> bytes:
    return encode(VIDEO_END_SCHEMA, {"camera_id": end.camera_id, "video_id": end.video_id,
                                     "last_index": int(end.last_index), "n_frames": int(end.n_frames)})


def decode_video_end(payload: bytes) -> VideoEnd:
    m = decode(payload, VIDEO_END_SCHEMA)
    return VideoEnd(require(m, "camera_id", str, VIDEO_END_SCHEMA), require(m, "video_id", str, VIDEO_END_SCHEMA),
                    require_index(m, "last_index", VIDEO_END_SCHEMA),
                    require_int(m, "n_frames", VIDEO_END_SCHEMA, 0, MAX_INDEX + 1))


# ------------------------------------------------------------------ segments (masks of one frame)

def _pack_segments(segments: list[Segment]) -> dict:
    boxes = np.array([s.box for s in segments], dtype=np.int32).reshape(-1, 4)
    return {"boxes": pack_array(boxes), "masks": [pack_array(np.asarray(s.mask, dtype=bool)) for s in segments]}


def _unpack_segments(m: dict, video_id: str, frame_indices: np.ndarray, schema: str,
                     image_shape: tuple[int, int] | None = None) -> list[Segment]:
    boxes = unpack_array(m.get("boxes"), f"{schema}.boxes", expect_ndim=2, expect_dtype="int32")
    masks = require(m, "masks", list, schema)
    if boxes.shape[1] != 4 or len(masks) != len(boxes) or len(frame_indices) != len(boxes):
        raise MessageError(f"{schema}: {len(boxes)} boxes of width {boxes.shape[1]}, {len(masks)} masks and "
                           f"{len(frame_indices)} frame indices do not match", INCONSISTENT)
    segments = []
    for i, (box, packed) in enumerate(zip(boxes.tolist(), masks)):
        x0, y0, x1, y1 = box
        if not (0 <= x0 < x1 and 0 <= y0 < y1):
            raise MessageError(f"{schema}.boxes[{i}]: {box} is empty or negative", OUT_OF_RANGE)
        if image_shape is not None and (x1 > image_shape[1] or y1 > image_shape[0]):
            raise MessageError(f"{schema}.boxes[{i}]: {box} leaves the {image_shape[1]}x{image_shape[0]} image",
                               OUT_OF_RANGE)
        mask = unpack_array(packed, f"{schema}.masks[{i}]", expect_ndim=2, expect_dtype="bool")
        if mask.shape != (y1 - y0, x1 - x0):
            raise MessageError(f"{schema}.masks[{i}]: shape {mask.shape} does not match box {box}", INCONSISTENT)
        segments.append(Segment(video_id, int(frame_indices[i]), (x0, y0, x1, y1), np.array(mask)))
    return segments


def _frame_header(m: dict, schema: str) -> tuple[str, str, int, int]:
    return (require(m, "camera_id", str, schema), require(m, "video_id", str, schema),
            require_index(m, "index", schema), require_int(m, "timestamp_ns", schema, -2 ** 63, 2 ** 63))


@dataclass
class SegmentsMessage:
    """The masks the segmenter found in one frame, with the frame's colour."""

    camera_id: str
    video_id: str
    index: int
    timestamp_ns: int
    color: np.ndarray
    segments: list[Segment]
    # (n, SHAPE_COLUMNS) float32 depth-shape columns of each mask (services.segmenter.shape), None where not sent
    shape: np.ndarray | None = None


def encode_segments(frame: Frame, packed_color: dict, segments: list[Segment],
                    shape: np.ndarray | None = None) -> bytes:
    extra = {} if shape is None else {"shape": pack_array(np.asarray(shape, dtype=np.float32))}
    return encode(SEGMENTS_SCHEMA, {"camera_id": frame.camera_id, "video_id": frame.video_id,
                                    "index": int(frame.index), "timestamp_ns": int(frame.timestamp_ns),
                                    "color": packed_color, **_pack_segments(segments), **extra})


def _shape_columns(m: dict, n: int, schema: str) -> np.ndarray | None:
    """The optional depth-shape columns: (n, SHAPE_COLUMNS) float32, finite, the flag column 0 or 1."""
    if m.get("shape") is None:
        return None
    shape = unpack_array(m["shape"], f"{schema}.shape", expect_ndim=2, expect_dtype="float32")
    if shape.shape != (n, SHAPE_COLUMNS):
        raise MessageError(f"{schema}.shape: shape {shape.shape} does not give {SHAPE_COLUMNS} columns per mask ({n})",
                           INCONSISTENT)
    _finite(shape, f"{schema}.shape")
    if n and not np.isin(shape[:, 0], (0.0, 1.0)).all():
        raise MessageError(f"{schema}.shape: the first column (described) must be 0 or 1", OUT_OF_RANGE)
    return np.array(shape)


def decode_segments(payload: bytes) -> SegmentsMessage:
    m = decode(payload, SEGMENTS_SCHEMA)
    camera_id, video_id, index, timestamp_ns = _frame_header(m, SEGMENTS_SCHEMA)
    color = unpack_array(m.get("color"), f"{SEGMENTS_SCHEMA}.color", expect_ndim=3, expect_dtype="uint8")
    if color.shape[2] != 3:
        raise MessageError(f"{SEGMENTS_SCHEMA}.color: expected (H, W, 3), got {color.shape}", BAD_ARRAY)
    n = len(require(m, "masks", list, SEGMENTS_SCHEMA))
    segments = _unpack_segments(m, video_id, np.full(n, index), SEGMENTS_SCHEMA, color.shape[:2])
    return SegmentsMessage(camera_id, video_id, index, timestamp_ns, np.array(color), segments,
                           _shape_columns(m, n, SEGMENTS_SCHEMA))


def decode_segments_packed(payload: bytes) -> tuple[SegmentsMessage, dict]:
    """A segments message with its colour left packed as sent (no image decoding), for viewers and bridges.

    ``color`` of the message is an empty (0, 0, 3) array; the packed colour (``{"codec": "jpeg", "data": ...}``
    or a raw array) comes second, its declared (H, W, 3) shape checked and bounding the boxes.
    """
    m = decode(payload, SEGMENTS_SCHEMA)
    camera_id, video_id, index, timestamp_ns = _frame_header(m, SEGMENTS_SCHEMA)
    packed = require(m, "color", dict, SEGMENTS_SCHEMA)
    shape = packed.get("shape")
    if (not isinstance(shape, list) or len(shape) != 3 or shape[2] != 3
            or not all(isinstance(v, int) and not isinstance(v, bool) and 0 < v <= MAX_INDEX for v in shape)):
        raise MessageError(f"{SEGMENTS_SCHEMA}.color: expected an (H, W, 3) shape, got {str(shape)[:40]}", BAD_ARRAY)
    n = len(require(m, "masks", list, SEGMENTS_SCHEMA))
    segments = _unpack_segments(m, video_id, np.full(n, index), SEGMENTS_SCHEMA, (shape[0], shape[1]))
    return (SegmentsMessage(camera_id, video_id, index, timestamp_ns, np.zeros((0, 0, 3), np.uint8), segments,
                            _shape_columns(m, n, SEGMENTS_SCHEMA)), packed)


# ------------------------------------------------------------------ feature batches (one frame)

def _features(m: dict, n: int, schema: str) -> np.ndarray:
    features = unpack_array(m.get("features"), f"{schema}.features", expect_ndim=2, expect_dtype="float32")
    if features.shape[0] != n or (n > 0 and features.shape[1] == 0):
        raise MessageError(f"{schema}.features: shape {features.shape} does not give one row per mask ({n})",
                           INCONSISTENT)
    return np.array(_finite(features, f"{schema}.features"))


@dataclass
class FeatureBatch:
    """The masks of one frame and their generic features Phi, one row per mask."""

    camera_id: str
    video_id: str
    index: int
    timestamp_ns: int
    extractor: str
    segments: list[Segment]
    features: np.ndarray        # (n, d) float32, finite


def encode_features(batch: FeatureBatch) -> bytes:
    return encode(FEATURES_SCHEMA, {"camera_id": batch.camera_id, "video_id": batch.video_id,
                                    "index": int(batch.index), "timestamp_ns": int(batch.timestamp_ns),
                                    "extractor": batch.extractor, **_pack_segments(batch.segments),
                                    "features": pack_array(np.asarray(batch.features, dtype=np.float32))})


def decode_features(payload: bytes) -> FeatureBatch:
    m = decode(payload, FEATURES_SCHEMA)
    camera_id, video_id, index, timestamp_ns = _frame_header(m, FEATURES_SCHEMA)
    n = len(require(m, "masks", list, FEATURES_SCHEMA))
    segments = _unpack_segments(m, video_id, np.full(n, index), FEATURES_SCHEMA)
    return FeatureBatch(camera_id, video_id, index, timestamp_ns, require(m, "extractor", str, FEATURES_SCHEMA),
                        segments, _features(m, n, FEATURES_SCHEMA))


# ------------------------------------------------------------------ track updates

@dataclass
class TrackUpdate:
    """What the tracker did with one frame: the track of each mask and the sequences it closed."""

    camera_id: str
    video_id: str
    index: int
    track_ids: list[str]        # sequence id of each mask of the frame, in order
    closed: list[str]           # sequences closed (and published) at this frame
    open_tracks: int


def encode_tracks(update: TrackUpdate) -> bytes:
    return encode(TRACKS_SCHEMA, {"camera_id": update.camera_id, "video_id": update.video_id,
                                  "index": int(update.index), "track_ids": list(update.track_ids),
                                  "closed": list(update.closed), "open_tracks": int(update.open_tracks)})


def decode_tracks(payload: bytes) -> TrackUpdate:
    m = decode(payload, TRACKS_SCHEMA)
    return TrackUpdate(require(m, "camera_id", str, TRACKS_SCHEMA), require(m, "video_id", str, TRACKS_SCHEMA),
                       require_index(m, "index", TRACKS_SCHEMA), _str_list(m, "track_ids", TRACKS_SCHEMA),
                       _str_list(m, "closed", TRACKS_SCHEMA), require_count(m, "open_tracks", TRACKS_SCHEMA))


# ------------------------------------------------------------------ closed sequences

def encode_sequence(message: ClosedSequence) -> bytes:
    s = message.sequence
    return encode(SEQUENCE_SCHEMA, {
        "camera_id": message.camera_id, "sequence_id": s.sequence_id, "video_id": s.video_id,
        "frame_index": pack_array(np.array([seg.frame_index for seg in s.segments], dtype=np.int64)),
        **_pack_segments(s.segments), "extractor": message.extractor,
        "features": pack_array(np.asarray(message.features, dtype=np.float32))})


def decode_sequence(payload: bytes) -> ClosedSequence:
    m = decode(payload, SEQUENCE_SCHEMA)
    camera_id = require(m, "camera_id", str, SEQUENCE_SCHEMA)
    sequence_id = require(m, "sequence_id", str, SEQUENCE_SCHEMA)
    video_id = require(m, "video_id", str, SEQUENCE_SCHEMA)
    frames = unpack_array(m.get("frame_index"), f"{SEQUENCE_SCHEMA}.frame_index", expect_ndim=1,
                          expect_dtype="int64")
    if len(frames) == 0:
        raise MessageError(f"{SEQUENCE_SCHEMA}: sequence {sequence_id[:60]!r} has no masks", BAD_ARRAY)
    if frames.min() < 0 or frames.max() >= MAX_INDEX:
        raise MessageError(f"{SEQUENCE_SCHEMA}.frame_index: frame indices must lie in [0, {MAX_INDEX})", OUT_OF_RANGE)
    segments = _unpack_segments(m, video_id, frames, SEQUENCE_SCHEMA)
    return ClosedSequence(camera_id, Sequence(sequence_id, video_id, segments),
                           _features(m, len(segments), SEQUENCE_SCHEMA), require(m, "extractor", str, SEQUENCE_SCHEMA))


# ------------------------------------------------------------------ triplet batches

@dataclass
class TripletBatch:
    """Mask triplets sampled by random walks, addressed as (sequence, mask offset) pairs.

    ``anchor``, ``positive``, ``negative`` are (m, 2) int64 arrays of rows
    [index into sequence_ids, offset of the mask within that sequence];
    ``confidence`` is (m,) float32 in [0, 1]. ``fresh``: train a new Gamma on
    this batch alone, as rws eval does (the settled graph's batch), instead
    of continuing the current one; an optional field, absent means False.
    """

    batch_id: str
    seed: int
    graph_sequences: int        # sequences in the graph the walks ran on
    sequence_ids: list[str]
    anchor: np.ndarray
    positive: np.ndarray
    negative: np.ndarray
    confidence: np.ndarray
    fresh: bool = False

    def __len__(self) -> int:
        return len(self.anchor)


def encode_triplets(batch: TripletBatch) -> bytes:
    return encode(TRIPLETS_SCHEMA, {
        "batch_id": batch.batch_id, "seed": int(batch.seed), "graph_sequences": int(batch.graph_sequences),
        "sequence_ids": list(batch.sequence_ids),
        **{k: pack_array(np.asarray(getattr(batch, k), dtype=np.int64)) for k in ("anchor", "positive", "negative")},
        "confidence": pack_array(np.asarray(batch.confidence, dtype=np.float32)), "fresh": bool(batch.fresh)})


def decode_triplets(payload: bytes) -> TripletBatch:
    m = decode(payload, TRIPLETS_SCHEMA)
    ids = _str_list(m, "sequence_ids", TRIPLETS_SCHEMA)
    parts = {}
    for k in ("anchor", "positive", "negative"):
        a = unpack_array(m.get(k), f"{TRIPLETS_SCHEMA}.{k}", expect_ndim=2, expect_dtype="int64")
        if a.shape[1] != 2:
            raise MessageError(f"{TRIPLETS_SCHEMA}.{k}: expected (m, 2) rows of [sequence, offset], got {a.shape}",
                               BAD_ARRAY)
        if len(a) and (a[:, 0].min() < 0 or a[:, 0].max() >= len(ids) or a[:, 1].min() < 0):
            raise MessageError(f"{TRIPLETS_SCHEMA}.{k}: sequence index outside the {len(ids)} listed, "
                               "or a negative mask offset", OUT_OF_RANGE)
        parts[k] = np.array(a)
    confidence = _finite(unpack_array(m.get("confidence"), f"{TRIPLETS_SCHEMA}.confidence", expect_ndim=1,
                                      expect_dtype="float32"), f"{TRIPLETS_SCHEMA}.confidence")
    lengths = {len(parts["anchor"]), len(parts["positive"]), len(parts["negative"]), len(confidence)}
    if len(lengths) != 1:
        raise MessageError(f"{TRIPLETS_SCHEMA}: anchor, positive, negative and confidence differ in length",
                           INCONSISTENT)
    if len(confidence) and (confidence.min() < 0 or confidence.max() > 1):
        raise MessageError(f"{TRIPLETS_SCHEMA}.confidence: values must lie in [0, 1]", OUT_OF_RANGE)
    fresh = m.get("fresh", False)
    if not isinstance(fresh, bool):
        raise MessageError(f"{TRIPLETS_SCHEMA}.fresh: expected a boolean, got {type(fresh).__name__}", BAD_FIELD)
    return TripletBatch(require(m, "batch_id", str, TRIPLETS_SCHEMA), require(m, "seed", int, TRIPLETS_SCHEMA),
                        require_count(m, "graph_sequences", TRIPLETS_SCHEMA), ids, parts["anchor"],
                        parts["positive"], parts["negative"], np.array(confidence), fresh)


# ------------------------------------------------------------------ projection-model versions

@dataclass
class ModelVersion:
    """One trained version of Gamma: its weights and how it was trained."""

    version: int
    in_dim: int
    hidden_dim: int
    out_dim: int
    state: dict[str, np.ndarray]   # MODEL_TENSORS -> float32 arrays
    trained_batches: int
    trained_triplets: int
    loss: float
    created_at: float               # unix time


def _model_shapes(in_dim: int, hidden_dim: int, out_dim: int) -> dict[str, tuple[int, ...]]:
    return {"first.weight": (hidden_dim, in_dim), "first.bias": (hidden_dim,),
            "second.weight": (out_dim, hidden_dim), "second.bias": (out_dim,), "mean": (in_dim,), "scale": ()}


def encode_model(model: ModelVersion) -> bytes:
    return encode(MODEL_SCHEMA, {
        "model_version": int(model.version), "in_dim": int(model.in_dim), "hidden_dim": int(model.hidden_dim),
        "out_dim": int(model.out_dim),
        "state": {k: pack_array(np.asarray(model.state[k], dtype=np.float32)) for k in MODEL_TENSORS},
        "trained_batches": int(model.trained_batches), "trained_triplets": int(model.trained_triplets),
        "loss": float(model.loss), "created_at": float(model.created_at)})


def decode_model(payload: bytes) -> ModelVersion:
    m = decode(payload, MODEL_SCHEMA)
    dims = [require(m, k, int, MODEL_SCHEMA) for k in ("in_dim", "hidden_dim", "out_dim")]
    if min(dims) < 1:
        raise MessageError(f"{MODEL_SCHEMA}: dimensions must be positive, got {dims}", OUT_OF_RANGE)
    packed = require(m, "state", dict, MODEL_SCHEMA)
    state = {}
    for name, shape in _model_shapes(*dims).items():
        array = unpack_array(packed.get(name), f"{MODEL_SCHEMA}.state.{name}", expect_dtype="float32")
        if array.shape != shape:
            raise MessageError(f"{MODEL_SCHEMA}.state.{name}: shape {array.shape}, expected {shape}", BAD_ARRAY)
        state[name] = np.array(_finite(array, f"{MODEL_SCHEMA}.state.{name}"))
    if not state["scale"] > 0:
        raise MessageError(f"{MODEL_SCHEMA}.state.scale must be positive", OUT_OF_RANGE)
    loss = require(m, "loss", float, MODEL_SCHEMA)
    return ModelVersion(require(m, "model_version", int, MODEL_SCHEMA), *dims, state,
                        require_count(m, "trained_batches", MODEL_SCHEMA),
                        require_count(m, "trained_triplets", MODEL_SCHEMA), loss,
                        require(m, "created_at", float, MODEL_SCHEMA))


# ------------------------------------------------------------------ labels

@dataclass
class LabelTable:
    """Category labels of sequences (and optionally of their masks) at one refresh.

    ``mask_labels`` concatenates the labels of each listed sequence's masks,
    ``mask_counts[i]`` of them for sequence i, in the sequence's frame order.
    ``n_total`` is how many sequences the grapher labels, before any filter.
    """

    model_version: int
    refreshed_at: float
    n_categories: int
    sequence_ids: list[str]
    camera_ids: list[str]
    video_ids: list[str]
    labels: np.ndarray              # (n,) int64
    mask_counts: np.ndarray         # (n,) int64
    mask_labels: np.ndarray | None = None
    n_total: int = 0

    def __len__(self) -> int:
        return len(self.sequence_ids)

    def select(self, rows: np.ndarray, with_masks: bool) -> "LabelTable":
        """The table restricted to ``rows`` (indices, in order)."""
        rows = np.asarray(rows, dtype=np.int64)
        mask_labels = None
        if with_masks and self.mask_labels is not None:
            starts = np.concatenate([[0], np.cumsum(self.mask_counts)[:-1]]).astype(np.int64)
            pieces = [self.mask_labels[starts[r]:starts[r] + self.mask_counts[r]] for r in rows]
            mask_labels = np.concatenate(pieces) if pieces else np.zeros(0, dtype=np.int64)
        return LabelTable(self.model_version, self.refreshed_at, self.n_categories,
                          [self.sequence_ids[r] for r in rows], [self.camera_ids[r] for r in rows],
                          [self.video_ids[r] for r in rows], self.labels[rows], self.mask_counts[rows],
                          mask_labels, self.n_total)


_COMPACT_INTS = (np.int8, np.int16, np.int32, np.int64)


def _pack_ints(values) -> dict:
    """An integer array in the narrowest signed type that holds it: a label fits a byte, and at 100,000
    sequences the mask labels were half of a 7.7 MB labels reply as int64."""
    values = np.asarray(values, dtype=np.int64)
    lo, hi = (int(values.min()), int(values.max())) if len(values) else (0, 0)
    dtype = next(t for t in _COMPACT_INTS if np.iinfo(t).min <= lo and hi <= np.iinfo(t).max)
    return pack_array(values.astype(dtype))


def _unpack_ints(obj, name: str) -> np.ndarray:
    """What _pack_ints made (or an int64 array of an older sender) as a new int64 array."""
    array = unpack_array(obj, name, expect_ndim=1)
    if array.dtype not in _COMPACT_INTS:
        raise MessageError(f"{name}: expected signed integers, got dtype {array.dtype}", BAD_ARRAY)
    return array.astype(np.int64)


def encode_labels(table: LabelTable) -> bytes:
    return encode(LABELS_SCHEMA, {
        "model_version": int(table.model_version), "refreshed_at": float(table.refreshed_at),
        "n_categories": int(table.n_categories), "n_total": int(table.n_total),
        "sequence_ids": list(table.sequence_ids), "camera_ids": list(table.camera_ids),
        "video_ids": list(table.video_ids), "labels": _pack_ints(table.labels),
        "mask_counts": _pack_ints(table.mask_counts),
        "mask_labels": None if table.mask_labels is None else _pack_ints(table.mask_labels)})


def decode_labels(payload: bytes) -> LabelTable:
    m = decode(payload, LABELS_SCHEMA)
    ids = _str_list(m, "sequence_ids", LABELS_SCHEMA)
    cameras = _str_list(m, "camera_ids", LABELS_SCHEMA)
    videos = _str_list(m, "video_ids", LABELS_SCHEMA)
    labels = _unpack_ints(m.get("labels"), f"{LABELS_SCHEMA}.labels")
    counts = _unpack_ints(m.get("mask_counts"), f"{LABELS_SCHEMA}.mask_counts")
    if not len(ids) == len(cameras) == len(videos) == len(labels) == len(counts):
        raise MessageError(f"{LABELS_SCHEMA}: the per-sequence fields differ in length", INCONSISTENT)
    # at most one mask per frame of a video, so the sum over any table fits an int64
    if len(counts) and (counts.min() < 0 or counts.max() > MAX_INDEX):
        raise MessageError(f"{LABELS_SCHEMA}.mask_counts: counts must lie in [0, {MAX_INDEX}]", OUT_OF_RANGE)
    mask_labels = None
    if m.get("mask_labels") is not None:
        mask_labels = _unpack_ints(m["mask_labels"], f"{LABELS_SCHEMA}.mask_labels")
        if len(mask_labels) != int(counts.sum()):
            raise MessageError(f"{LABELS_SCHEMA}.mask_labels: {len(mask_labels)} labels for "
                               f"{int(counts.sum())} masks", INCONSISTENT)
    return LabelTable(require(m, "model_version", int, LABELS_SCHEMA), require(m, "refreshed_at", float, LABELS_SCHEMA),
                      require_count(m, "n_categories", LABELS_SCHEMA), ids, cameras, videos, labels, counts,
                      mask_labels,
                      require_count(m, "n_total", LABELS_SCHEMA))


@dataclass
class LabelsEvent:
    """Announcement of a label refresh (the table itself is fetched with a get)."""

    model_version: int
    refreshed_at: float
    n_sequences: int
    n_categories: int
    category_sizes: list[int] = field(default_factory=list)   # sequences per category id


def encode_labels_event(event: LabelsEvent) -> bytes:
    return encode(LABELS_EVENT_SCHEMA, {"model_version": int(event.model_version),
                                        "refreshed_at": float(event.refreshed_at),
                                        "n_sequences": int(event.n_sequences),
                                        "n_categories": int(event.n_categories),
                                        "category_sizes": [int(c) for c in event.category_sizes]})


def decode_labels_event(payload: bytes) -> LabelsEvent:
    m = decode(payload, LABELS_EVENT_SCHEMA)
    sizes = require(m, "category_sizes", list, LABELS_EVENT_SCHEMA)
    if not all(isinstance(c, int) and not isinstance(c, bool) for c in sizes):
        raise MessageError(f"{LABELS_EVENT_SCHEMA}: category_sizes must be integers", BAD_FIELD)
    if any(c < 0 for c in sizes):
        raise MessageError(f"{LABELS_EVENT_SCHEMA}: category_sizes must be counts (>= 0)", OUT_OF_RANGE)
    return LabelsEvent(require(m, "model_version", int, LABELS_EVENT_SCHEMA),
                       require(m, "refreshed_at", float, LABELS_EVENT_SCHEMA),
                       require_count(m, "n_sequences", LABELS_EVENT_SCHEMA),
                       require_count(m, "n_categories", LABELS_EVENT_SCHEMA), sizes)


# ------------------------------------------------------------------ service status

def encode_status(status: dict) -> bytes:
    return encode(STATUS_SCHEMA, {"status": status})


def decode_status(payload: bytes) -> dict:
    return require(decode(payload, STATUS_SCHEMA), "status", dict, STATUS_SCHEMA)


# ------------------------------------------------------------------ latency traces (Zenoh attachments)

def append_trace(attachment: bytes | None, stage: str, received_ns: int, started_ns: int, sent_ns: int) -> bytes:
    """The per-frame trace ``[[stage, received_ns, started_ns, sent_ns], ...]`` with one more stage.

    received: Zenoh delivered the input; started: the stage began working on
    it (the difference is time spent queued); sent: the output left. Traces
    ride in the Zenoh attachment, not the payload: they are measurement, not
    data, and stay out of recordings. A trace that does not decode is
    restarted rather than rejected. Times are wall-clock nanoseconds, so
    they compare only between processes on one machine (or synced clocks).
    """
    return msgpack.packb(read_trace(attachment) + [[stage, int(received_ns), int(started_ns), int(sent_ns)]])


def read_trace(attachment: bytes | None) -> list[list]:
    if not attachment:
        return []
    try:
        trace = msgpack.unpackb(bytes(attachment), raw=False)
    except Exception:  # msgpack raises several unrelated types
        return []
    return trace if isinstance(trace, list) else []
