"""Round trips and rejections of the live pipeline's message schemas (common.wire)."""
import msgpack
import numpy as np
import pytest

from common.codec import MessageError, pack_array
from common.keys import Keys
from common.messages import encode_frame
from common.types import Frame, Intrinsics, Segment, Sequence
from common.wire import (FeatureBatch, LabelTable, ModelVersion, ClosedSequence, TrackUpdate, TripletBatch, VideoEnd,
                         append_trace, decode_features, decode_labels, decode_model, decode_segments, decode_sequence,
                         decode_tracks, decode_triplets, decode_video_end, encode_features, encode_labels, encode_model,
                         encode_segments, encode_sequence, encode_tracks, encode_triplets, encode_video_end, read_trace,
                         split_frame)


def segments(video="v", frame=3):
    return [Segment(video, frame, (2, 3, 6, 5), np.array([[1, 1, 0, 1], [0, 1, 1, 1]], bool)),
            Segment(video, frame, (0, 0, 1, 1), np.ones((1, 1), bool))]


def frame():
    rng = np.random.default_rng(0)
    return Frame("v", 3, 123, rng.integers(0, 255, (8, 10, 3), dtype=np.uint8),
                 rng.integers(0, 2000, (8, 10), dtype=np.uint16), Intrinsics(5, 5, 5, 4, 10, 8), "cam1")


def features(n, d=6, seed=0):
    return np.random.default_rng(seed).normal(size=(n, d)).astype(np.float32)


def repack(payload: bytes, **changes) -> bytes:
    m = msgpack.unpackb(payload, raw=False)
    m.update(changes)
    return msgpack.packb(m, use_bin_type=True)


def test_segments_carry_the_frame_colour_unchanged():
    f = frame()
    decoded, packed = split_frame(encode_frame(f, "raw"))
    message = decode_segments(encode_segments(decoded, packed, segments()))
    assert np.array_equal(message.color, f.color)
    assert (message.camera_id, message.video_id, message.index) == ("cam1", "v", 3)
    assert [s.box for s in message.segments] == [s.box for s in segments()]
    assert all(np.array_equal(a.mask, b.mask) for a, b in zip(message.segments, segments()))


def test_segments_outside_the_image_are_rejected():
    f = frame()
    decoded, packed = split_frame(encode_frame(f, "raw"))
    big = [Segment("v", 3, (0, 0, 20, 2), np.ones((2, 20), bool))]
    with pytest.raises(MessageError, match="leaves"):
        decode_segments(encode_segments(decoded, packed, big))


def test_segments_carry_their_depth_shape_columns_checked():
    f = frame()
    decoded, packed = split_frame(encode_frame(f, "raw"))
    assert decode_segments(encode_segments(decoded, packed, segments())).shape is None     # none sent
    shape = np.zeros((2, 12), np.float32)
    shape[0] = [1, -3, -4, -5] + [0.125] * 8
    message = decode_segments(encode_segments(decoded, packed, segments(), shape))
    np.testing.assert_array_equal(message.shape, shape)
    for bad, match in ((shape[:, :11], "12 columns"), (shape[:1], "12 columns"),
                       (np.where(np.arange(12) == 3, np.nan, shape).astype(np.float32), "NaN"),
                       (np.where(np.arange(12) == 0, 2.0, shape).astype(np.float32), "0 or 1")):
        with pytest.raises(MessageError, match=match):
            decode_segments(encode_segments(decoded, packed, segments(), bad))


def test_feature_batch_round_trip_and_nan_rejection():
    batch = FeatureBatch("cam0", "v", 3, 99, "hog-color", segments(), features(2))
    back = decode_features(encode_features(batch))
    assert np.array_equal(back.features, batch.features) and back.extractor == "hog-color"
    bad = batch.features.copy()
    bad[1, 2] = np.nan
    with pytest.raises(MessageError, match="NaN"):
        decode_features(encode_features(FeatureBatch("cam0", "v", 3, 99, "x", segments(), bad)))
    with pytest.raises(MessageError, match="one row per mask"):
        decode_features(encode_features(FeatureBatch("cam0", "v", 3, 99, "x", segments(), features(3))))


def test_empty_feature_batch_is_valid():
    back = decode_features(encode_features(FeatureBatch("cam0", "v", 0, 0, "x", [], np.zeros((0, 6), np.float32))))
    assert back.segments == [] and back.features.shape == (0, 6)


def test_sequence_round_trip_keeps_frame_indices():
    segs = [Segment("v", i, (0, 0, 2, 2), np.ones((2, 2), bool)) for i in (4, 5, 7)]
    message = ClosedSequence("cam0", Sequence("v/0", "v", segs), features(3), "hog-color")
    back = decode_sequence(encode_sequence(message))
    assert back.sequence.sequence_id == "v/0" and [s.frame_index for s in back.sequence.segments] == [4, 5, 7]
    assert np.array_equal(back.features, message.features)


def test_mask_shape_must_match_its_box():
    payload = encode_sequence(ClosedSequence("cam0", Sequence("v/0", "v", [
        Segment("v", 1, (0, 0, 2, 2), np.ones((2, 2), bool))]), features(1), "x"))
    with pytest.raises(MessageError, match="does not match box"):
        decode_sequence(repack(payload, masks=[pack_array(np.ones((3, 2), bool))]))


def test_triplets_round_trip_and_index_checks():
    rows = np.array([[0, 1], [1, 0]])
    batch = TripletBatch("b-1", 7, 5, ["a", "b"], rows, rows[::-1], rows, np.array([0.5, 1.0], np.float32))
    back = decode_triplets(encode_triplets(batch))
    assert back.batch_id == "b-1" and np.array_equal(back.positive, rows[::-1])
    with pytest.raises(MessageError, match="outside"):
        decode_triplets(encode_triplets(TripletBatch("b", 0, 1, ["a"], rows, rows, rows, np.ones(2, np.float32))))
    with pytest.raises(MessageError, match=r"\[0, 1\]"):
        decode_triplets(encode_triplets(TripletBatch("b", 0, 2, ["a", "b"], rows, rows, rows,
                                                     np.array([0.5, 2.0], np.float32))))


def test_model_shapes_are_checked():
    rng = np.random.default_rng(0)
    state = {"first.weight": rng.normal(size=(8, 4)), "first.bias": np.zeros(8), "second.weight": rng.normal(size=(3, 8)),
             "second.bias": np.zeros(3), "mean": np.zeros(4), "scale": np.array(1.0)}
    model = ModelVersion(2, 4, 8, 3, {k: v.astype(np.float32) for k, v in state.items()}, 1, 10, 0.5, 1.0)
    back = decode_model(encode_model(model))
    assert back.version == 2 and np.allclose(back.state["first.weight"], state["first.weight"])
    wrong = ModelVersion(2, 5, 8, 3, model.state, 1, 10, 0.5, 1.0)
    with pytest.raises(MessageError, match="shape"):
        decode_model(encode_model(wrong))


def test_labels_select_and_round_trip():
    table = LabelTable(3, 10.0, 2, ["a", "b", "c"], ["c0", "c1", "c0"], ["v", "w", "v"], np.array([1, 0, 1]),
                       np.array([2, 1, 3]), np.array([1, 1, 0, 1, 1, 0]), 3)
    back = decode_labels(encode_labels(table.select(np.array([0, 2]), with_masks=True)))
    assert back.sequence_ids == ["a", "c"] and list(back.mask_labels) == [1, 1, 1, 1, 0]
    assert back.n_total == 3 and back.model_version == 3


def test_labels_travel_in_the_narrowest_integer_type_and_old_int64_tables_still_decode():
    import msgpack
    from common.codec import pack_array
    many = LabelTable(1, 0.0, 5, [f"s{i}" for i in range(1000)], ["c"] * 1000, ["v"] * 1000,
                      np.arange(1000) % 5, np.full(1000, 3), np.arange(3000) % 5, 1000)
    payload = encode_labels(many)
    fields = msgpack.unpackb(payload, raw=False)
    assert [fields[k]["dtype"] for k in ("labels", "mask_counts", "mask_labels")] == ["int8"] * 3
    back = decode_labels(payload)
    assert back.labels.dtype == back.mask_labels.dtype == back.mask_counts.dtype == np.int64
    assert np.array_equal(back.labels, many.labels) and np.array_equal(back.mask_labels, many.mask_labels)
    wide = LabelTable(1, 0.0, 2, ["a", "b"], ["c", "c"], ["v", "v"], np.array([-1, 300]), np.array([70000, 1]),
                      None, 2)
    fields = msgpack.unpackb(encode_labels(wide), raw=False)
    assert fields["labels"]["dtype"] == "int16" and fields["mask_counts"]["dtype"] == "int32"
    assert list(decode_labels(encode_labels(wide)).labels) == [-1, 300]
    # a table as senders before this change wrote it (int64 everywhere) decodes to the same values
    old = {**fields, **{k: pack_array(np.asarray(v, dtype=np.int64)) for k, v in
                        (("labels", wide.labels), ("mask_counts", wide.mask_counts))}}
    assert list(decode_labels(msgpack.packb(old, use_bin_type=True)).mask_counts) == [70000, 1]
    floats = {**fields, "labels": pack_array(np.array([0.0, 1.0]))}
    with pytest.raises(MessageError, match="labels: expected signed integers"):
        decode_labels(msgpack.packb(floats, use_bin_type=True))


def test_small_messages_and_traces():
    assert decode_video_end(encode_video_end(VideoEnd("cam0", "v", 9, 10))).last_index == 9
    update = TrackUpdate("cam0", "v", 2, ["v/0", ""], ["v/1"], 1)
    assert decode_tracks(encode_tracks(update)) == update
    trace = append_trace(append_trace(None, "recorder", 1, 1, 1), "segmenter", 2, 3, 4)
    assert read_trace(trace) == [["recorder", 1, 1, 1], ["segmenter", 2, 3, 4]]
    assert read_trace(b"\xc1 not msgpack") == []


@pytest.mark.parametrize("payload, match", [
    (b"\xc1\xc1", "not valid msgpack"),
    (msgpack.packb({"schema": "rws.sequence", "version": 99}), "version"),
    (msgpack.packb({"schema": "rws.frame", "version": 1}), "expected schema"),
])
def test_envelope_errors_name_the_problem(payload, match):
    with pytest.raises(MessageError, match=match):
        decode_sequence(payload)


def test_keys_table():
    keys = Keys("lab/rws")
    assert keys.frame("cam0") == "lab/rws/cam0/frame" and keys.frame() == "lab/rws/*/frame"
    assert keys.health("grapher", "h-1") == "lab/rws/@health/grapher/h-1"
    assert keys.camera_of("lab/rws/cam2/sequences") == "cam2"
    with pytest.raises(ValueError, match="key expression"):
        keys.frame("cam/0")
    with pytest.raises(ValueError):
        Keys("bad*ns")


def test_labels_selector_keeps_category_zero_and_drops_unset_filters():
    from rws.live import labels_selector
    keys = Keys("rws")
    assert labels_selector(keys, "cam0", category=0) == "rws/labels/cam0?category=0"
    assert labels_selector(keys, masks=True, video=None, category=False) == "rws/labels?masks=true"
    assert labels_selector(keys) == "rws/labels"
