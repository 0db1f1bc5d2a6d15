"""Cost of each lossless depth codec on the wire: encode and decode milliseconds and kilobytes a frame.

Reads the first ``--frames`` frames of the default tabletop recording (``rws synth --preset tabletop
--seed 0``, 320x240, rendered once into ~/.cache/rws), then packs every depth image with each codec
(``common.codec.pack_array``, what the recorder does for every frame it sends) and unpacks it again
(``unpack_array``, with the checks a segmenter runs on what it receives), ``--repeats`` times; prints the
best run's CPU milliseconds per frame and the mean size. One thread (OpenCV's pool too), as the services.

    python benches/bench_codec.py [--frames 200] [--repeats 3]
"""
from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import itertools
import time

import numpy as np

from common.codec import pack_array, unpack_array
from common.recording import iter_recording
from common.threads import LIGHT, apply_thread_policy
from services.recorder.synth import default_recording

CODECS = ("png", "zstd", "raw")


def best_cpu_ms(fn, items: list, repeats: int) -> tuple[float, list]:
    """(best CPU milliseconds per item over ``repeats`` runs, the last run's outputs)."""
    best, out = float("inf"), []
    for _ in range(repeats):
        start = time.process_time()
        out = [fn(item) for item in items]
        best = min(best, time.process_time() - start)
    return 1000 * best / len(items), out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=200, help="frames of the recording (default 200)")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per codec, the best kept (default 3)")
    args = parser.parse_args()
    depths = [frame.depth_mm for frame, _ in itertools.islice(
        iter_recording(default_recording("tabletop"), with_ground_truth=False), args.frames)]
    apply_thread_policy(LIGHT, 1)
    h, w = depths[0].shape
    print(f"{len(depths)} depth images of {w}x{h} uint16 ({depths[0].nbytes / 1024:.1f} kB raw), one thread")
    print(f"{'codec':6s} {'encode ms':>10s} {'decode ms':>10s} {'both ms':>8s} {'kB':>7s}")
    for codec in CODECS:
        encode_ms, packed = best_cpu_ms(lambda d: pack_array(d, codec), depths, args.repeats)
        decode_ms, back = best_cpu_ms(lambda p: unpack_array(p, "depth_mm", 2, "uint16"), packed, args.repeats)
        assert all(np.array_equal(a, b) for a, b in zip(back, depths)), f"{codec} is not lossless"
        size = np.mean([len(p["data"]) for p in packed]) / 1024
        print(f"{codec:6s} {encode_ms:10.2f} {decode_ms:10.2f} {encode_ms + decode_ms:8.2f} {size:7.1f}")


if __name__ == "__main__":
    main()
