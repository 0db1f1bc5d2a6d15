"""Malformed payloads on every input key of every service: each stays up, counts the rejects, keeps working."""
import msgpack
import numpy as np

from common.codec import pack_array
from common.messages import encode_frame
from common.types import Frame, Intrinsics, Segment, Sequence
from common.wire import (FeatureBatch, ModelVersion, ClosedSequence, TrackUpdate, TripletBatch, VideoEnd,
                         encode_features, encode_model, encode_segments, encode_sequence, encode_tracks,
                         encode_triplets, encode_video_end, split_frame)
from rws.testing.live import Pipeline, wait_until
from test_live_pipeline import SERVICES, labels, start_services, tiny_recording

NOT_MSGPACK = b"\xc1\xc1 definitely not msgpack"


def changed(payload: bytes, **fields) -> bytes:
    m = msgpack.unpackb(payload, raw=False)
    m.update(fields)
    return msgpack.packb(m, use_bin_type=True)


def valid_payloads() -> dict[str, bytes]:
    rng = np.random.default_rng(0)
    frame = Frame("bad-video", 0, 0, rng.integers(0, 255, (24, 32, 3), dtype=np.uint8),
                  np.full((24, 32), 800, np.uint16), Intrinsics(30, 30, 16, 12, 32, 24), "cam0")
    decoded, packed = split_frame(encode_frame(frame, "raw"))
    segment = Segment("bad-video", 0, (2, 2, 6, 6), np.ones((4, 4), bool))
    features = rng.normal(size=(1, 8)).astype(np.float32)
    rows = np.array([[0, 0]])
    state = {"first.weight": np.zeros((4, 8)), "first.bias": np.zeros(4), "second.weight": np.zeros((2, 4)),
             "second.bias": np.zeros(2), "mean": np.zeros(8), "scale": np.array(1.0)}
    return {
        "frame": encode_frame(frame, "raw"),
        "segments": encode_segments(decoded, packed, [segment]),
        "features": encode_features(FeatureBatch("cam0", "bad-video", 0, 0, "hog-color", [segment], features)),
        "video_end": encode_video_end(VideoEnd("cam0", "bad-video", 0, 1)),
        "sequences": encode_sequence(ClosedSequence("cam0", Sequence("bad-video/0", "bad-video", [segment]),
                                                     features, "hog-color")),
        "triplets": encode_triplets(TripletBatch("bad", 0, 1, ["bad-video/0"], rows, rows, rows,
                                                 np.ones(1, np.float32))),
        "model": encode_model(ModelVersion(99, 8, 4, 2, {k: v.astype(np.float32) for k, v in state.items()},
                                           1, 1, 0.0, 0.0)),
        "tracks": encode_tracks(TrackUpdate("cam0", "bad-video", 0, [], [], 0)),
    }


def malformed(stream: str, valid: bytes) -> list[bytes]:
    """Bad msgpack, a wrong schema version, wrong array shapes and NaN values, as the stream allows."""
    out = [NOT_MSGPACK, changed(valid, version=99)]
    m = msgpack.unpackb(valid, raw=False)
    if stream == "frame":
        out.append(changed(valid, color={**m["color"], "shape": [24, 31, 3]}))
    if stream in ("segments", "features", "sequences"):
        out.append(changed(valid, masks=[pack_array(np.ones((3, 4), bool))]))       # mask does not fit its box
    if stream in ("features", "sequences"):
        nan = np.full((1, 8), np.nan, np.float32)
        out += [changed(valid, features=pack_array(nan)), changed(valid, features=pack_array(np.zeros((2, 8), np.float32)))]
    if stream == "triplets":
        out += [changed(valid, anchor=pack_array(np.zeros((1, 3), np.int64))),
                changed(valid, confidence=pack_array(np.array([np.nan], np.float32)))]
    if stream == "model":
        weights = np.full((4, 8), np.nan, np.float32)
        out += [changed(valid, state={**m["state"], "first.weight": pack_array(weights)}),
                changed(valid, state={**m["state"], "first.weight": pack_array(np.zeros((5, 8), np.float32))})]
    return out


# the input keys of each service, with the name the service counts them under
INPUTS = {"segmenter": [("frame", "frames")], "featurizer": [("segments", "segments")],
          "tracker": [("features", "features"), ("video_end", "video_end")],
          "grapher": [("sequences", "sequences"), ("model", "model")],
          "trainer": [("sequences", "sequences"), ("triplets", "triplets")]}


def key_of(p: Pipeline, stream: str) -> str:
    per_camera = {"frame": p.keys.frame, "segments": p.keys.segments, "features": p.keys.features,
                  "video_end": p.keys.video_end, "sequences": p.keys.sequences, "tracks": p.keys.tracks}
    return per_camera[stream]("cam0") if stream in per_camera else getattr(p.keys, stream)


def rejected(status: dict, stream: str) -> int:
    return sum(status.get("rejected", {}).get(stream, {}).values())


def test_malformed_payloads_are_counted_and_every_service_keeps_working(pipeline, tmp_path):
    start_services(pipeline)
    valid = valid_payloads()
    sent = {stream: malformed(stream, valid[stream]) for stream in valid}
    for stream in ("frame", "segments", "features", "video_end", "sequences", "triplets", "model"):
        for payload in sent[stream]:
            pipeline.session.put(key_of(pipeline, stream), payload)

    def all_counted():
        status = pipeline.status()
        return all(rejected(status.get(service, {}), counted) >= len(sent[stream])
                   for service, inputs in INPUTS.items() for stream, counted in inputs)
    wait_until(all_counted, 120, "every service to count every malformed payload")
    assert set(SERVICES) <= pipeline.alive() and pipeline.processes.exited() == []
    status = pipeline.status()
    reasons = " ".join(r for st in status.values() for stream in st["rejected"].values() for r in stream)
    for expected in ("malformed msgpack", "wrong version", "non-finite values", "inconsistent fields"):
        assert expected in reasons, reasons       # counted by category (common.codec.REASONS) ...
    recent = " ".join(r for st in status.values() for r in st["recent_rejects"])
    assert "does not match box" in recent, recent  # ... the last few full messages kept beside the counts

    # the recorder takes track updates (its pacing); malformed ones must not stop the stream
    recording = tiny_recording(tmp_path / "tiny.mcap", scenes=4)
    pipeline.start("recorder", "--recording", recording, "--rate", "max", "--window", "1")

    def recorder_rejected_tracks():
        for payload in sent["tracks"]:
            pipeline.session.put(key_of(pipeline, "tracks"), payload)
        st = pipeline.status().get("recorder")
        return st is not None and rejected(st, "tracks") > 0
    wait_until(recorder_rejected_tracks, 120, "the recorder to count malformed track updates", every=1.0)
    wait_until(lambda: "recorder" in dict(pipeline.processes.exited()), 240, "the recording to be streamed")
    assert dict(pipeline.processes.exited())["recorder"] == 0
    # valid data still flows all the way to labels
    wait_until(lambda: (t := labels(pipeline)) is not None and len(t) > 0 and t, 240, "labels after the bad input")
    assert set(SERVICES) <= pipeline.alive()
