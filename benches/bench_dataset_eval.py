"""`rws eval --dataset rgbd-object` on a fixture of realistic size: wall time, peak memory, projection to the full sets.

    python benches/bench_dataset_eval.py [--recording TURNTABLE.mcap] [--frames-per-video 100] [--margin 0.25]

1. A Washington RGB-D Object tree in its published naming is written from a
   ``rws synth --preset turntable`` recording (default: the default turntable,
   generated once into ~/.cache/rws): its 50 instances x 3 videos become
   <category>/<category>_<n>/<category>_<n>_<video>_<frame>_{crop,depthcrop,maskcrop}.png
   + _loc.txt, each crop the object's box grown by ``--margin`` on each side
   (tests/dataset_fixtures.recording_to_rgbd_object). The rendered videos have
   24 frames; to reach ``--frames-per-video`` a video's frames are played
   forth and back (a turntable seen again), so the timing is that of a
   realistic number of frames and pixels, but the accuracy printed is not a
   benchmark figure. The reader assumes the Kinect's 640x480 camera
   (f = 570 px); the default turntable is rendered at 320x240 (f = 288 px), so
   auto-seg sees the objects at about half their lateral size: its timing
   holds, its masks are not a quality figure either.
2. ``rws eval --dataset rgbd-object ROOT --seg both --seeds N`` in a child
   process (features extracted, no cache), timed; its peak RSS from
   getrusage of the children.
3. Projected figures for the full data sets from a cost model: reading and
   featurizing a mask (from the given mode), segmenting a crop (auto minus
   given) or a 640x480 frame (measured on the recording's frames upsampled
   2x), times the data set's frames and objects per frame, plus the methods'
   cost, which depends on the number of triplets, not on the frames.
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import resource
import subprocess
import sys
import tempfile
import time

import cv2
import numpy as np

from common.recording import iter_recording
from rws.testing.datasets import recording_to_rgbd_object
from services.recorder.synth import default_recording

# frames of the full releases as their papers describe them, objects per frame, frame kind, depth (auto-seg)?
# YCB-Video scenes show 3-9 objects; 5 per frame is our assumption, not a count.
FULL_SETS = {
    "RGB-D Object": (250_000, 1, "crop", True),
    "CORe50 (128x128 release, no depth)": (164_866, 1, "crop", False),
    "YCB-Video (640x480)": (133_827, 5, "640x480", True),
}
# the masks' arrays (1280-d float32 Phi and 112 mid-level columns, 48x48 RGB thumbnails, indices) grow with the
# masks; the rest of the peak (torch, the backbone, one run's training) does not
BYTES_PER_MASK = (1280 + 112) * 4 + 48 * 48 * 3 + 6 * 8


def segment_ms_640x480(recording: str, n: int = 20) -> float:
    """Median ms of segment_frame on ``n`` frames of the recording upsampled 2x (a 640x480 view of the same scene)."""
    from dataclasses import replace
    from services.segmenter.segment import segment_frame
    times = []
    for i, (frame, _) in enumerate(iter_recording(recording, with_ground_truth=False)):
        if i >= n:
            break
        k = frame.intrinsics
        big = replace(frame, color=cv2.resize(frame.color, None, fx=2, fy=2, interpolation=cv2.INTER_LINEAR),
                      depth_mm=cv2.resize(frame.depth_mm, None, fx=2, fy=2, interpolation=cv2.INTER_NEAREST),
                      intrinsics=replace(k, fx=2 * k.fx, fy=2 * k.fy, cx=2 * k.cx + 0.5, cy=2 * k.cy + 0.5,
                                         width=2 * k.width, height=2 * k.height))
        t0 = time.perf_counter()
        segment_frame(big)
        times.append(time.perf_counter() - t0)
    return 1000 * float(np.median(times))


def project(figures: dict, recording: str, n_frames: int, peak_gb: float, seeds: int) -> None:
    """Projected one-seed rws eval of the full data sets from the measured per-mask and per-frame costs."""
    given, auto = figures["modes"].get("given"), figures["modes"].get("auto")
    if given is None or auto is None:
        return
    # given: reading and featurizing one mask per frame; auto adds segmenting the frame
    feature_ms = given["per_frame_ms"] * n_frames / given["masks"]
    masks_per_object = auto["masks"] / n_frames          # predicted masks per true object
    segment_ms = {"crop": auto["per_frame_ms"] - masks_per_object * feature_ms, "640x480": segment_ms_640x480(recording)}
    methods_s = (given["methods_s"] + auto["methods_s"]) / 2 / seeds
    figures["cost_model"] = {"feature_ms_per_mask": feature_ms, "segment_ms": segment_ms,
                             "predicted_masks_per_object": masks_per_object, "methods_s_per_seed": methods_s}
    print(f"cost model: {feature_ms:.1f} ms to read and featurize a mask; segmenting a crop "
          f"{segment_ms['crop']:.1f} ms, a 640x480 frame {segment_ms['640x480']:.0f} ms; "
          f"{masks_per_object:.2f} predicted masks per object; methods {methods_s:.0f} s per seed")
    print("projected rws eval of the full data sets, one seed:")
    figures["projected"] = {}
    for name, (frames, objects, kind, has_depth) in FULL_SETS.items():
        line = {"given_h": (frames * objects * feature_ms / 1000 + methods_s) / 3600}
        masks = frames * objects
        if has_depth:
            line["auto_h"] = (frames * (segment_ms[kind] + objects * masks_per_object * feature_ms) / 1000
                              + methods_s) / 3600
            masks = max(masks, frames * objects * masks_per_object)
        line["peak_rss_gb"] = peak_gb + (masks - auto["masks"]) * BYTES_PER_MASK / 1024 ** 3
        figures["projected"][name] = line
        print(f"  {name}: {frames} frames x {objects} object(s): given {line['given_h']:.1f} h"
              + (f", auto {line['auto_h']:.1f} h" if has_depth else "") + f"; peak RSS ~{line['peak_rss_gb']:.1f} GB")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--recording", help="turntable recording (default: the default turntable, generated once)")
    parser.add_argument("--frames-per-video", type=int, default=100)
    parser.add_argument("--margin", type=float, default=0.25,
                        help="crop margin around the object's box, as a fraction of its size (default 0.25)")
    parser.add_argument("--seeds", type=int, default=1)
    parser.add_argument("--seg", choices=["given", "auto", "both"], default="both")
    parser.add_argument("--json", help="write the figures to this JSON file")
    args = parser.parse_args()
    recording = args.recording or default_recording("turntable")
    with tempfile.TemporaryDirectory(prefix="rws-bench-dataset-") as folder:
        root = os.path.join(folder, "rgbd-dataset")
        t0 = time.perf_counter()
        n_frames = recording_to_rgbd_object(recording, root, args.margin, args.frames_per_video)
        write_s = time.perf_counter() - t0
        crops = sorted(glob.glob(os.path.join(root, "*", "*", "*_maskcrop.png")))[::25]
        crop_pixels = float(np.mean([np.prod(cv2.imread(c, cv2.IMREAD_UNCHANGED).shape[:2]) for c in crops]))
        print(f"wrote {n_frames} frames (crops of {crop_pixels:.0f} px on average) in {write_s:.0f} s", flush=True)
        out = os.path.join(folder, "eval.json")
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "rws.cli", "eval", root, "--dataset", "rgbd-object",
                        "--seg", args.seg, "--seeds", str(args.seeds), "--no-cache", "--quiet", "--json", out],
                       check=True)
        eval_s = time.perf_counter() - t0
        peak_gb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024 ** 2
        results = json.load(open(out))
    figures = {"frames": n_frames, "mean_crop_pixels": crop_pixels, "seeds": args.seeds, "write_s": write_s,
               "eval_s": eval_s, "peak_rss_gb": peak_gb, "modes": {}}
    print(f"rws eval: {eval_s:.0f} s wall, peak RSS {peak_gb:.2f} GB")
    for mode, result in results["modes"].items():
        timings = result["timings"]
        per_frame_s = timings["masks_and_features_s"] / n_frames
        methods_s = sum(v for k, v in timings.items() if k != "masks_and_features_s") * args.seeds
        figures["modes"][mode] = {"masks": result["n_masks"], "sequences": result["n_sequences"],
                                  "read_segment_featurize_s": timings["masks_and_features_s"],
                                  "per_frame_ms": 1000 * per_frame_s, "methods_s": methods_s,
                                  "acc": {m: v["acc"]["mean"] for m, v in result["methods"].items()}}
        print(f"  {mode}: {result['n_masks']} masks, {result['n_sequences']} sequences; read+segment+featurize "
              f"{timings['masks_and_features_s']:.0f} s ({1000 * per_frame_s:.1f} ms/frame), "
              f"graph+methods {methods_s:.0f} s")
    project(figures, recording, n_frames, peak_gb, args.seeds)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(figures, fh, indent=1)


if __name__ == "__main__":
    main()
