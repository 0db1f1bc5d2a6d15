"""A data set folder streamed over Zenoh like a camera: the recorder reads the published layout, `rws record` captures it.

Real processes and a real router on loopback TCP (see live_harness).
"""
import numpy as np

from common.recording import iter_recording
from services.recorder.datasets import open_dataset
from rws.testing import datasets as dataset_fixtures
from rws.testing.live import Pipeline, wait_until


def stream_and_capture(p: Pipeline, capture: str, *recorder_arguments: str) -> list:
    p.start("record", capture, "--key", f"{p.keys.namespace}/*/frame", service="record")
    p.wait_alive("record")
    # --lossless: the test counts every frame, and a loaded machine would drop some of a lossy stream
    p.start("recorder", *recorder_arguments, "--rate", "50", "--lossless")
    wait_until(lambda: "recorder" in dict(p.processes.exited()), 240, "the data set stream to end")
    assert dict(p.processes.exited())["recorder"] == 0, f"recorder failed; logs in {p.processes.log_dir}"
    p.processes.stop("record")
    return [frame for frame, _ in iter_recording(capture, with_ground_truth=False)]


def test_the_real_core50_sample_streams_frame_for_frame(pipeline, tmp_path, core50_sample):
    captured = stream_and_capture(pipeline, str(tmp_path / "core50.mcap"),
                                  "--dataset", "core50", "--root", core50_sample)
    expected = [frame for frame, _ in open_dataset("core50", core50_sample).iter_frames()]
    assert len(expected) == 90
    assert [(f.video_id, f.index) for f in captured] == [(f.video_id, f.index) for f in expected]
    for got, want in zip(captured, expected):
        assert np.array_equal(got.color, want.color)
        assert got.depth_mm is None     # this release of CORe50 has no depth


def test_a_folder_with_depth_and_intrinsics_streams_with_its_stride(pipeline, tmp_path):
    root = dataset_fixtures.write_folder(str(tmp_path / "folder"), frames=(0, 10, 20, 30))
    with open(f"{root}/intrinsics.json", "w") as fh:
        fh.write('{"fx": 50, "fy": 50, "cx": 24, "cy": 16, "width": 48, "height": 32}')
    captured = stream_and_capture(pipeline, str(tmp_path / "folder.mcap"),
                                  "--dataset", "folder", "--root", root, "--stride", "2", "--camera", "desk-cam")
    expected = [frame for frame, _ in open_dataset("folder", root, stride=2).iter_frames()]
    # two videos of four frames, every second one kept
    assert len(expected) == 4 and len(captured) == 4
    assert {f.camera_id for f in captured} == {"desk-cam"}
    assert [(f.video_id, f.index) for f in captured] == [(f.video_id, f.index) for f in expected]
    for got, want in zip(captured, expected):
        assert np.array_equal(got.color, want.color)
        assert got.depth_mm.dtype == np.uint16 and np.array_equal(got.depth_mm, want.depth_mm)
        assert got.intrinsics == want.intrinsics and got.intrinsics.fx == 50


def test_rws_record_writes_a_rosbag2_bag_that_reads_back_frame_for_frame(pipeline, tmp_path):
    """`rws record --rosbag2`: the recorded stream as ROS 2 camera messages in a bag that rosbags reads, and
    that `rws eval --dataset rosbag2` reads back as the same pixels, depth and intrinsics."""
    from rosbags.rosbag2 import Reader

    root = dataset_fixtures.write_folder(str(tmp_path / "folder"), frames=(0, 10, 20))
    with open(f"{root}/intrinsics.json", "w") as fh:
        fh.write('{"fx": 50, "fy": 50, "cx": 24, "cy": 16, "width": 48, "height": 32}')
    bag = str(tmp_path / "desk.bag")
    pipeline.start("record", bag, "--rosbag2", service="record")   # every key: frames and the rest
    pipeline.wait_alive("record")
    pipeline.start("recorder", "--dataset", "folder", "--root", root, "--camera", "desk-cam", "--rate", "50",
                   "--lossless")
    wait_until(lambda: "recorder" in dict(pipeline.processes.exited()), 240, "the data set stream to end")
    pipeline.processes.stop("record")
    expected = [frame for frame, _ in open_dataset("folder", root).iter_frames()]
    assert len(expected) == 6

    with Reader(bag) as reader:
        topics = {c.topic: (c.msgtype, c.msgcount) for c in reader.connections}
    # the data set's colour travels raw, its depth as zstd: both become Images (rgb8, 16UC1)
    assert topics == {"/desk_cam/color/image_raw": ("sensor_msgs/msg/Image", 6),
                      "/desk_cam/aligned_depth_to_color/image_raw": ("sensor_msgs/msg/Image", 6),
                      "/desk_cam/color/camera_info": ("sensor_msgs/msg/CameraInfo", 6)}
    got = [frame for frame, _ in open_dataset("rosbag2", bag).iter_frames()]
    assert len(got) == 6     # the bag is one stream: its frames in the order they were recorded
    for g, want in zip(got, expected):
        assert np.array_equal(g.color, want.color)
        assert np.array_equal(g.depth_mm, want.depth_mm)
        assert (g.intrinsics.fx, g.intrinsics.cx, g.intrinsics.width) == (50, 24, 48)
