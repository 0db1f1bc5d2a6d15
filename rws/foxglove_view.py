"""`rws view`: what rws sees, live in Foxglove (a WebSocket server of the ``foxglove-sdk`` package).

A client of a running pipeline, like `rws labels`. It subscribes to the segmenter's ``segments`` (colour and
masks), the tracker's ``tracks`` and the grapher's label refreshes, and serves, on ``ws://HOST:8765``, with
Foxglove's well-known schemas (protobuf):

=============================  ========================  ====================================================
topic                          schema                    what
=============================  ========================  ====================================================
``/rws/<camera>/image``        foxglove.CompressedImage  the colour image, the segmenter's JPEG forwarded as is
``/rws/<camera>/masks``        foxglove.ImageAnnotations each mask's outline, filled with its category's colour
``/rws/<camera>/tracks``       foxglove.ImageAnnotations each mask's box and ``<category> <track>`` (``?``:
                                                         the track has no category yet)
``/rws/labels``                JSON (rws.Labels)         the current category (and score) of each track
``/rws/categories``            foxglove.CompressedImage  a mosaic: one row of example crops per category
=============================  ========================  ====================================================

A track has a category once its sequence closed and a refresh labelled it, so the live view colours a track
(grey until then) from the next frame on that shows it; `rws export --foxglove` writes the same topics with
the final labels for every frame. ``deploy/foxglove-layout.json`` is a Foxglove layout of these topics (camera
``cam0``, the recorder's default).

Cheap by construction: Zenoh's callbacks only queue payloads (a full queue drops and counts, it never blocks the
pipeline's publishers); the colour is forwarded, not re-encoded; masks become polygons only while a Foxglove
client subscribes to them, and colour is decoded for crops only while one subscribes to ``/rws/categories``.
"""
from __future__ import annotations

import json
import time
from collections import OrderedDict

import cv2
import numpy as np

from common.codec import MessageError, unpack_array
from rws.live_join import JoinedFrame, TrackCategories, category_color
from rws.live_watch import PipelineWatcher

IMAGE_TOPIC = "/rws/{camera}/image"
MASKS_TOPIC = "/rws/{camera}/masks"
TRACKS_TOPIC = "/rws/{camera}/tracks"
LABELS_TOPIC = "/rws/labels"
CATEGORIES_TOPIC = "/rws/categories"
LABELS_SCHEMA = {"title": "rws.Labels", "type": "object", "properties": {
    "model_version": {"type": "integer"}, "n_categories": {"type": "integer"},
    "category_sizes": {"type": "array", "items": {"type": "integer"}},
    "tracks": {"type": "array", "items": {"type": "object", "properties": {
        "track": {"type": "string"}, "camera": {"type": "string"}, "video": {"type": "string"},
        "category": {"type": "integer"}, "score": {"type": "number"}}}}}}
CROP = 64               # side of an example crop in the mosaic
EXAMPLES = 8            # crops per category
JPEG_QUALITY = 85


# ---------------------------------------------------------------- foxglove messages

def _timestamp(ns: int):
    from foxglove.messages import Timestamp
    return Timestamp(sec=int(ns // 1_000_000_000), nsec=int(ns % 1_000_000_000))


def _color(rgb: tuple[int, int, int], alpha: float = 1.0):
    from foxglove.messages import Color
    return Color(r=rgb[0] / 255, g=rgb[1] / 255, b=rgb[2] / 255, a=alpha)


def mask_polygon(box: tuple[int, int, int, int], mask: np.ndarray) -> np.ndarray:
    """The outline of a box-cropped mask as (n, 2) image coordinates (pixel corners; its largest part)."""
    contours, _ = cv2.findContours(np.ascontiguousarray(mask, dtype=np.uint8), cv2.RETR_EXTERNAL,
                                   cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return np.zeros((0, 2))
    outline = max(contours, key=cv2.contourArea).reshape(-1, 2).astype(np.float64)
    return outline + np.array([box[0], box[1]], dtype=np.float64) + 0.5   # pixel centres


def frame_annotations(frame: JoinedFrame, categories: TrackCategories) -> tuple:
    """(masks, tracks) ImageAnnotations of one joined frame, coloured by each track's category."""
    from foxglove.messages import ImageAnnotations, Point2, PointsAnnotation, PointsAnnotationType, TextAnnotation
    stamp = _timestamp(frame.segments.timestamp_ns)
    masks, boxes, texts = [], [], []
    for segment, track_id in zip(frame.segments.segments, frame.track_ids):
        label = categories.get(track_id)
        rgb = category_color(label[0] if label else None)
        polygon = mask_polygon(segment.box, segment.mask)
        masks.append(PointsAnnotation(timestamp=stamp, type=PointsAnnotationType.LineLoop,
                                      points=[Point2(x=float(x), y=float(y)) for x, y in polygon],
                                      outline_color=_color(rgb), fill_color=_color(rgb, 0.35), thickness=1.0))
        x0, y0, x1, y1 = (float(v) for v in segment.box)
        boxes.append(PointsAnnotation(timestamp=stamp, type=PointsAnnotationType.LineLoop,
                                      points=[Point2(x=x0, y=y0), Point2(x=x1, y=y0), Point2(x=x1, y=y1),
                                              Point2(x=x0, y=y1)],
                                      outline_color=_color(rgb), thickness=2.0))
        texts.append(TextAnnotation(timestamp=stamp, position=Point2(x=x0, y=max(y0 - 2.0, 10.0)),
                                    text=f"{label[0] if label else '?'} {track_id or '-'}", font_size=11.0,
                                    text_color=_color((255, 255, 255)), background_color=_color(rgb, 0.7)))
    return (ImageAnnotations(timestamp=stamp, points=masks),
            ImageAnnotations(timestamp=stamp, points=boxes, texts=texts))


def compressed_image(packed: dict, timestamp_ns: int, frame_id: str):
    """The colour as a foxglove CompressedImage: a JPEG forwarded as is, anything else encoded as JPEG."""
    from foxglove.messages import CompressedImage
    if packed.get("codec") == "jpeg" and isinstance(packed.get("data"), bytes):
        data = packed["data"]
    else:
        data = jpeg(unpack_array(packed, "color", expect_ndim=3, expect_dtype="uint8"))
    return CompressedImage(timestamp=_timestamp(timestamp_ns), frame_id=frame_id, data=data, format="jpeg")


def jpeg(rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR),
                           [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise ValueError("OpenCV could not encode a JPEG")
    return buf.tobytes()


def crop_thumbnail(color: np.ndarray, box: tuple[int, int, int, int]) -> np.ndarray:
    x0, y0, x1, y1 = box
    return cv2.resize(color[y0:y1, x0:x1], (CROP, CROP), interpolation=cv2.INTER_AREA)


def category_mosaic(examples: dict[int, list[np.ndarray]]) -> np.ndarray:
    """One row per category (ascending): a bar of its colour with its id, then up to EXAMPLES crops."""
    rows = []
    for category in sorted(examples):
        row = np.zeros((CROP, CROP // 2 + EXAMPLES * CROP, 3), np.uint8)
        row[:, :CROP // 2] = category_color(category)
        cv2.putText(row, str(category), (2, CROP // 2 + 5), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
        for i, crop in enumerate(examples[category][:EXAMPLES]):
            row[:, CROP // 2 + i * CROP:CROP // 2 + (i + 1) * CROP] = crop
        rows.append(row)
    return np.concatenate(rows) if rows else np.zeros((CROP, CROP // 2 + EXAMPLES * CROP, 3), np.uint8)


def labels_message(categories: TrackCategories) -> dict:
    table = categories.table
    if table is None:
        return {"model_version": 0, "n_categories": 0, "category_sizes": [], "tracks": []}
    tracks = [{"track": s, "camera": c, "video": v, "category": int(k), "score": categories.get(s)[1]}
              for s, c, v, k in zip(table.sequence_ids, table.camera_ids, table.video_ids, table.labels)]
    sizes = np.bincount(table.labels, minlength=table.n_categories).tolist() if len(table) else []
    return {"model_version": int(table.model_version), "n_categories": int(table.n_categories),
            "category_sizes": sizes, "tracks": tracks}


class Channels:
    """The foxglove channels, per camera made at its first frame, on ``context`` (None: the SDK's global one)."""

    def __init__(self, context=None):
        import foxglove
        from foxglove.channels import CompressedImageChannel
        self.context = context
        self._cameras: dict[str, tuple] = {}
        self.labels = foxglove.Channel(LABELS_TOPIC, schema=foxglove.Schema(
            name="rws.Labels", encoding="jsonschema", data=json.dumps(LABELS_SCHEMA).encode()),
            message_encoding="json", context=context)
        self.categories = CompressedImageChannel(CATEGORIES_TOPIC, context=context)

    def camera(self, camera: str) -> tuple:
        """(image, masks, tracks) channels of ``camera``."""
        channels = self._cameras.get(camera)
        if channels is None:
            from foxglove.channels import CompressedImageChannel, ImageAnnotationsChannel
            channels = (CompressedImageChannel(IMAGE_TOPIC.format(camera=camera), context=self.context),
                        ImageAnnotationsChannel(MASKS_TOPIC.format(camera=camera), context=self.context),
                        ImageAnnotationsChannel(TRACKS_TOPIC.format(camera=camera), context=self.context))
            self._cameras[camera] = channels
        return channels


class Examples:
    """The latest crop of each track (at most ``max_tracks``, oldest forgotten first)."""

    def __init__(self, max_tracks: int = 2000):
        self.max_tracks = max_tracks
        self._crops: OrderedDict[str, np.ndarray] = OrderedDict()

    def add(self, track_id: str, crop: np.ndarray) -> None:
        self._crops[track_id] = crop
        self._crops.move_to_end(track_id)
        while len(self._crops) > self.max_tracks:
            self._crops.popitem(last=False)

    def by_category(self, categories: TrackCategories) -> dict[int, list[np.ndarray]]:
        out: dict[int, list[np.ndarray]] = {}
        for track_id in reversed(self._crops):        # the most recent tracks first
            label = categories.get(track_id)
            if label is not None and len(out.setdefault(label[0], [])) < EXAMPLES:
                out[label[0]].append(self._crops[track_id])
        return out


# ---------------------------------------------------------------- rws view

def add_view_parser(sub) -> None:
    from common.zenoh_session import add_zenoh_arguments
    p = sub.add_parser("view", help="a live Foxglove view of a running pipeline (WebSocket server)",
                       description="Serve the colour images, masks, tracks coloured by category, each track's "
                                   "category and example crops per category to Foxglove on ws://HOST:PORT; open "
                                   "deploy/foxglove-layout.json in Foxglove.")
    add_zenoh_arguments(p)
    p.add_argument("--host", default="127.0.0.1", help="address to serve on (default 127.0.0.1; 0.0.0.0: every "
                                                       "interface, unauthenticated)")
    p.add_argument("--port", type=int, default=8765, help="WebSocket port (default 8765; 0: a free one)")
    p.add_argument("--nice", type=int, default=10, help="lower the viewer's CPU priority by this much (default 10, "
                                                        "as rws up's grapher and trainer): on a busy machine the "
                                                        "view drops frames rather than slowing the pipeline")
    p.add_argument("--duration", type=float, help="stop after this many seconds (default: Ctrl-C)")


def cmd_view(args) -> int:
    import os
    from rws.live import _cli_session
    if args.nice:
        os.nice(args.nice)
    try:
        import foxglove
    except ImportError:
        raise ValueError("rws view needs the foxglove-sdk package: pip install -e '.[viewer]'") from None
    session, keys = _cli_session(args)
    server = foxglove.start_server(name="rws", host=args.host, port=args.port)
    try:
        print(f"rws view: Foxglove WebSocket server on ws://{args.host}:{server.port} (namespace "
              f"{keys.namespace!r}); open deploy/foxglove-layout.json in Foxglove", flush=True)
        return Viewer(session, keys, Channels()).run(args.duration)
    finally:
        server.stop()
        session.close()


class Viewer(PipelineWatcher):
    """Logs every complete frame, the labels and the category mosaic to the foxglove channels."""

    def __init__(self, session, keys, channels: Channels):
        super().__init__(session, keys, inbox_size=64)
        self.channels = channels
        self.examples = Examples()
        self.frames = 0
        self._next_repeat = 0.0

    def segments(self, message, packed: dict) -> None:
        image = self.channels.camera(message.camera_id)[0]
        if image.has_sinks():
            image.log(compressed_image(packed, message.timestamp_ns, message.camera_id),
                      log_time=message.timestamp_ns)

    def frame(self, frame: JoinedFrame) -> None:
        self.frames += 1
        _, masks, tracks = self.channels.camera(frame.segments.camera_id)
        if masks.has_sinks() or tracks.has_sinks():
            mask_notes, track_notes = frame_annotations(frame, self.categories)
            stamp = frame.segments.timestamp_ns
            masks.log(mask_notes, log_time=stamp)
            tracks.log(track_notes, log_time=stamp)
        if self.channels.categories.has_sinks() and any(frame.track_ids):
            try:
                color = unpack_array(frame.packed_color, "color", expect_ndim=3, expect_dtype="uint8")
            except MessageError:
                return
            for segment, track_id in zip(frame.segments.segments, frame.track_ids):
                if track_id:
                    self.examples.add(track_id, crop_thumbnail(color, segment.box))

    def publish_labels(self) -> None:
        now = time.time_ns()
        if self.channels.labels.has_sinks():
            self.channels.labels.log(labels_message(self.categories), log_time=now)
        if self.channels.categories.has_sinks():
            from foxglove.messages import CompressedImage
            self.channels.categories.log(CompressedImage(
                timestamp=_timestamp(now), frame_id="categories",
                data=jpeg(category_mosaic(self.examples.by_category(self.categories))), format="jpeg"), log_time=now)

    def turn(self, refreshed: bool) -> None:
        # at once after new labels, and again every 2 s for panels opened since
        if refreshed or time.monotonic() >= self._next_repeat:
            self._next_repeat = time.monotonic() + 2.0
            self.publish_labels()

    def run(self, duration: float | None = None) -> int:
        self.watch(duration)
        print(f"rws view: {self.frames} frames shown; lost {self.lost} (queue full), unpaired "
              f"{self.join.dropped + self.join.mismatched}, rejected {self.rejected}", flush=True)
        return 0
