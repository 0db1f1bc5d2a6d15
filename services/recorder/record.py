"""`rws record`: write whatever arrives on key expressions into an MCAP file (wiring only; see capture.py).

By default it records every data stream of the namespace (``<ns>/**``: the
verbatim health and status keys are not matched). Subscriptions are plain:
it records what flows from the moment it joins, which is what attaching to a
running pipeline, here or from another machine, means.
"""
from __future__ import annotations

import argparse
import sys

from common.runtime import Received, Service, add_service_arguments
from services.recorder.capture import Capture


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="rws record", description="Record whatever arrives on key expressions "
                                "into an MCAP file (frames as an ordinary recording, other keys as topics).")
    add_service_arguments(p, cpu=False)
    p.add_argument("out", help="MCAP file to write (with --rosbag2: the bag folder to create)")
    p.add_argument("--rosbag2", action="store_true",
                   help="write a rosbag2 bag (MCAP storage) of ROS 2 camera messages instead, for `ros2 bag play`: "
                        "per camera, colour and depth (a JPEG or PNG as image_transport's compressed image, its own "
                        "bytes; raw or zstd arrays as Image) and camera_info; keys that are not frames are counted, "
                        "not written")
    p.add_argument("--key", action="append", default=[],
                   help="key expression to record (repeatable; default: every data stream, <ns>/**)")
    p.add_argument("--duration", type=float, help="stop after this many seconds (default: until Ctrl-C)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    service = Service("record", args)
    if args.rosbag2:
        from services.recorder.ros2.encode import BagCapture
        capture = BagCapture(args.out)
    else:
        capture = Capture(args.out)

    def write(received: Received) -> None:
        capture.write(received.key, received.payload, received.received_ns)

    for key in args.key or [f"{service.keys.namespace}/**"]:
        service.subscribe("recorded", key, write, reliable=False)
    if args.duration:
        service.every(args.duration, service.stopping.set)
    service.on_stop(capture.close)
    service.run()
    print(f"wrote {args.out}: " + (", ".join(f"{n} on {t}" for t, n in sorted(capture.counts.items())) or "nothing"))
    if args.rosbag2 and capture.skipped:
        print("not written: " + ", ".join(f"{n} {reason}" for reason, n in sorted(capture.skipped.items())))
    return 0


if __name__ == "__main__":
    sys.exit(main())
