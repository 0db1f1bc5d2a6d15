"""`rws ros2 publish`: the pipeline's categories out as ROS 2 ``vision_msgs/msg/Detection2DArray`` over Zenoh.

A client of a running pipeline, like `rws labels`: it subscribes to the segmenter's ``segments`` (the boxes)
and the tracker's ``tracks`` (the track of each box), gets the grapher's labels at every label refresh, and
publishes, per camera frame, one Detection2DArray: a Detection2D per mask with its box (centre and size in
pixels), ``id`` = its track (sequence id), and one hypothesis ``class_id`` = the category id (as text) with its
score (see rws.live_join.TrackCategories). The header stamp is the frame's timestamp, ``frame_id`` the camera id
(``--frame-id`` to choose).

A track has a category only once its sequence closed and a refresh labelled it, so a frame waits (its boxes
only, a few hundred bytes) until every track in it has a category, or ``--max-wait-s`` passed (then the masks
without one go out with no hypothesis); a camera's frames go out in order. ``--max-wait-s 0`` publishes each
frame as soon as its tracks are known, with whatever categories exist then.

On the wire it is what rmw_zenoh (ROS 2 Jazzy and later) sends, so ``ros2 topic echo`` on the robot receives it:

- key ``<domain_id>/<topic>/vision_msgs::msg::dds_::Detection2DArray_/RIHS01_<hash>`` (common.keys); the hash
  is REP-2011's type hash computed by the ``rosbags`` library from vision_msgs 4.x's definitions (Humble to
  Kilted), registered in its Jazzy type store: ``RIHS01_21427412…``, the value rosidl generates
  (tests/unit/test_ros2_out.py checks it);
- payload: CDR with its encapsulation header, serialized by ``rosbags``;
- attachment (rmw_zenoh's subscriptions drop a sample without one): zenoh-ext serialization of int64 sequence
  number, int64 source timestamp (ns), and the 16-byte publisher GID as a sequence (length 16, then the bytes),
  as ``attachment_helpers.cpp`` writes it;
- liveliness tokens of a node (``NN``) and of each publisher (``MP``) under ``@ros2_lv/<domain_id>/…``, which
  rmw_zenoh's graph cache reads for ``ros2 topic list`` and for the type ``ros2 topic echo`` subscribes with.
  The GID is the first 16 bytes of SHA-256 of the publisher's token (rmw_zenoh uses XXH3-128 of it; a GID only
  has to be unique).
"""
from __future__ import annotations

import hashlib
import logging
import time
from collections import deque
from functools import lru_cache

import numpy as np

from common.keys import ros2_node_token, ros2_publish_key, ros2_publisher_token
from rws.live_join import JoinedFrame, TrackCategories
from rws.live_watch import PipelineWatcher
from services.recorder.ros2.encode import header as ros2_header

log = logging.getLogger(__name__)

DETECTION2D_ARRAY = "vision_msgs/msg/Detection2DArray"
# vision_msgs 4.x (ROS 2 Humble to Kilted), comments left out (the type hash does not read them)
VISION_MSGS = {
    "vision_msgs/msg/Point2D": "float64 x\nfloat64 y\n",
    "vision_msgs/msg/Pose2D": "vision_msgs/Point2D position\nfloat64 theta\n",
    "vision_msgs/msg/BoundingBox2D": "vision_msgs/Pose2D center\nfloat64 size_x\nfloat64 size_y\n",
    "vision_msgs/msg/ObjectHypothesis": "string class_id\nfloat64 score\n",
    "vision_msgs/msg/ObjectHypothesisWithPose": "ObjectHypothesis hypothesis\ngeometry_msgs/PoseWithCovariance pose\n",
    "vision_msgs/msg/Detection2D": "std_msgs/Header header\nObjectHypothesisWithPose[] results\nBoundingBox2D bbox\n"
                                   "string id\n",
    "vision_msgs/msg/Detection2DArray": "std_msgs/Header header\nDetection2D[] detections\n",
}
DEFAULT_TOPIC = "/rws/{camera}/detections"
NODE_NAME = "rws_categories"


@lru_cache(maxsize=1)
def ros2_typestore():
    """rosbags' ROS 2 Jazzy type store with vision_msgs registered (it does not bundle them)."""
    from rosbags.typesys import Stores, get_typestore, get_types_from_msg
    store = get_typestore(Stores.ROS2_JAZZY)
    types: dict = {}
    for name, definition in VISION_MSGS.items():
        types.update(get_types_from_msg(definition, name))
    store.register(types)
    return store


def type_hash() -> str:
    """REP-2011 ``RIHS01_…`` hash of Detection2DArray, as rmw_zenoh puts it in the key."""
    return ros2_typestore().hash_rihs01(DETECTION2D_ARRAY)


def detection_array(frame: JoinedFrame, categories: TrackCategories, frame_id: str | None = None):
    """The Detection2DArray of one joined frame (rosbags message object)."""
    t = ros2_typestore().types
    stamp = frame.segments.timestamp_ns
    header = ros2_header(stamp, frame_id or frame.segments.camera_id, t)
    no_pose = t["geometry_msgs/msg/PoseWithCovariance"](
        pose=t["geometry_msgs/msg/Pose"](position=t["geometry_msgs/msg/Point"](x=0.0, y=0.0, z=0.0),
                                         orientation=t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)),
        covariance=np.zeros(36, dtype=np.float64))
    detections = []
    for segment, track_id in zip(frame.segments.segments, frame.track_ids):
        x0, y0, x1, y1 = (float(v) for v in segment.box)
        bbox = t["vision_msgs/msg/BoundingBox2D"](
            center=t["vision_msgs/msg/Pose2D"](position=t["vision_msgs/msg/Point2D"](x=(x0 + x1) / 2, y=(y0 + y1) / 2),
                                               theta=0.0),
            size_x=x1 - x0, size_y=y1 - y0)
        label = categories.get(track_id)
        results = [] if label is None else [t["vision_msgs/msg/ObjectHypothesisWithPose"](
            hypothesis=t["vision_msgs/msg/ObjectHypothesis"](class_id=str(label[0]), score=float(label[1])),
            pose=no_pose)]
        detections.append(t["vision_msgs/msg/Detection2D"](header=header, results=results, bbox=bbox, id=track_id))
    return t[DETECTION2D_ARRAY](header=header, detections=detections)


def encode_detections(message) -> bytes:
    return bytes(ros2_typestore().serialize_cdr(message, DETECTION2D_ARRAY))


def decode_detections(raw: bytes):
    return ros2_typestore().deserialize_cdr(raw, DETECTION2D_ARRAY)


def rmw_attachment(sequence_number: int, source_timestamp_ns: int, gid: bytes) -> bytes:
    """rmw_zenoh's attachment: int64 sequence number, int64 source timestamp, 16-byte GID (zenoh-ext serialized)."""
    from zenoh.ext import Int64, z_serialize
    if len(gid) != 16:
        raise ValueError(f"a publisher GID has 16 bytes, got {len(gid)}")
    return z_serialize((Int64(sequence_number), Int64(source_timestamp_ns), bytes(gid))).to_bytes()


def read_rmw_attachment(raw: bytes) -> tuple[int, int, bytes]:
    """(sequence number, source timestamp, GID) of an rmw_zenoh attachment."""
    import zenoh
    from zenoh.ext import Int64, z_deserialize
    return z_deserialize(tuple[Int64, Int64, bytes], zenoh.ZBytes(raw))


def publisher_gid(token: str) -> bytes:
    return hashlib.sha256(token.encode()).digest()[:16]


class DetectionQueue:
    """Joined frames waiting for their tracks' categories, in arrival order per camera."""

    def __init__(self, max_wait_s: float, max_frames: int = 20000):
        self.max_wait_s, self.max_frames = max_wait_s, max_frames
        self._cameras: dict[str, deque[JoinedFrame]] = {}
        self.dropped = 0

    def add(self, frame: JoinedFrame) -> None:
        waiting = self._cameras.setdefault(frame.segments.camera_id, deque())
        waiting.append(frame)
        if len(waiting) > self.max_frames:     # never unbounded: the oldest goes without being published
            waiting.popleft()
            self.dropped += 1

    def ready(self, categories: TrackCategories, now: float, flush: bool = False) -> list[JoinedFrame]:
        """The frames to publish now: each camera's oldest ones whose tracks all have a category or that waited
        ``max_wait_s``; every frame with ``flush``."""
        out = []
        for waiting in self._cameras.values():
            while waiting:
                head = waiting[0]
                if not (flush or now - head.received >= self.max_wait_s
                        or all(not t or t in categories for t in head.track_ids)):
                    break
                out.append(waiting.popleft())
        return out

    def __len__(self) -> int:
        return sum(len(w) for w in self._cameras.values())


# ---------------------------------------------------------------- the command

def add_ros2_parser(sub) -> None:
    from common.zenoh_session import add_zenoh_arguments
    p = sub.add_parser("ros2", help="ROS 2 output: publish the categories as vision_msgs over rmw_zenoh keys",
                       description="`rws ros2 publish`: a client of a running pipeline that publishes, per camera "
                                   "frame, the masks' boxes with their category id and score as "
                                   "vision_msgs/msg/Detection2DArray on rmw_zenoh's keys (README, ROS 2).")
    actions = p.add_subparsers(dest="ros2_action", required=True, metavar="ACTION",
                               help="publish (the only action): `rws ros2 publish --help` lists its flags")
    q = actions.add_parser("publish", help="publish Detection2DArray messages per camera frame")
    add_zenoh_arguments(q)
    q.add_argument("--topic", default=DEFAULT_TOPIC,
                   help=f"ROS 2 topic, '{{camera}}' replaced by the camera id (default {DEFAULT_TOPIC})")
    q.add_argument("--domain-id", type=int, default=0, help="ROS_DOMAIN_ID of the robot (default 0)")
    q.add_argument("--frame-id", help="header.frame_id (default: the camera id)")
    q.add_argument("--type-hash", help="the key's type hash (default: computed, RIHS01_… of vision_msgs 4.x)")
    q.add_argument("--max-wait-s", type=float, default=30.0,
                   help="publish a frame at the latest this many seconds after its tracks are known, with or "
                        "without categories (default 30; 0: at once)")
    q.add_argument("--no-liveliness", action="store_true",
                   help="do not declare rmw_zenoh's liveliness tokens (ros2 topic list will not show the topic)")
    q.add_argument("--duration", type=float, help="stop after this many seconds (default: Ctrl-C)")


def cmd_ros2(args) -> int:
    from rws.live import _cli_session
    session, keys = _cli_session(args)
    try:
        return Bridge(session, keys, args).run()
    finally:
        session.close()


class Bridge(PipelineWatcher):
    """Publishes every complete frame, once its tracks have categories (or waited long enough), to ROS 2."""

    def __init__(self, session, keys, args):
        super().__init__(session, keys, inbox_size=256)
        self.args = args
        self.hash = args.type_hash or type_hash()
        self.zid = str(session.info.zid())
        self.waiting = DetectionQueue(args.max_wait_s)
        self.published = 0
        self._publishers: dict[str, tuple] = {}
        self._tokens = []

    def publisher(self, camera: str):
        """The Zenoh publisher of ``camera``'s topic, with its GID and sequence counter (declared once)."""
        entry = self._publishers.get(camera)
        if entry is None:
            import zenoh
            topic = self.args.topic.replace("{camera}", camera)
            key = ros2_publish_key(topic, DETECTION2D_ARRAY, self.hash, self.args.domain_id)
            token = ros2_publisher_token(self.args.domain_id, self.zid, 0, len(self._publishers) + 1, NODE_NAME,
                                         topic, DETECTION2D_ARRAY, self.hash)
            if not self.args.no_liveliness:
                self._tokens.append(self.session.liveliness().declare_token(token))
            entry = [self.session.declare_publisher(key, reliability=zenoh.Reliability.RELIABLE), publisher_gid(token),
                     0]
            self._publishers[camera] = entry
            log.info("publishing %s on %s", topic, key)
        return entry

    def put(self, frame: JoinedFrame) -> None:
        entry = self.publisher(frame.segments.camera_id)
        entry[2] += 1
        message = detection_array(frame, self.categories, self.args.frame_id)
        entry[0].put(encode_detections(message), attachment=rmw_attachment(entry[2], time.time_ns(), entry[1]))
        self.published += 1

    def frame(self, frame: JoinedFrame) -> None:
        self.waiting.add(frame)

    def started(self) -> None:
        if not self.args.no_liveliness:     # after the subscribers: once the node is seen, it hears the pipeline
            self._tokens.append(self.session.liveliness().declare_token(
                ros2_node_token(self.args.domain_id, self.zid, 0, NODE_NAME)))
        print(f"rws ros2 publish: {self.args.topic} on domain {self.args.domain_id}, type hash {self.hash}",
              flush=True)

    def turn(self, refreshed: bool) -> None:
        for frame in self.waiting.ready(self.categories, time.monotonic()):
            self.put(frame)

    def finished(self) -> None:
        self.get_labels()
        for frame in self.waiting.ready(self.categories, time.monotonic(), flush=True):
            self.put(frame)

    def run(self) -> int:
        try:
            self.watch(self.args.duration)
        finally:
            for token in self._tokens:
                token.undeclare()
        print(f"rws ros2 publish: {self.published} Detection2DArray messages; lost {self.lost + self.waiting.dropped}"
              f" (inbox full or waited too many), unpaired {self.join.dropped + self.join.mismatched}, "
              f"rejected {self.rejected}", flush=True)
        return 0

