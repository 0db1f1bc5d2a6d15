"""Hostile payloads are rejected before they cost memory, and reject counters stay bounded (issue 10).

- image headers (PNG IHDR, JPEG SOF) are checked against the declared shape
  and MAX_IMAGE_PIXELS before cv2.imdecode runs;
- raw arrays: declared shape x itemsize must match the bytes, before anything is allocated;
- zstd arrays: the frame's declared content size must be that many bytes, bounded, with nothing after it;
- frame indices lie in [0, 2^31), counts are >= 0; FrameGaps and SourceGaps
  do not count absurd gaps when a sender jumps far ahead;
- StreamCounters counts rejects by a fixed set of categories, whatever text a sender chooses.
"""
import json
import tracemalloc

import cv2
import msgpack
import numpy as np
import pytest

from common import codec
from common.codec import (BAD_ARRAY, BAD_IMAGE, INCONSISTENT, MALFORMED_MSGPACK, MAX_IMAGE_PIXELS, MAX_INDEX,
                          NON_FINITE, OUT_OF_RANGE, WRONG_SCHEMA, WRONG_VERSION, MessageError, pack_array,
                          unpack_array)
from common.messages import decode_frame, decode_ground_truth, encode_frame, encode_ground_truth
from common.streams import (HANDLER_ERROR, MAX_FRAME_GAP, RECENT_REJECTS, REJECT_REASONS, UNUSABLE_INPUT,
                            FrameGaps, SourceGaps, StreamCounters, reason_of)
from common.types import Frame, GroundTruth, Intrinsics, Segment, Sequence
from rws.testing.hostile import BIG, jpeg_claiming, png_bomb
from common.wire import (ClosedSequence, FeatureBatch, LabelsEvent, LabelTable, TrackUpdate, VideoEnd,
                         decode_features, decode_labels, decode_labels_event, decode_segments, decode_sequence,
                         decode_tracks, decode_video_end, encode_features, encode_labels, encode_labels_event,
                         encode_segments, encode_sequence, encode_tracks, encode_video_end, split_frame)



def repack(payload: bytes, **changes) -> bytes:
    m = msgpack.unpackb(payload, raw=False)
    m.update(changes)
    return msgpack.packb(m, use_bin_type=True)


def small_frame(codec_name="jpeg") -> Frame:
    rng = np.random.default_rng(0)
    return Frame("v", 3, 123, rng.integers(0, 255, (24, 32, 3), dtype=np.uint8),
                 rng.integers(0, 2000, (24, 32), dtype=np.uint16), Intrinsics(30, 30, 16, 12, 32, 24), "cam0")


@pytest.fixture
def no_imdecode(monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("cv2.imdecode was called on an image whose header should have been rejected")
    monkeypatch.setattr(codec.cv2, "imdecode", refuse)


def peak_allocation(fn) -> int:
    """Peak bytes traced by tracemalloc (numpy's buffers included) while ``fn`` runs and raises MessageError."""
    tracemalloc.start()
    try:
        with pytest.raises(MessageError):
            fn()
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


# ------------------------------------------------------------------ images

def test_a_629_byte_jpeg_claiming_20000x20000_is_rejected_before_decoding(no_imdecode):
    bomb = jpeg_claiming(BIG, BIG)
    assert len(bomb) < 1000                      # the was 629 bytes
    frame = encode_frame(small_frame(), "raw")
    # declared as big as the header says: too many pixels
    as_declared = repack(frame, color={"codec": "jpeg", "dtype": "uint8", "shape": [BIG, BIG, 3], "data": bomb})
    with pytest.raises(MessageError, match="larger than") as err:
        decode_frame(as_declared)
    assert err.value.reason == BAD_IMAGE
    # declared as a small frame: the header disagrees
    as_small = repack(frame, color={"codec": "jpeg", "dtype": "uint8", "shape": [24, 32, 3], "data": bomb})
    with pytest.raises(MessageError, match="header says") as err:
        decode_frame(as_small)
    assert err.value.reason == BAD_IMAGE
    assert peak_allocation(lambda: decode_frame(as_declared)) < 1_000_000


def test_a_png_bomb_is_rejected_before_decoding(no_imdecode):
    bomb = png_bomb(BIG, BIG)
    assert len(bomb) < 100_000                   # 20 MB of rows in a few kB, 400 MB claimed
    frame = encode_frame(small_frame(), "raw")
    depth_bomb = repack(frame, depth_mm={"codec": "png", "dtype": "uint8", "shape": [BIG, BIG], "data": bomb})
    with pytest.raises(MessageError, match="expected dtype uint16"):
        decode_frame(depth_bomb)
    as_declared = {"codec": "png", "dtype": "uint8", "shape": [BIG, BIG], "data": bomb}
    with pytest.raises(MessageError, match="larger than") as err:
        unpack_array(as_declared, "mask", expect_ndim=2)
    assert err.value.reason == BAD_IMAGE
    as_small = {"codec": "png", "dtype": "uint8", "shape": [24, 32], "data": bomb}
    with pytest.raises(MessageError, match="header says"):
        unpack_array(as_small, "mask")
    deep = {"codec": "png", "dtype": "uint16", "shape": [BIG, BIG], "data": png_bomb(BIG, BIG, rows=100, depth=16)}
    gt = repack(encode_ground_truth(GroundTruth("v", 0, np.zeros((24, 32), np.uint16), {1: 2})), instance_mask=deep)
    with pytest.raises(MessageError, match="larger than"):
        decode_ground_truth(gt)
    assert peak_allocation(lambda: unpack_array(as_declared, "mask")) < 1_000_000


def test_the_pixel_limit_is_the_documented_constant(no_imdecode):
    assert MAX_IMAGE_PIXELS == 4096 * 4096
    over = jpeg_claiming(4096, 4097)
    with pytest.raises(MessageError, match="larger than"):
        unpack_array({"codec": "jpeg", "dtype": "uint8", "shape": [4096, 4097, 3], "data": over})


@pytest.mark.parametrize("packed, match", [
    ({"codec": "png", "dtype": "uint8", "shape": [24, 32, 3], "data": b"GIF89a" + b"\0" * 40}, "not a PNG"),
    ({"codec": "jpeg", "dtype": "uint8", "shape": [24, 32, 3], "data": b"\x89PNG\r\n\x1a\n" + b"\0" * 40},
     "not a JPEG"),
    ({"codec": "jpeg", "dtype": "uint8", "shape": [24, 32, 3], "data": b"\xff\xd8\xff\xd9"}, "frame header"),
    ({"codec": "png", "dtype": "uint8", "shape": [0, 32], "data": png_bomb(0, 32, rows=0)}, "empty"),
])
def test_images_that_are_not_what_their_codec_says_are_rejected(no_imdecode, packed, match):
    with pytest.raises(MessageError, match=match) as err:
        unpack_array(packed)
    assert err.value.reason == BAD_IMAGE


def test_channels_and_bit_depth_are_read_from_the_header(no_imdecode):
    grey = pack_array(np.zeros((24, 32), np.uint16), "png")      # packed before imdecode is refused
    with pytest.raises(MessageError, match="header says"):
        unpack_array({**grey, "dtype": "uint8"})                 # 16-bit PNG declared as uint8
    with pytest.raises(MessageError, match="header says"):
        unpack_array({**grey, "shape": [24, 32, 3]})             # grey PNG declared as colour
    colour = jpeg_claiming(24, 32)
    with pytest.raises(MessageError, match="header says"):
        unpack_array({"codec": "jpeg", "dtype": "uint8", "shape": [24, 32], "data": colour})


def test_valid_images_decode_to_the_same_pixels_as_before():
    f = small_frame()
    for color_codec in ("jpeg", "png", "raw"):
        packed = pack_array(f.color, color_codec)
        reference = cv2.imdecode(np.frombuffer(packed["data"], np.uint8), cv2.IMREAD_UNCHANGED) \
            if color_codec != "raw" else cv2.cvtColor(f.color, cv2.COLOR_RGB2BGR)
        back = decode_frame(encode_frame(f, color_codec))
        assert np.array_equal(back.color, cv2.cvtColor(reference, cv2.COLOR_BGR2RGB))
        assert np.array_equal(back.depth_mm, f.depth_mm)
    grey = np.arange(24 * 32, dtype=np.uint8).reshape(24, 32)
    assert np.array_equal(unpack_array(pack_array(grey, "png")), grey)
    assert np.array_equal(unpack_array(pack_array(grey, "jpeg")),
                          cv2.imdecode(np.frombuffer(pack_array(grey, "jpeg")["data"], np.uint8),
                                       cv2.IMREAD_UNCHANGED))


def test_raw_arrays_are_bounded_by_their_bytes_before_allocating():
    huge = {"dtype": "float64", "shape": [2 ** 31 - 1, 2 ** 31 - 1], "data": b"\0" * 64}
    assert peak_allocation(lambda: unpack_array(huge)) < 1_000_000
    for shape in ([2 ** 31, 0], [2 ** 64 - 1, 0], [0] * 70, [True, 1], [-1, 4]):
        with pytest.raises(MessageError) as err:
            unpack_array({"dtype": "uint8", "shape": shape, "data": b""})
        assert err.value.reason == BAD_ARRAY
    with pytest.raises(MessageError) as err:
        unpack_array({"dtype": ["uint8"], "shape": [1], "data": b"\0"})     # an unhashable dtype
    assert err.value.reason == BAD_ARRAY
    view = unpack_array({"dtype": "uint16", "shape": [2, 3], "data": bytes(12)})
    assert view.shape == (2, 3) and view.dtype == np.uint16


def test_zstd_arrays_round_trip_and_frames_and_ground_truth_use_them():
    f = small_frame()
    for array in (f.depth_mm, np.arange(24, dtype=np.int64).reshape(2, 3, 4), np.zeros((0, 5), np.float32)):
        packed = pack_array(array, "zstd")
        assert packed["codec"] == "zstd"
        back = unpack_array(packed)
        assert back.dtype == array.dtype and np.array_equal(back, array)
    frame = msgpack.unpackb(encode_frame(f), raw=False)
    assert frame["depth_mm"]["codec"] == "zstd"
    assert np.array_equal(decode_frame(encode_frame(f)).depth_mm, f.depth_mm)
    assert np.array_equal(decode_frame(encode_frame(f, depth_codec="png")).depth_mm, f.depth_mm)   # older recordings
    truth = GroundTruth("v", 3, np.arange(24 * 32, dtype=np.uint16).reshape(24, 32) % 7, {1: 2})
    assert msgpack.unpackb(encode_ground_truth(truth), raw=False)["instance_mask"]["codec"] == "zstd"
    assert np.array_equal(decode_ground_truth(encode_ground_truth(truth)).instance_mask, truth.instance_mask)


def zstd_field(array: np.ndarray, **changes) -> dict:
    return {**pack_array(array, "zstd"), **changes}


def test_zstd_arrays_are_bounded_before_decompressing():
    import zstandard
    # 40 kB of zeros compress to a few bytes; declared as a 16 GB array, or frame and shape disagreeing
    zeros = np.zeros((100, 100), np.float32)
    assert peak_allocation(lambda: unpack_array(zstd_field(zeros, shape=[2 ** 16, 2 ** 16]))) < 1_000_000
    bomb = zstandard.ZstdCompressor(level=1).compress(bytes(2 ** 28))          # 256 MB of zeros in a few kB
    assert len(bomb) < 100_000
    assert peak_allocation(lambda: unpack_array({"codec": "zstd", "dtype": "uint8", "shape": [2 ** 28],
                                                 "data": bomb})) < 1_000_000
    too_small = {"codec": "zstd", "dtype": "uint8", "shape": [1000], "data": bomb}   # frame says 256 MB
    assert peak_allocation(lambda: unpack_array(too_small)) < 1_000_000
    unsized = zstandard.ZstdCompressor(level=1, write_content_size=False).compress(bytes(400))
    cases = [
        (zstd_field(zeros, shape=[2 ** 16, 2 ** 16]), "more than"),
        (zstd_field(zeros, shape=[100, 99]), "declares 40000 bytes"),
        ({"codec": "zstd", "dtype": "uint8", "shape": [400], "data": unsized}, "declares no size"),
        ({"codec": "zstd", "dtype": "uint8", "shape": [4], "data": b"not zstd"}, "not a zstd frame"),
        (zstd_field(zeros, data=pack_array(zeros, "zstd")["data"] + b"tail"), "does not decompress"),
        (zstd_field(zeros, data=pack_array(zeros, "zstd")["data"][:-2]), "does not decompress"),
    ]
    for packed, match in cases:
        with pytest.raises(MessageError, match=match) as err:
            unpack_array(packed, "depth")
        assert err.value.reason == BAD_ARRAY and "depth" in str(err.value)
    frame = repack(encode_frame(small_frame()), depth_mm=zstd_field(np.zeros((24, 32), np.uint16), shape=[24, 31]))
    with pytest.raises(MessageError, match="rws.frame.depth_mm"):
        decode_frame(frame)


# ------------------------------------------------------------------ indices and counts

def segment_payloads() -> dict[str, bytes]:
    f = small_frame()
    decoded, packed = split_frame(encode_frame(f, "raw"))
    segment = Segment("v", 3, (2, 2, 6, 6), np.ones((4, 4), bool))
    features = np.zeros((1, 8), np.float32)
    return {"frame": encode_frame(f, "raw"),
            "ground_truth": encode_ground_truth(GroundTruth("v", 3, np.zeros((24, 32), np.uint16), {1: 2})),
            "segments": encode_segments(decoded, packed, [segment]),
            "features": encode_features(FeatureBatch("cam0", "v", 3, 123, "hog", [segment], features)),
            "tracks": encode_tracks(TrackUpdate("cam0", "v", 3, ["v/0"], [], 1)),
            "video_end": encode_video_end(VideoEnd("cam0", "v", 3, 4))}


DECODERS = {"frame": decode_frame, "ground_truth": decode_ground_truth, "segments": decode_segments,
            "features": decode_features, "tracks": decode_tracks, "video_end": decode_video_end}
INDEX_FIELD = {"video_end": "last_index"}


@pytest.mark.parametrize("stream", sorted(DECODERS))
@pytest.mark.parametrize("index", [2 ** 63 - 1, 2 ** 64 - 1, MAX_INDEX, -1, -2 ** 63])
def test_frame_indices_outside_0_to_2_pow_31_are_rejected(stream, index):
    valid = segment_payloads()[stream]
    DECODERS[stream](valid)
    with pytest.raises(MessageError, match="index") as err:
        DECODERS[stream](repack(valid, **{INDEX_FIELD.get(stream, "index"): index}))
    assert err.value.reason == OUT_OF_RANGE


def test_the_largest_index_still_decodes():
    valid = segment_payloads()
    assert decode_frame(repack(valid["frame"], index=MAX_INDEX - 1)).index == MAX_INDEX - 1
    assert decode_video_end(repack(valid["video_end"], last_index=MAX_INDEX - 1)).last_index == MAX_INDEX - 1


def test_sequence_frame_indices_are_range_checked():
    segment = Segment("v", 3, (2, 2, 6, 6), np.ones((4, 4), bool))
    valid = encode_sequence(ClosedSequence("cam0", Sequence("v/0", "v", [segment]), np.zeros((1, 8), np.float32),
                                           "hog"))
    decode_sequence(valid)
    for index in (2 ** 63 - 1, -1, MAX_INDEX):
        bad = repack(valid, frame_index=pack_array(np.array([index], np.int64)))
        with pytest.raises(MessageError, match="frame_index") as err:
            decode_sequence(bad)
        assert err.value.reason == OUT_OF_RANGE


@pytest.mark.parametrize("field, value", [("n_frames", -1), ("n_frames", -2 ** 63), ("last_index", -1),
                                          ("n_frames", MAX_INDEX + 1)])
def test_video_end_with_a_negative_count_or_index_is_rejected(field, value):
    valid = segment_payloads()["video_end"]
    with pytest.raises(MessageError, match=field) as err:
        decode_video_end(repack(valid, **{field: value}))
    assert err.value.reason == OUT_OF_RANGE
    assert decode_video_end(repack(valid, n_frames=0)).n_frames == 0


def test_other_counts_must_not_be_negative():
    with pytest.raises(MessageError, match="open_tracks"):
        decode_tracks(repack(segment_payloads()["tracks"], open_tracks=-1))
    event = encode_labels_event(LabelsEvent(1, 2.0, 3, 2, [1, 2]))
    for change in ({"n_sequences": -1}, {"n_categories": -5}, {"category_sizes": [1, -2]}):
        with pytest.raises(MessageError):
            decode_labels_event(repack(event, **change))
    table = LabelTable(3, 10.0, 2, ["a", "b"], ["c0", "c1"], ["v", "w"], np.array([1, 0]), np.array([2, 1]),
                       np.array([1, 1, 0]), 2)
    decode_labels(encode_labels(table))
    negative = LabelTable(3, 10.0, 2, ["a", "b"], ["c0", "c1"], ["v", "w"], np.array([1, 0]), np.array([4, -1]),
                          np.array([1, 1, 0]), 2)
    with pytest.raises(MessageError, match="mask_counts") as err:
        decode_labels(encode_labels(negative))
    assert err.value.reason == OUT_OF_RANGE


def test_frame_gaps_do_not_count_a_far_jump_as_lost_frames():
    gaps = FrameGaps()
    assert [gaps.observe("v", i) for i in (0, 1, 4)] == [0, 0, 2]
    assert gaps.observe("v", MAX_INDEX - 1) == 0                 # a sender jumping 2^31 ahead
    assert gaps.missing == 2 and gaps.jumps == 1
    assert gaps.observe("v", MAX_INDEX + 5) == 0 and gaps.observe("v", 2 ** 63 - 1) == 0   # never valid: ignored
    assert gaps.observe("v", -3) == 0 and gaps.missing == 2
    assert gaps.observe("w", 0) == 0 and gaps.observe("w", MAX_FRAME_GAP + 1) == MAX_FRAME_GAP   # at the cap: counted
    assert gaps.missing == 2 + MAX_FRAME_GAP


def test_source_gaps_do_not_open_a_hole_per_number_on_a_far_jump():
    gaps = SourceGaps()
    gaps.observe("p", 0)
    gaps.observe("p", 2 ** 32)             # would be a set of 4 billion holes
    assert gaps.open_holes == 0 and gaps.jumps == 1
    gaps.observe("p", 2 ** 32 + 3)
    assert gaps.open_holes == 2 and json.dumps(gaps.state())


# ------------------------------------------------------------------ reject reasons

def test_each_rejection_has_a_category():
    valid = segment_payloads()["features"]
    m = msgpack.unpackb(valid, raw=False)
    cases = [(b"\xc1\xc1 not msgpack", MALFORMED_MSGPACK), (msgpack.packb([1, 2]), MALFORMED_MSGPACK),
             (repack(valid, schema="rws.other"), WRONG_SCHEMA), (repack(valid, version=99), WRONG_VERSION),
             (repack(valid, version=1.0), WRONG_VERSION),
             (repack(valid, features=pack_array(np.full((1, 8), np.nan, np.float32))), NON_FINITE),
             (repack(valid, masks=[pack_array(np.ones((3, 4), bool))]), INCONSISTENT),
             (repack(valid, boxes={**m["boxes"], "dtype": "complex128"}), BAD_ARRAY)]
    for payload, reason in cases:
        with pytest.raises(MessageError) as err:
            decode_features(payload)
        assert err.value.reason == reason, (err.value, reason)
    assert MessageError("anything").reason in REJECT_REASONS
    assert MessageError("x", "made-up reason").reason in REJECT_REASONS
    assert reason_of(ValueError("frame 3 of video 'x' came late")) == UNUSABLE_INPUT
    assert reason_of(KeyError("x")) == reason_of("TypeError: sender-chosen text") == HANDLER_ERROR


def test_a_thousand_sender_texts_make_a_bounded_number_of_reason_keys():
    counters = StreamCounters()
    valid = segment_payloads()["features"]
    rng = np.random.default_rng(0)
    for i in range(1000):
        text = "".join(chr(c) for c in rng.integers(33, 0x2FFF, 40)) + f" {i}" * 50
        for payload in (repack(valid, schema=text), repack(valid, version=text), repack(valid, camera_id=[text]),
                        repack(valid, boxes={"dtype": text, "shape": [1], "data": b""})):
            try:
                decode_features(payload)
            except MessageError as exc:
                counters.reject("features", exc)
            else:
                raise AssertionError("decoded a hostile payload")
        counters.reject("features", ValueError(text))
        counters.reject("features", f"RuntimeError: {text}")          # what the runtime passes for a crash
    status = counters.as_dict()
    reasons = status["rejected"]["features"]
    assert set(reasons) == {WRONG_SCHEMA, WRONG_VERSION, "bad field", BAD_ARRAY, UNUSABLE_INPUT, HANDLER_ERROR}, reasons
    assert sum(reasons.values()) == 6000 == counters.rejected_total()
    assert len(status["recent_rejects"]) == RECENT_REJECTS
    assert all(len(r) < 400 for r in status["recent_rejects"])
    assert msgpack.unpackb(msgpack.packb(status), raw=False) == status      # still fits a status reply
    # what `rws status` sums (rws.live._total): every per-stream value is an int or a dict of ints
    total = sum(v if isinstance(v, int) else sum(v.values()) for v in status["rejected"].values())
    assert total == 6000
