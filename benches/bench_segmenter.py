"""Time ``segment_frame`` on synthetic tabletop frames (320x240, or ``--width``), on the segmenter's threads.

Renders the test scenes of ``tests/scenes.py`` from several viewpoints, with
and without depth noise, segments each frame ``--repeats`` times and prints
the median and 90th percentile of wall-clock and CPU milliseconds per frame,
plus the segmentation quality on those frames. The thread policy is the
segmenter service's (one thread for numpy, OpenCV and open3d; ``--threads``
overrides it), so CPU and wall time agree as they do in the service.

    python benches/bench_segmenter.py [--repeats 5] [--width 640] [--threads 1] [any SegmenterParams flag, e.g. --no-fill-depth-holes]
"""
from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # "one core": before open3d starts its thread pool

import argparse
import time

import numpy as np

from common.params import add_params, params_from_args, positive_int
from common.threads import LIGHT, apply_thread_policy
from common.types import Intrinsics
from rws.testing import scenes
from services.segmenter.quality import segmentation_quality
from services.segmenter.segment import SegmenterParams, segment_frame


def bench_frames(width: int = 320) -> list[tuple]:
    """(frame, instance ids) for each scene x viewpoint x noise level, ``width`` x 3/4 width pixels."""
    k = width / scenes.DEFAULT_INTRINSICS.width
    i = scenes.DEFAULT_INTRINSICS
    intrinsics = Intrinsics(i.fx * k, i.fy * k, (i.cx + 0.5) * k - 0.5, (i.cy + 0.5) * k - 0.5,
                            round(i.width * k), round(i.height * k))
    frames = []
    for layout in (scenes.separated_objects, scenes.touching_pair, scenes.step_object):
        for distance, elevation in ((0.7, 25.0), (0.8, 30.0), (1.0, 40.0)):
            for noise_mm in (0.0, 2.0):
                frames.append(scenes.render_scene(layout(), scenes.default_camera(distance, elevation), intrinsics,
                                                  depth_noise_mm=noise_mm, index=len(frames)))
    return frames


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5, help="timed runs per frame")
    parser.add_argument("--width", type=int, default=320, help="frame width (px); the height is 3/4 of it")
    parser.add_argument("--threads", type=positive_int, default=None,
                        help="threads (default: the segmenter service's, one)")
    add_params(parser.add_argument_group("the segmenter (SegmenterParams)"), SegmenterParams)
    args = parser.parse_args()
    params = params_from_args(SegmenterParams, args)

    frames = bench_frames(args.width)     # renders with open3d first, so the policy below reaches its pool too
    threads = apply_thread_policy(LIGHT, args.threads)
    segment_frame(frames[0][0], params)  # warm-up: imports, open3d thread pool
    wall, cpu, predictions = [], [], []
    for frame, _ in frames:
        for _ in range(args.repeats):
            w, c = time.perf_counter(), time.process_time()
            segments = segment_frame(frame, params)
            wall.append(time.perf_counter() - w)
            cpu.append(time.process_time() - c)
        predictions.append(segments)

    h, w = frames[0][0].depth_mm.shape
    print(f"{len(frames)} frames of {w}x{h}, {args.repeats} runs each, {threads} thread(s)")
    for name, values in (("wall", wall), ("cpu", cpu)):
        ms = np.array(values) * 1000.0
        print(f"{name:4s} ms/frame: median {np.median(ms):6.1f}  p90 {np.percentile(ms, 90):6.1f}")
    quality = segmentation_quality(predictions, [ids for _, ids in frames])
    print("quality:", ", ".join(f"{k}={v:.3f}" if isinstance(v, float) else f"{k}={v}" for k, v in quality.items()))


if __name__ == "__main__":
    main()
