"""ROS 2 input end to end: a live publisher on rmw_zenoh keys into the recorder process, and `rws eval` of a bag.

Real processes and a real router on loopback TCP (rws.testing.live); messages encoded by the rosbags library.
"""
import json
import os
import subprocess
import sys
import time

import numpy as np
import zenoh

from common.keys import ros2_type_chunk
from common.messages import decode_frame
from rws.testing import ros2 as msgs
from rws.testing.live import wait_until
from services.recorder.ros2 import decode

DOMAIN = 7
SIZE = (48, 64)     # height, width


def colour_of(k: int) -> np.ndarray:
    rgb = np.zeros((*SIZE, 3), np.uint8)
    rgb[..., 0] = k * 10
    rgb[:, k:k + 5, 1] = 255
    return rgb


def rmw_key(topic: str, msgtype: str) -> str:
    """The key rmw_zenoh publishes ``topic`` on, with the type hash as the library computes it."""
    return f"{DOMAIN}/{topic.lstrip('/')}/{ros2_type_chunk(msgtype)}/{decode.typestore().hash_rihs01(msgtype)}"


def test_a_live_ros2_camera_over_rmw_zenoh_keys_is_paired_and_streamed(pipeline):
    p = pipeline
    received = []
    frames_sub = p.session.declare_subscriber(p.keys.frame("*"), lambda s: received.append(
        decode_frame(s.payload.to_bytes())))
    p.start("recorder", "--ros2", "--color-topic", msgs.COLOR_TOPIC, "--depth-topic", msgs.DEPTH_TOPIC,
            "--camera-info-topic", msgs.INFO_TOPIC, "--domain-id", str(DOMAIN), "--slop", "0.01",
            "--camera", "robot1")
    p.wait_alive("recorder")
    def publisher(key):   # reliable and blocking, as rmw_zenoh's default QoS: a loaded machine drops nothing
        return p.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK,
                                           reliability=zenoh.Reliability.RELIABLE)
    color = publisher(rmw_key(msgs.COLOR_TOPIC, decode.IMAGE))
    depth = publisher(rmw_key(msgs.DEPTH_TOPIC, decode.IMAGE))
    info = publisher(rmw_key(msgs.INFO_TOPIC, decode.CAMERA_INFO))
    # a publisher on another domain is not heard
    other = publisher(rmw_key(msgs.COLOR_TOPIC, decode.IMAGE).replace(f"{DOMAIN}/", "8/", 1))
    wait_until(lambda: color.matching_status.matching and depth.matching_status.matching
               and info.matching_status.matching, 30, "the recorder's ROS 2 subscriptions")
    intrinsics = msgs.default_intrinsics(SIZE[1], SIZE[0])
    stamps = {}
    for k in range(20):               # colour at 30 Hz, depth at 15 Hz (every other colour, 2 ms late)
        stamp = time.time_ns()
        stamps[k] = stamp
        info.put(msgs.cdr(msgs.camera_info_message(intrinsics, stamp)))
        raw = msgs.cdr(msgs.color_image(colour_of(k), stamp))
        color.put(raw[:len(raw) // 2] if k == 4 else raw)        # colour 4 arrives truncated
        other.put(raw)
        if k % 2 == 0:
            time.sleep(0.002)
            depth.put(msgs.cdr(msgs.image_message(np.full(SIZE, 1000 + k, np.uint16), "16UC1", stamp + 2_000_000)))
        time.sleep(1 / 30)
    expected = [0, 2, 6, 8, 10, 12, 14, 16, 18]
    wait_until(lambda: len(received) >= len(expected), 30, "the paired frames")
    status = p.status()["recorder"]["info"]["ros2_skipped"]
    p.processes.stop("recorder")
    frames_sub.undeclare()
    assert [f.index for f in received] == expected
    for f in received:
        assert f.camera_id == "robot1" and f.timestamp_ns == stamps[f.index]
        assert np.array_equal(f.color, colour_of(f.index))                    # raw on the wire: exact pixels
        assert f.depth_mm.dtype == np.uint16 and np.all(f.depth_mm == 1000 + f.index)   # its own depth, never mixed
        assert f.intrinsics == intrinsics
    # odd colours have no depth within 10 ms; depth 4 lost its colour to the truncation
    assert status[decode.MALFORMED_CDR] == 1 and status[decode.UNMATCHED_DEPTH] == 1
    assert status[decode.UNMATCHED_COLOR] >= 9
    with open(os.path.join(p.processes.log_dir, "recorder.log")) as fh:
        log = fh.read()
    assert f"{decode.MALFORMED_CDR}: {msgs.COLOR_TOPIC} #4" in log


def test_zenoh_bridge_ros2dds_keys_are_the_topic_names(pipeline):
    p = pipeline
    received = []
    frames_sub = p.session.declare_subscriber(p.keys.frame("*"), lambda s: received.append(
        decode_frame(s.payload.to_bytes())))
    p.start("recorder", "--ros2", "--ros2-keys", "bridge", "--color-topic", msgs.COMPRESSED_TOPIC,
            "--depth-topic", msgs.DEPTH_TOPIC, "--camera-info-topic", msgs.INFO_TOPIC)
    p.wait_alive("recorder")
    pubs = {t: p.session.declare_publisher(t.lstrip("/"), congestion_control=zenoh.CongestionControl.BLOCK,
                                           reliability=zenoh.Reliability.RELIABLE)
            for t in (msgs.COMPRESSED_TOPIC, msgs.DEPTH_TOPIC, msgs.INFO_TOPIC)}
    wait_until(lambda: all(x.matching_status.matching for x in pubs.values()), 30, "the recorder's subscriptions")
    intrinsics = msgs.default_intrinsics(SIZE[1], SIZE[0])
    # Zenoh keeps the order within a key, not across keys, and a frame paired before any CameraInfo is dropped by
    # design (test_missing_camera_info_is_named_counted_and_the_next_frame_read): under load the first depth and
    # colour could overtake the first camera_info, so one goes ahead of the frames, with time to arrive
    pubs[msgs.INFO_TOPIC].put(msgs.cdr(msgs.camera_info_message(intrinsics, time.time_ns())))
    time.sleep(1.0)
    for k in range(4):                # CompressedImage jpeg on .../compressed, depth with the very same stamp
        stamp = time.time_ns()
        pubs[msgs.INFO_TOPIC].put(msgs.cdr(msgs.camera_info_message(intrinsics, stamp)))
        pubs[msgs.COMPRESSED_TOPIC].put(msgs.cdr(msgs.compressed_message(colour_of(k), stamp)))
        pubs[msgs.DEPTH_TOPIC].put(msgs.cdr(msgs.image_message(np.full(SIZE, 500 + k, np.uint16), "16UC1", stamp)))
        time.sleep(0.05)
    wait_until(lambda: len(received) >= 4, 30, "the paired frames")
    p.processes.stop("recorder")
    frames_sub.undeclare()
    assert [f.index for f in received] == [0, 1, 2, 3]
    for f in received:
        assert np.all(f.depth_mm == 500 + f.index) and np.abs(f.color.astype(int) - colour_of(f.index)).mean() < 8


def test_the_recorder_streams_a_rosbag2_bag_of_real_core50_frames_frame_for_frame(pipeline, tmp_path, core50_sample):
    from common.recording import iter_recording
    from services.recorder.datasets import open_dataset
    p = pipeline
    frames = [f for f, _ in open_dataset("core50", core50_sample).iter_frames()]
    for i, f in enumerate(frames):
        f.timestamp_ns = 1_700_000_000_000_000_000 + i * 50_000_000
    bag = str(tmp_path / "core50-bag")
    msgs.write_bag(bag, frames, storage="sqlite3")
    capture = str(tmp_path / "capture.mcap")
    p.start("record", capture, "--key", f"{p.keys.namespace}/*/frame", service="record")
    p.wait_alive("record")
    p.start("recorder", "--rosbag2", bag, "--color-topic", msgs.COLOR_TOPIC, "--rate", "50",
            "--lossless")   # every frame is compared, and a loaded machine would drop some of a lossy stream
    wait_until(lambda: "recorder" in dict(p.processes.exited()), 240, "the bag's stream to end")
    assert dict(p.processes.exited())["recorder"] == 0, f"recorder failed; logs in {p.processes.log_dir}"
    p.processes.stop("record")
    captured = [f for f, _ in iter_recording(capture, with_ground_truth=False)]
    assert [(f.video_id, f.index, f.timestamp_ns) for f in captured] == [
        ("core50-bag", i, f.timestamp_ns) for i, f in enumerate(frames)]
    for got, want in zip(captured, frames):
        assert np.array_equal(got.color, want.color)
        assert np.array_equal(got.depth_mm, msgs.synthetic_depth((128, 128), want.index))
        assert got.intrinsics == msgs.default_intrinsics(128, 128)


def test_rws_eval_reads_a_rosbag2_recording_end_to_end(tmp_path):
    """A small synthetic recording (real depth, a moving camera, so tracks form) written as a rosbag2 MCAP bag."""
    from common.recording import iter_recording
    from rws.evaluate import collect_masks
    from rws.experiment import dataset_source
    from services.featurizer.extractors import make_extractor
    from services.recorder.synth import generate, preset_config
    recording = str(tmp_path / "tabletop.mcap")
    generate(preset_config("tabletop", seed=1, n_categories=3, instances_per_category=2, n_scenes=1,
                           frames_per_video=16, sensor="ideal"), recording, progress=False)
    frames = [f for f, _ in iter_recording(recording, with_ground_truth=False)]
    bag = str(tmp_path / "bag")
    msgs.write_bag(bag, frames, storage="mcap")
    # what rws eval's auto segmentation builds from the bag: one video, several tracked objects
    source = dataset_source("rosbag2", bag)
    masks = collect_masks(source.open_frames(), "auto", make_extractor("hog-color"), min_sequence_length=4)
    assert len(masks.video_ids) == 1 and len(masks.sequence_ids) >= 2 and source.read_summary() == {}
    out = tmp_path / "results.json"
    done = subprocess.run([sys.executable, "-m", "rws.cli", "eval", "--dataset", "rosbag2", bag, "--seg", "auto",
                           "--seeds", "1", "--categories", "2", "--extractor", "hog-color", "--no-cache", "--quiet",
                           "--min-sequence-length", "4", "--json", str(out)],
                          capture_output=True, text=True, timeout=1800, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert done.returncode == 0, done.stderr[-3000:]
    results = json.loads(out.read_text())
    auto = results["modes"]["auto"]
    assert results["recording"] == f"rosbag2:{bag}"
    assert auto["n_videos"] == 1 and auto["n_sequences"] >= 2 and auto["n_masks"] > 0
    # nothing to score against, so no scores: the default method's categories are the answer
    assert auto["methods"] == {} and auto["n_scored"] == 0
    found = auto["default_labels"]
    assert sum(found["sizes"]) == auto["n_masks"] and len(found["sizes"]) == 2
    assert len(found["sequences"]) == auto["n_sequences"] and set(found["sequences"].values()) <= {0, 1}
    assert "no ground truth to score against" in done.stdout or "--quiet" in " ".join(done.args)
