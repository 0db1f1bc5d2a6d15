"""`rws export RESULTS --foxglove OUT.mcap`: a recording with the labels of an `rws eval` run, for Foxglove offline.

The results JSON keeps, per segmentation mode, what the default method found: ``default_labels.sequences``
(sequence id -> category). The masks behind those ids are rebuilt the way `rws eval` built them: the
recording's frames in order, masks from the ground truth (``given``) or the depth segmenter with its default
parameters (``auto``), linked by the same tracker (box IoU >= 0.3, one missed frame, sequences of at least
``--min-sequence-length`` masks), so the ids come out the same; an id the results do not know stays
uncategorised and is counted. No features are computed. The MCAP file holds the topics `rws view` serves
(rws.foxglove_view), every frame's masks and tracks coloured by their final category, and the labels and the
category mosaic once, at the first frame's time, so the layout in deploy/ opens it as it shows a live pipeline.
"""
from __future__ import annotations

import json
import os

import numpy as np

from common.types import Frame, GroundTruth, Segment
from common.wire import LabelTable, SegmentsMessage
from rws.foxglove_view import (Channels, Examples, category_mosaic, compressed_image, crop_thumbnail,
                               frame_annotations, jpeg, labels_message)
from rws.live_join import JoinedFrame, TrackCategories


def add_export_parser(sub) -> None:
    from services.tracker.tracking import MIN_TRACK_LENGTH
    p = sub.add_parser("export", help="write a recording with the labels of an rws eval run (Foxglove MCAP)",
                       description="`rws export RESULTS.json --foxglove OUT.mcap`: the recording an `rws eval` "
                                   "run read, with its default method's categories, as an MCAP file of Foxglove's "
                                   "well-known schemas (the topics of `rws view`).")
    p.add_argument("results", help="the --json file of an rws eval run")
    p.add_argument("--foxglove", required=True, metavar="OUT.mcap", help="MCAP file to write")
    p.add_argument("--recording", help="the MCAP recording (default: the one the results name)")
    p.add_argument("--seg", choices=["given", "auto"],
                   help="which segmentation's labels (default: auto where the results have it, else given)")
    p.add_argument("--camera", default="cam0", help="camera id of the topics (default cam0, as the layout)")
    p.add_argument("--min-sequence-length", type=int, default=MIN_TRACK_LENGTH,
                   help=f"the value the eval run used (default {MIN_TRACK_LENGTH}, rws eval's)")
    p.add_argument("--force", action="store_true", help="overwrite OUT.mcap")


def cmd_export(args) -> int:
    counts = export_foxglove(args.results, args.foxglove, args.seg, args.recording, args.camera,
                             args.min_sequence_length, args.force)
    print(f"wrote {args.foxglove}: {counts['frames']} frames, {counts['masks']} masks, {counts['sequences']} "
          f"sequences of which {counts['labelled']} have a category from the results "
          f"({counts['unknown_in_results']} of the results' sequences not found in the recording)")
    return 0


def _given_segments(frame: Frame, gt: GroundTruth | None) -> tuple[list[Segment], list[int]]:
    if gt is None:
        return [], []
    segments, instances = [], []
    for instance in np.unique(gt.instance_mask):
        if instance == 0:
            continue
        segment = Segment.from_full_mask(frame.video_id, frame.index, gt.instance_mask == instance)
        if segment is not None:
            segments.append(segment)
            instances.append(int(instance))
    return segments, instances


def export_foxglove(results_path: str, out: str, segmentation: str | None = None, recording: str | None = None,
                    camera: str = "cam0", min_sequence_length: int | None = None, overwrite: bool = False) -> dict:
    import foxglove
    from common.recording import ReadStats, iter_recording
    from services.segmenter.segment import SegmenterParams, segment_frame
    from services.tracker.tracking import MIN_TRACK_LENGTH, VideoTracks
    with open(results_path) as f:
        results = json.load(f)
    modes = results.get("modes") or {}
    segmentation = segmentation or ("auto" if "auto" in modes else "given")
    default = (modes.get(segmentation) or {}).get("default_labels")
    if not default or not default.get("sequences"):
        raise ValueError(f"{results_path} holds no default_labels for {segmentation} segmentation "
                         f"(modes: {', '.join(modes) or 'none'})")
    recording = recording or results.get("recording")
    if not recording or not os.path.isfile(recording) or not recording.endswith(".mcap"):
        raise ValueError(f"{recording!r} is not an MCAP recording: rws export reads the recording rws eval read "
                         "(pass --recording)")
    if os.path.exists(out) and not overwrite:
        raise ValueError(f"{out} exists (--force to overwrite)")
    known = {str(s): int(k) for s, k in default["sequences"].items()}
    ids = sorted(known)
    n_categories = int(results.get("n_categories") or (max(known.values()) + 1))
    categories = TrackCategories()
    categories.update(LabelTable(0, 0.0, n_categories, ids, [camera] * len(ids),
                                 [i.split("/", 1)[0] for i in ids], np.array([known[i] for i in ids], np.int64),
                                 np.zeros(len(ids), np.int64), None, len(ids)))
    min_length = MIN_TRACK_LENGTH if min_sequence_length is None else min_sequence_length
    params = SegmenterParams()
    counts = {"frames": 0, "masks": 0, "sequences": 0, "labelled": 0}
    found: set[str] = set()
    context = foxglove.Context()
    writer = foxglove.open_mcap(out, allow_overwrite=overwrite, context=context)
    channels = Channels(context)
    examples, best_area = Examples(max_tracks=10 ** 6), {}
    first_stamp: list[int] = []
    video: dict = {}

    def flush() -> None:
        """Write the buffered video: every sequence of it has closed, so every mask's track is known."""
        if not video:
            return
        track_of: dict[int, str] = {}
        for sequence, _ in video["closed"] + video["tracks"].finish():
            counts["sequences"] += 1
            found.add(sequence.sequence_id)
            counts["labelled"] += sequence.sequence_id in known
            for segment in sequence.segments:
                track_of[id(segment)] = sequence.sequence_id
        image, masks, tracks = channels.camera(camera)
        for stamp, color, segments in video["frames"]:
            track_ids = [track_of.get(id(s), "") for s in segments]
            image.log(compressed_image({"codec": "jpeg", "data": jpeg(color)}, stamp, camera), log_time=stamp)
            joined = JoinedFrame(SegmentsMessage(camera, video["id"], 0, stamp, color, segments), {}, track_ids, 0.0)
            mask_notes, track_notes = frame_annotations(joined, categories)
            masks.log(mask_notes, log_time=stamp)
            tracks.log(track_notes, log_time=stamp)
            for segment, track_id in zip(segments, track_ids):
                area = int(segment.mask.sum())
                if track_id and area > best_area.get(track_id, -1):     # each track's largest view
                    best_area[track_id] = area
                    examples.add(track_id, crop_thumbnail(color, segment.box))
        video.clear()

    try:
        for frame, gt in iter_recording(recording, segmentation == "given", ReadStats()):
            if video and video["id"] != frame.video_id:
                flush()
            if not video:
                video.update(id=frame.video_id, tracks=VideoTracks(frame.video_id, 0.3, 1, min_length,
                                                                   join_touching=segmentation == "auto"), closed=[],
                             frames=[])
            # the frames rws eval skips (collect_masks) are shown without masks and not fed to the tracker
            usable = frame.color.size > 0 and (
                gt is not None if segmentation == "given" else
                frame.depth_mm is not None and frame.intrinsics is not None and bool(np.any(frame.depth_mm > 0)))
            segments = []
            if usable:
                segments, instances = (_given_segments(frame, gt) if segmentation == "given"
                                       else (segment_frame(frame, params), None))
                video["closed"] += video["tracks"].add(frame.index, segments, [None] * len(segments), instances)
            video["frames"].append((frame.timestamp_ns, frame.color, segments))
            counts["frames"] += 1
            counts["masks"] += len(segments)
            if not first_stamp:
                first_stamp.append(frame.timestamp_ns)
        flush()
        stamp = first_stamp[0] if first_stamp else 0
        channels.labels.log(labels_message(categories), log_time=stamp)
        from foxglove.messages import CompressedImage
        from rws.foxglove_view import _timestamp
        channels.categories.log(CompressedImage(timestamp=_timestamp(stamp), frame_id="categories",
                                                data=jpeg(category_mosaic(examples.by_category(categories))),
                                                format="jpeg"), log_time=stamp)
    finally:
        writer.close()
    counts["unknown_in_results"] = len(set(known) - found)
    if counts["labelled"] == 0:
        raise ValueError(f"none of the {counts['sequences']} sequences rebuilt from {recording} is in the results: "
                         "another recording, segmentation or --min-sequence-length than the eval run's?")
    return counts
