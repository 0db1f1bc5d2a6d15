"""Schemas of the messages stored in recordings and sent between services.

Each ``encode_*`` returns msgpack bytes; each ``decode_*`` validates what it
reads and raises :class:`common.codec.MessageError` with the offending field.
"""
from __future__ import annotations

import numpy as np

from common.codec import (BAD_ARRAY, BAD_FIELD, INCONSISTENT, NON_FINITE, OUT_OF_RANGE, MessageError, decode, encode,
                          pack_array, require, require_index, require_int, unpack_array)
from common.types import Frame, GroundTruth, Intrinsics

FRAME_SCHEMA = "rws.frame"
GROUND_TRUTH_SCHEMA = "rws.ground_truth"


def encode_frame(frame: Frame, color_codec: str = "jpeg", depth_codec: str = "zstd") -> bytes:
    """A camera frame; colour is JPEG (quality 95) by default, depth lossless (zstd by default: a quarter of
    PNG's cost to encode and decode, for a third more bytes; README, "Depth on the wire")."""
    body = {
        "video_id": frame.video_id,
        "index": int(frame.index),
        "timestamp_ns": int(frame.timestamp_ns),
        "camera_id": frame.camera_id,
        "color": pack_array(frame.color, color_codec),
        "depth_mm": None if frame.depth_mm is None else pack_array(frame.depth_mm, depth_codec),
        "intrinsics": None if frame.intrinsics is None else frame.intrinsics.as_dict(),
    }
    return encode(FRAME_SCHEMA, body)


def decode_frame(payload: bytes) -> Frame:
    m = decode(payload, FRAME_SCHEMA)
    video_id = require(m, "video_id", str, FRAME_SCHEMA)
    index = require_index(m, "index", FRAME_SCHEMA)
    timestamp_ns = require_int(m, "timestamp_ns", FRAME_SCHEMA, -2 ** 63, 2 ** 63)
    camera_id = require(m, "camera_id", str, FRAME_SCHEMA)
    color = unpack_array(m.get("color"), f"{FRAME_SCHEMA}.color", expect_ndim=3, expect_dtype="uint8")
    if color.shape[2] != 3 or color.shape[0] == 0 or color.shape[1] == 0:
        raise MessageError(f"{FRAME_SCHEMA}.color: expected a non-empty (H, W, 3) image, got {color.shape}",
                           BAD_ARRAY)
    depth = None
    if m.get("depth_mm") is not None:
        depth = unpack_array(m["depth_mm"], f"{FRAME_SCHEMA}.depth_mm", expect_ndim=2, expect_dtype="uint16")
        if depth.shape != color.shape[:2]:
            raise MessageError(f"{FRAME_SCHEMA}: depth {depth.shape} and colour {color.shape[:2]} differ in size",
                               INCONSISTENT)
    intrinsics = None
    if m.get("intrinsics") is not None:
        try:
            intrinsics = Intrinsics.from_dict(m["intrinsics"])
        except (KeyError, TypeError, ValueError, OverflowError) as exc:
            raise MessageError(f"{FRAME_SCHEMA}.intrinsics: malformed ({type(exc).__name__})", BAD_FIELD) from None
        values = np.array([intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy])
        if not np.all(np.isfinite(values)) or intrinsics.fx <= 0 or intrinsics.fy <= 0:
            raise MessageError(f"{FRAME_SCHEMA}.intrinsics: focal lengths must be finite and positive",
                               NON_FINITE if not np.all(np.isfinite(values)) else OUT_OF_RANGE)
    return Frame(video_id, index, timestamp_ns, np.array(color), None if depth is None else np.array(depth),
                 intrinsics, camera_id)


def encode_ground_truth(gt: GroundTruth) -> bytes:
    body = {
        "video_id": gt.video_id,
        "index": int(gt.index),
        "instance_mask": pack_array(gt.instance_mask.astype(np.uint16), "zstd"),
        "instance_category": [[int(k), int(v)] for k, v in sorted(gt.instance_category.items())],
    }
    return encode(GROUND_TRUTH_SCHEMA, body)


def decode_ground_truth(payload: bytes) -> GroundTruth:
    m = decode(payload, GROUND_TRUTH_SCHEMA)
    video_id = require(m, "video_id", str, GROUND_TRUTH_SCHEMA)
    index = require_index(m, "index", GROUND_TRUTH_SCHEMA)
    mask = unpack_array(m.get("instance_mask"), f"{GROUND_TRUTH_SCHEMA}.instance_mask", expect_ndim=2)
    pairs = require(m, "instance_category", list, GROUND_TRUTH_SCHEMA)
    if not all(isinstance(p, (list, tuple)) and len(p) == 2 and all(type(x) is int for x in p) for p in pairs):
        raise MessageError(f"{GROUND_TRUTH_SCHEMA}.instance_category: expected [instance, category] pairs of ints",
                           BAD_FIELD)
    mapping = {k: v for k, v in pairs}
    return GroundTruth(video_id, index, np.array(mask), mapping)
