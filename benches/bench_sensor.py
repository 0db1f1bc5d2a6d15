"""Segmenter quality and cost on the synthetic presets rendered with each sensor model.

For each preset and sensor, renders a (by default reduced) recording through the MCAP writer and reader
(colour goes through JPEG as in ``rws eval``), segments every frame single-threaded with the default
:class:`SegmenterParams` and prints recall, precision at IoU 0.5, mean matched IoU, over/under-segmentation,
background masks, the spread of recall and precision over the frames (median, 10th percentile, the share of
frames where every object was found / every mask matched one), a small/medium/large breakdown (ground-truth
mask area < 1 %, 1-5 %, > 5 % of the image)
and the segmenter's median milliseconds per frame. ``--picture`` also draws, for each preset and sensor, the
frames with the most errors: ground truth on the left, predicted masks on the right, outlined green where a
mask matches an instance (IoU >= 0.5) and red where it does not, with missed instances outlined yellow.

    python benches/bench_sensor.py                       # reduced presets, ideal and kinect
    python benches/bench_sensor.py --full --sensors ideal kinect realsense
    python benches/bench_sensor.py --sensors kinect --picture docs/segmenter-failures-kinect.png
"""
from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # "one core": before open3d starts its thread pool

import argparse
import dataclasses
import json
import time

import numpy as np

from common.recording import iter_recording
from services.recorder.presets import SENSORS
from services.recorder.synth import generate, preset_config
from common.params import add_params, params_from_args
from rws.report import draw_segmentation_failures
from services.segmenter.quality import WorstFrames, quality_by_size, quality_per_frame, segmentation_quality
from services.segmenter.segment import SegmenterParams, segment_frame

# The reduced presets: every instance, fewer frames (turntable: one video per instance, 8 frames of the
# turn; tabletop: all 30 scenes, 8 frames of the arc).
REDUCED = {"turntable": dict(videos_per_instance=1, frames_per_video=8), "tabletop": dict(frames_per_video=8)}


def measure(path: str, params: SegmenterParams, worst: WorstFrames | None = None) -> dict:
    predictions, truths, ms = [], [], []
    for frame, truth in iter_recording(path):
        start = time.perf_counter()
        predictions.append(segment_frame(frame, params))
        ms.append(1000.0 * (time.perf_counter() - start))
        truths.append(truth.instance_mask)
        if worst is not None:
            worst.add(frame.video_id, frame.index, frame.color, predictions[-1], truth.instance_mask)
    per_frame = quality_per_frame(predictions, truths)
    return {"quality": segmentation_quality(predictions, truths), "by_size": quality_by_size(predictions, truths),
            "per_frame": {k: v for k, v in per_frame.items() if not isinstance(v, np.ndarray)},
            "ms_median": float(np.median(ms)), "ms_p90": float(np.percentile(ms, 90))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", nargs="+", default=["turntable", "tabletop"])
    parser.add_argument("--sensors", nargs="+", default=["ideal", "kinect"], choices=SENSORS)
    parser.add_argument("--full", action="store_true", help="the full presets (turntable: 3,600 frames)")
    parser.add_argument("--cache", default=os.path.expanduser("~/.cache/rws/bench-sensor"),
                        help="folder for the rendered recordings (kept: a second run reuses them)")
    add_params(parser.add_argument_group("the segmenter (SegmenterParams)"), SegmenterParams)
    parser.add_argument("--json", help="also write the results here")
    parser.add_argument("--picture", help="also draw the frames with the most errors to this PNG")
    args = parser.parse_args()

    params = params_from_args(SegmenterParams, args)
    os.makedirs(args.cache, exist_ok=True)
    results, tiles, titles = {}, [], []
    for preset in args.presets:
        for sensor in args.sensors:
            config = preset_config(preset, seed=0, sensor=sensor, **({} if args.full else REDUCED[preset]))
            path = os.path.join(args.cache, f"{preset}-{sensor}-{'full' if args.full else 'reduced'}.mcap")
            if not os.path.exists(path):
                generate(config, path + ".tmp")
                os.replace(path + ".tmp", path)
            worst = WorstFrames(n=3) if args.picture else None   # the 3 worst frames of each preset and sensor
            r = results[f"{preset}/{sensor}"] = measure(path, params, worst)
            for caption, tile in worst.frames() if worst else []:
                tiles.append(tile)
                titles.append(f"{preset}/{sensor} {caption['video']} #{caption['frame']}")
            q = r["quality"]
            print(f"{preset:9s} {sensor:9s} frames {q['n_frames']:4d}  recall {q['recall']:.3f}  precision "
                  f"{q['precision']:.3f}  mean IoU {q['mean_iou']:.3f}  over {q['over_segmentation_rate']:.3f}  "
                  f"under {q['under_segmentation_rate']:.3f}  background {q['n_background']}/{q['n_pred']}  "
                  f"segmenter {r['ms_median']:.1f} ms (p90 {r['ms_p90']:.1f})", flush=True)
            f = r["per_frame"]
            print(f"{'':20s}per frame: recall median {f['recall_median']:.3f} p10 {f['recall_p10']:.3f}, precision "
                  f"median {f['precision_median']:.3f} p10 {f['precision_p10']:.3f}; every object found in "
                  f"{100 * f['all_found']:.0f}% of frames, every mask matched in {100 * f['all_matched']:.0f}%",
                  flush=True)
            for name, b in r["by_size"].items():
                print(f"{'':20s}{name:6s} gt {b['n_gt']:5d} recall {b['recall']:.3f}  pred {b['n_pred']:5d} "
                      f"precision {b['precision']:.3f}  mean IoU {b['mean_iou']:.3f}", flush=True)
    if args.picture:
        draw_segmentation_failures(tiles, titles, args.picture)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"params": dataclasses.asdict(params), "results": results}, f, indent=1)


if __name__ == "__main__":
    main()
