"""Our frame messages as ROS 2 camera messages: what `rws record --rosbag2` writes, decoded back by our ROS 2 input."""
import msgpack
import numpy as np
import pytest

from common.codec import MessageError
from common.messages import decode_frame, encode_frame
from common.types import Frame, Intrinsics
from services.recorder.ros2 import decode
from services.recorder.ros2.encode import BAD_FRAME, NOT_A_FRAME, BagCapture, frame_messages, ros_name

pytest.importorskip("rosbags")

INTRINSICS = Intrinsics(fx=60.0, fy=61.0, cx=23.5, cy=15.5, width=48, height=32)


def a_frame(index: int = 3, camera: str = "cam0") -> Frame:
    rng = np.random.default_rng(index)
    color = rng.integers(0, 256, size=(32, 48, 3), dtype=np.uint8)
    depth = rng.integers(400, 2000, size=(32, 48), dtype=np.uint16)
    return Frame(video_id="v", index=index, timestamp_ns=1_700_000_000_123_456_789 + index, color=color,
                 depth_mm=depth, camera_id=camera, intrinsics=INTRINSICS)


@pytest.mark.parametrize("depth_codec", ["zstd", "png", "raw"])
@pytest.mark.parametrize("codec", ["jpeg", "png", "raw"])
def test_a_frame_becomes_colour_depth_and_camera_info_with_the_same_pixels(codec, depth_codec):
    payload = encode_frame(a_frame(), color_codec=codec, depth_codec=depth_codec)
    want = decode_frame(payload)           # what the pipeline decodes (a JPEG's pixels, not the original)
    messages = {topic: (msgtype, stamp, raw) for topic, msgtype, stamp, raw in frame_messages(payload)}
    color_topic = "/cam0/color/image_raw" + ("" if codec == "raw" else "/compressed")
    # a PNG depth goes in byte for byte as image_transport's compressedDepth; any other as a raw 16UC1 Image
    depth_topic = "/cam0/aligned_depth_to_color/image_raw" + ("/compressedDepth" if depth_codec == "png" else "")
    assert set(messages) == {color_topic, depth_topic, "/cam0/color/camera_info"}
    msgtype, stamp, raw = messages[color_topic]
    assert stamp == 1_700_000_000_123_456_792
    message = decode.deserialize(raw, msgtype)
    assert (message.header.stamp.sec, message.header.stamp.nanosec) == (1_700_000_000, 123_456_792)
    assert np.array_equal(decode.decode_color(message, msgtype), want.color)
    msgtype, _, raw = messages[depth_topic]
    assert np.array_equal(decode.decode_depth(decode.deserialize(raw, msgtype), msgtype), want.depth_mm)
    msgtype, _, raw = messages["/cam0/color/camera_info"]
    info = decode.deserialize(raw, msgtype)
    assert list(info.k) == [60.0, 0, 23.5, 0, 61.0, 15.5, 0, 0, 1] and (info.width, info.height) == (48, 32)


def test_a_frame_without_depth_or_intrinsics_has_only_its_colour():
    frame = a_frame()
    frame.depth_mm, frame.intrinsics = None, None
    assert [t for t, *_ in frame_messages(encode_frame(frame))] == ["/cam0/color/image_raw/compressed"]


def test_camera_ids_become_ros_names():
    assert ros_name("desk-cam.1") == "desk_cam_1"
    assert ros_name("0cam") == "camera_0cam"
    assert ros_name("") == "camera"


def test_the_bag_counts_what_it_cannot_hold_and_reads_back(tmp_path):
    from services.recorder.datasets import open_dataset
    bag = BagCapture(tmp_path / "bag")
    payloads = [encode_frame(a_frame(i)) for i in range(3)]
    for i, payload in enumerate(payloads):
        bag.write("rws/cam0/frame", payload, 1_000 + i)
    bag.write("rws/cam0/sequences", b"\x81\xa6schema\xabrws.segment", 2_000)   # another schema
    bad = msgpack.unpackb(payloads[0], raw=False)
    bad["index"] = -1
    bag.write("rws/cam0/frame", msgpack.packb(bad), 2_001)                         # a frame out of range
    bag.close()
    assert bag.skipped == {NOT_A_FRAME: 1, BAD_FRAME: 1}
    got = [frame for frame, _ in open_dataset("rosbag2", str(tmp_path / "bag")).iter_frames()]
    assert [f.timestamp_ns for f in got] == [a_frame(i).timestamp_ns for i in range(3)]
    for g, payload in zip(got, payloads):
        assert np.array_equal(g.color, decode_frame(payload).color)


def test_a_frame_from_before_1970_is_refused():
    frame = a_frame()
    frame.timestamp_ns = -5
    with pytest.raises(MessageError, match="before 1970"):
        frame_messages(encode_frame(frame))
