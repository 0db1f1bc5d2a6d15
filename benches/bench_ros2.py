"""The recorder's frames/s for 640x480 RGB-D frame pairs: from a rosbag2 MCAP bag vs from our own MCAP recording.

    python benches/bench_ros2.py [--frames 200] [--repeats 3] [--out DIR]

The same frames (the real CORe50 sample of ../shared/data/core50-sample
resized to 640x480 and shifted a little per frame, or a textured pattern
where the sample is absent; a 16-bit depth plane with noise; intrinsics) are
written three ways:

- our recording (common.recording.RecordingWriter: colour JPEG 95, depth zstd, msgpack, zstd chunks);
- a rosbag2 MCAP bag written by rosbags' Writer, colour as sensor_msgs/msg/Image rgb8, depth Image 16UC1,
  CameraInfo (what a ROS 2 camera driver records);
- the same bag with colour as CompressedImage jpeg (image_transport's compressed topic).

For each, the recorder's own work per frame pair is timed, as its stream
loop does it: read the next frame from the source (decode, pair, check) and
encode it for the wire (common.messages.encode_frame with --color-codec raw,
the default: colour raw, depth zstd). Zenoh's put is left out (it is the
same for every source). The best of ``--repeats`` passes is printed.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

import cv2
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from common.messages import encode_frame  # noqa: E402
from common.recording import RecordingInfo, RecordingWriter, iter_recording  # noqa: E402
from common.types import Frame, Intrinsics  # noqa: E402
from rws.testing import ros2 as msgs  # noqa: E402
from services.recorder.datasets import open_dataset  # noqa: E402

W, H = 640, 480
SAMPLE = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "..", "shared", "data",
                      "core50-sample")


def make_frames(n: int) -> list[Frame]:
    rng = np.random.default_rng(0)
    if os.path.isdir(SAMPLE):
        sources = [cv2.resize(f.color, (W, H), interpolation=cv2.INTER_LINEAR)
                   for f, _ in open_dataset("core50", SAMPLE).iter_frames()]
        what = f"{len(sources)} real CORe50 frames resized to {W}x{H}"
    else:
        yy, xx = np.mgrid[0:H, 0:W]
        sources = [np.dstack([(xx * 3 + k) % 256, (yy * 2) % 256, ((xx + yy) // 4 + 40 * k) % 256]).astype(np.uint8)
                   for k in range(8)]
        what = "a textured pattern (the CORe50 sample is absent)"
    intrinsics = Intrinsics(570.0, 570.0, 319.5, 239.5, W, H)
    plane = (np.linspace(700, 1300, H)[:, None] + np.zeros(W)[None, :])
    frames = []
    for k in range(n):
        color = np.roll(sources[k % len(sources)], k % 7, axis=1)
        depth = np.clip(plane + rng.normal(0, 2.0, (H, W)), 0, 65535).astype(np.uint16)
        depth[rng.random((H, W)) < 0.02] = 0       # dropouts
        frames.append(Frame("bench", k, 1_700_000_000_000_000_000 + k * 33_333_333, color, depth, intrinsics))
    print(f"{n} frame pairs from {what}")
    return frames


def time_source(open_iter, repeats: int) -> tuple[float, float, int]:
    """(best frames/s of read + encode, best frames/s of read alone, frames)."""
    best_total = best_read = 0.0
    n = 0
    for _ in range(repeats):
        t0 = time.perf_counter()
        n = sum(1 for _ in open_iter())
        read_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        for frame, _ in open_iter():
            encode_frame(frame, "raw")
        total_s = time.perf_counter() - t0
        best_total, best_read = max(best_total, n / total_s), max(best_read, n / read_s)
    return best_total, best_read, n


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", help="folder for the files (default: a temporary one)")
    args = parser.parse_args()
    out = args.out or tempfile.mkdtemp(prefix="rws-bench-ros2-")
    os.makedirs(out, exist_ok=True)
    frames = make_frames(args.frames)
    ours = os.path.join(out, "ours.mcap")
    with RecordingWriter(ours, RecordingInfo()) as writer:
        for frame in frames:
            writer.write(frame)
    raw_bag, jpeg_bag = os.path.join(out, "bag-raw"), os.path.join(out, "bag-jpeg")
    msgs.write_bag(raw_bag, frames, storage="mcap", color="raw")
    msgs.write_bag(jpeg_bag, frames, storage="mcap", color="jpeg")
    del frames

    def size(path: str) -> str:
        total = sum(os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(path) for f in fs) \
            if os.path.isdir(path) else os.path.getsize(path)
        return f"{total / 1e6:.0f} MB"

    rows = [("our MCAP recording (JPEG + zstd)", ours, lambda: iter_recording(ours, with_ground_truth=False)),
            ("rosbag2 MCAP, Image rgb8 + 16UC1", raw_bag,
             lambda: open_dataset("rosbag2", raw_bag, color_topic=msgs.COLOR_TOPIC).iter_frames()),
            ("rosbag2 MCAP, CompressedImage jpeg + 16UC1", jpeg_bag,
             lambda: open_dataset("rosbag2", jpeg_bag, color_topic=msgs.COMPRESSED_TOPIC).iter_frames())]
    results = []
    for title, path, open_iter in rows:
        total, read, n = time_source(open_iter, args.repeats)
        results.append((title, total, read, n, size(path)))
    base = results[0][1]
    print(f"\n{'source':44s} {'size':>7s} {'read+encode':>12s} {'read only':>10s} {'vs ours':>8s}")
    for title, total, read, n, sz in results:
        print(f"{title:44s} {sz:>7s} {total:8.1f} f/s {read:6.1f} f/s {100 * (base / total - 1):+7.1f}%"
              f"   ({n} frames)")
    print("\n'vs ours': the recorder's cost per frame pair relative to reading our recording (+ = slower)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
