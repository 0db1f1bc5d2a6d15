"""Recorder process (wiring only): stream frames into the pipeline.

``rws run recorder`` streams an MCAP recording, the synthetic generator live,
a data set folder, a rosbag2 bag (``--rosbag2``) or a ROS 2 robot's camera
topics over Zenoh (``--ros2``, see services.recorder.ros2), at the recorded
rate, a chosen rate or as fast as the pipeline accepts
(services.recorder.pacing), and can write what it streams into an MCAP
file. ``rws record`` (services.recorder.record) is its
counterpart. Both are ordinary Zenoh participants: started against a
running pipeline, here or on another machine, they just join.

Frames are lossy (plain publisher, CongestionControl.DROP): a camera must
not stall because a consumer is slow; the segmenter and the tracker count
what is lost. At ``--rate max`` the recorder paces itself on the tracker, so
its frames use CongestionControl.BLOCK instead: a dropped frame would only
stall the window until the stall timeout. ``--lossless`` asks for BLOCK at
any rate: for replaying a file where every frame counts (a slow consumer
then slows the replay down instead of losing frames).
End-of-video markers are reliable, so the tracker closes a video's last
sequences promptly instead of after its idle timeout.
"""
from __future__ import annotations

import argparse
import logging
import sys
import threading
import time
from collections.abc import Iterator

import zenoh

from common.keys import check_chunk
from common.messages import encode_frame, encode_ground_truth
from common.params import add_params, non_negative_int, params_from_args, positive_int
from common.recording import RecordingInfo, iter_recording, read_info
from common.runtime import VIDEO_END_CACHE, Service, add_service_arguments, run_service
from common.types import Frame, GroundTruth
from common.wire import VideoEnd, append_trace, decode_tracks, encode_video_end
from services.recorder.capture import Capture
from services.recorder.datasets import dataset_names
from services.recorder.pacing import Pacer, parse_rate
from services.recorder.presets import SensorChoice, preset_names
from services.recorder.ros2.params import BAG_FIELDS, Ros2Params

log = logging.getLogger(__name__)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="rws run recorder", description="Stream RGB-D frames into the pipeline.")
    add_service_arguments(p)
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--recording", help="MCAP recording to stream (from rws synth or rws record)")
    source.add_argument("--synth", choices=preset_names(), help="render the synthetic benchmark live and stream it")
    source.add_argument("--dataset", choices=dataset_names(), help="stream a data set in its published layout")
    source.add_argument("--rosbag2", metavar="BAG", help="stream a rosbag2 bag (a folder, or one .mcap or .db3 file)")
    source.add_argument("--ros2", action="store_true",
                        help="stream a ROS 2 robot's camera topics, subscribed over Zenoh (no ROS installation)")
    p.add_argument("--root", help="--dataset: the data set's folder")
    p.add_argument("--stride", type=positive_int, default=1, help="--dataset: keep every n-th frame")
    p.add_argument("--seed", type=non_negative_int, default=0, help="--synth: seed")
    p.add_argument("--rendered-categories", type=positive_int, help="--synth: how many categories to render")
    p.add_argument("--instances", type=positive_int, help="--synth: instances per category")
    p.add_argument("--scenes", type=positive_int, help="--synth tabletop: number of videos")
    p.add_argument("--videos-per-instance", type=positive_int, help="--synth turntable: videos of each instance")
    p.add_argument("--frames", type=positive_int, help="--synth: frames per video")
    add_params(p.add_argument_group("--synth sensor"), SensorChoice)
    p.add_argument("--max-frames", type=positive_int, help="stop after this many frames")
    add_params(p.add_argument_group("ROS 2 input (--rosbag2, --ros2)"), Ros2Params)
    p.add_argument("--rate", type=parse_rate, default="recorded",
                   help="'recorded' (default: the frames' own timing), 'max' (as fast as the pipeline "
                        "accepts) or frames per second")
    p.add_argument("--window", type=positive_int, default=4, help="--rate max: frames in flight (default 4)")
    p.add_argument("--lossless", action="store_true",
                   help="frames wait for a congested network or a slow subscriber instead of being dropped, at "
                        "any rate (for replaying a file where every frame counts; a live camera should stay lossy)")
    p.add_argument("--stall-timeout", type=float, default=30.0,
                   help="--rate max: send the next frame anyway after this many seconds without progress")
    p.add_argument("--camera", type=lambda c: check_chunk(c, "camera id"),
                   help="publish every frame as this camera (default: the frame's own camera id)")
    p.add_argument("--video-prefix", type=lambda c: check_chunk(c, "video prefix"),
                   help="put this in front of every video id, so one recording can be streamed again into the "
                        "same pipeline (the tracker refuses frames of a video that has ended)")
    p.add_argument("--ground-truth", action="store_true",
                   help="also publish ground truth (for evaluation clients) when the source has it")
    p.add_argument("--color-codec", choices=["raw", "png", "jpeg"], default="raw",
                   help="colour encoding on the wire (default raw: exact pixels, no encoding cost)")
    p.add_argument("--depth-codec", choices=["zstd", "png", "raw"], default="zstd",
                   help="depth encoding on the wire, all lossless (default zstd: a quarter of png's cost)")
    p.add_argument("--record", metavar="OUT.mcap", help="also write what is streamed into this MCAP file")
    p.add_argument("--wait-for-subscriber", type=float, default=30.0,
                   help="seconds to wait for someone to subscribe to frames before streaming (default 30)")
    p.add_argument("--linger", type=float, default=1.0,
                   help="seconds to stay connected after the last frame (default 1)")
    return p


def open_source(args: argparse.Namespace) -> tuple[Iterator[tuple[Frame, GroundTruth | None]], RecordingInfo]:
    if args.recording:
        return iter_recording(args.recording), read_info(args.recording)
    if args.synth:
        from services.recorder.synth import category_names, iter_frames, preset_config
        overrides = {k: v for k, v in {"n_categories": args.rendered_categories,
                                       "instances_per_category": args.instances,
                                       "n_scenes": args.scenes, "videos_per_instance": args.videos_per_instance,
                                       "frames_per_video": args.frames}.items() if v is not None}
        config = preset_config(args.synth, seed=args.seed, sensor=args.sensor, **overrides)
        return iter_frames(config), RecordingInfo(category_names(config.n_categories),
                                                  {"preset": args.synth, "sensor": args.sensor})
    from services.recorder.datasets import open_dataset
    if args.rosbag2:
        bag = open_dataset("rosbag2", args.rosbag2, stride=args.stride,
                           **{name: getattr(args, name) for name in BAG_FIELDS})
        return bag.iter_frames(), RecordingInfo([], {"rosbag2": args.rosbag2})
    if args.ros2:
        from services.recorder.ros2.live import LiveInput
        live = LiveInput(params_from_args(Ros2Params, args))
        return live, RecordingInfo([], {"ros2": live.params.color_topic})
    if not args.root:
        raise ValueError("--dataset needs --root")
    dataset = open_dataset(args.dataset, args.root, stride=args.stride)
    return dataset.iter_frames(), RecordingInfo(list(dataset.category_names), {"dataset": args.dataset})


class Streamer:
    """Sends frames in order, paced, with an end-of-video marker after each video."""

    def __init__(self, service: Service, args: argparse.Namespace):
        self.service, self.args, self.keys = service, args, service.keys
        self.pacer = Pacer(args.rate, args.window, args.stall_timeout)
        self._positions: dict[tuple[str, str, int], int] = {}
        self._lock = threading.Lock()
        if args.rate == "max":
            # progress reports of the tracker, read on Zenoh's thread (they only move the pacer)
            service.declare(service.session.declare_subscriber(self.keys.tracks(), self._on_tracks))

    def _on_tracks(self, sample: zenoh.Sample) -> None:
        try:
            update = decode_tracks(sample.payload.to_bytes())
        except ValueError as exc:
            self.service.counters.reject("tracks", exc)
            return
        with self._lock:
            position = self._positions.pop((update.camera_id, update.video_id, update.index), None)
            if position is not None:   # frames before it will not be acknowledged any more (dropped)
                for frame_key in [k for k, p in self._positions.items() if p < position]:
                    del self._positions[frame_key]
        if position is not None:
            self.pacer.acknowledge(position)

    def _frames(self, camera: str):
        return self.service.publisher("frames", self.keys.frame(camera), reliable=False,
                                      block=self.args.rate == "max" or self.args.lossless)

    def wait_for_subscriber(self, camera: str) -> None:
        publisher = self._frames(camera)
        deadline = time.monotonic() + self.args.wait_for_subscriber
        while not publisher.matching() and time.monotonic() < deadline and not self.service.stopping.is_set():
            time.sleep(0.1)

    def stream(self, frames: Iterator[tuple[Frame, GroundTruth | None]], capture: Capture | None) -> int:
        sent = 0
        video: VideoEnd | None = None     # the video being streamed, as its end marker will say
        for frame, truth in frames:
            if self.service.stopping.is_set() or (self.args.max_frames and sent >= self.args.max_frames):
                break
            if self.args.camera:
                frame.camera_id = self.args.camera
            if self.args.video_prefix:
                frame.video_id = self.args.video_prefix + frame.video_id
                if truth is not None:
                    truth.video_id = frame.video_id
            camera = check_chunk(frame.camera_id, "camera id")
            if video is not None and (video.camera_id, video.video_id) != (camera, frame.video_id):
                self._end_video(video)
                video = None
            if sent == 0:
                self.wait_for_subscriber(camera)
            self.pacer.wait_to_send(sent, frame.timestamp_ns, self.service.stopping)
            self._send(frame, truth, camera, sent, capture)
            video = VideoEnd(camera, frame.video_id, frame.index, (video.n_frames if video else 0) + 1)
            sent += 1
            self.service.info.update({"frames_sent": sent, "acknowledged": self.pacer.acknowledged + 1,
                                      "stalls": self.pacer.stalls})
        if video is not None:
            self._end_video(video)
        if self.args.rate == "max" and sent:   # let the last frames through before the publisher goes away
            self.pacer.wait_for(sent - 1, self.service.stopping)
        return sent

    def _send(self, frame: Frame, truth: GroundTruth | None, camera: str, position: int,
              capture: Capture | None) -> None:
        payload = encode_frame(frame, self.args.color_codec, self.args.depth_codec)
        if self.args.rate == "max":
            with self._lock:
                self._positions[(camera, frame.video_id, frame.index)] = position
        now = time.time_ns()
        self._frames(camera).put(payload, append_trace(None, "recorder", now, now, now))
        if capture is not None:
            capture.write(self.keys.frame(camera), payload, now)
        if truth is None or not (self.args.ground_truth or capture is not None):
            return
        truth_payload = encode_ground_truth(truth)
        if self.args.ground_truth:
            self.service.publisher("ground_truth", self.keys.ground_truth(camera), reliable=False).put(truth_payload)
        if capture is not None:
            capture.write(self.keys.ground_truth(camera), truth_payload, now)

    def _end_video(self, end: VideoEnd) -> None:
        self.service.publisher("video_end", self.keys.video_end(end.camera_id), reliable=True,
                               cache=VIDEO_END_CACHE).put(encode_video_end(end))


class RecorderWiring:
    """The recorder streams its source once and ends (``run_to_end``), unlike the stages that serve for ever."""

    def __init__(self, service: Service, args: argparse.Namespace,
                 source: tuple[Iterator[tuple[Frame, GroundTruth | None]], RecordingInfo]):
        self.service, self.args = service, args
        self.frames, info = source
        self.capture = Capture(args.record, info) if args.record else None
        self.streamer = Streamer(service, args)
        if getattr(args, "ros2", False):
            self.frames = self._subscribe_ros2(self.frames)

    def _subscribe_ros2(self, live) -> Iterator[tuple[Frame, GroundTruth | None]]:
        """Subscribe to the robot's topics (outside our namespace); the frames they make, until stopped."""
        for key, topic, msgtype in live.subscriptions():
            def offer(sample: zenoh.Sample, topic: str = topic, msgtype: str = msgtype) -> None:
                live.offer(topic, msgtype, sample.payload.to_bytes())
            self.service.declare(self.service.session.declare_subscriber(key, offer))
            log.info("ROS 2 input: %s (%s) on %s", topic, msgtype, key)
        return self._ros2_frames(live)

    def _ros2_frames(self, live) -> Iterator[tuple[Frame, GroundTruth | None]]:
        for frame in live.frames(self.service.stopping):
            self.service.info["ros2_skipped"] = dict(live.skipped)   # the status reply: what was dropped, by reason
            yield frame

    def run_to_end(self) -> None:
        try:
            self.service.ready()
            sent = self.streamer.stream(self.frames, self.capture)
            log.info("streamed %d frames", sent)
            # the session's queues still hold the last frames and markers: give them a moment to leave
            self.service.stopping.wait(self.args.linger)
        finally:
            if self.capture is not None:
                self.capture.close()


def main(argv: list[str] | None = None) -> int:
    # the source is opened before connecting, so a wrong path fails at once instead of after the router is found
    return run_service("recorder", build_parser, RecorderWiring, argv, prepare=open_source)


if __name__ == "__main__":
    sys.exit(main())
