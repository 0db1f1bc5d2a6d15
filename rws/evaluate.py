"""Offline evaluation: every stage of the paper on one recording, and the paper's tables.

``collect_masks`` streams a recording through segmentation (given or
automatic), tracking and feature extraction, keeping only what the methods
need (features, sequence and video of each mask, ground truth for scoring,
a thumbnail for the report). ``run_methods`` then scores features + k-means
and the five triplet-trained variants over several seeds, and
``matching_scores`` reproduces Table II.
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import asdict, dataclass, field

import cv2
import numpy as np
from scipy.spatial.distance import cdist
from tqdm import tqdm

from common.descriptors import carries_shape, split_mid_level
from common.metrics import best_f_beta, clustering_scores
from common.types import Frame, GroundTruth, Segment, Sequence, Triplets
from services.featurizer.crops import crop_segment
from services.featurizer.extractors import FeatureExtractor
from services.grapher.builder import SequenceGraph, build_graph, ours_graph
from services.grapher.graph import viewpoint_centroids, viewpoint_distance
from services.grapher.labels import category_labels, label_masks
from services.grapher.partition import estimate_categories
from services.grapher.sampling import (mask_triplets, partial_tracks, random_walk_triplets, tracking_triplets,
                                       transitive_triplets, without_partial_tracks)
from services.segmenter.quality import (WorstFrames, assign_instances, combine_by_size, combine_quality,
                                        per_frame_summary, quality_by_size, quality_per_frame, segmentation_quality)
from services.segmenter.segment import SegmenterParams, segment_frame
from services.segmenter.shape import segment_shape_columns
from services.tracker.tracking import MIN_TRACK_LENGTH, VideoTracks
from services.trainer.baselines import dec_labels, deepcluster_labels
from services.trainer.projection import TrainParams, embed, train_projection
from rws.params import MethodParams  # noqa: F401  (defined beside the flags, without torch)

log = logging.getLogger(__name__)

# the paper's Table I rows first, in its order (their numbers stay comparable run to run), then the rows added since;
# DEFAULT_METHOD is what the live grapher serves
METHODS = ("kmeans", "tracking", "transitive", "rws-binary", "rws-weighted", "rws-standard-triplet",
           "dec", "deepcluster", "features-sequence-spectral", "rws-sequence-spectral")
DEFAULT_METHOD = "rws-sequence-spectral"
MATCHING_METHODS = ("mean-feature-distance", "top-ten-nearest-viewpoints", "cut-sequence-matching",
                    "viewpoint-matching")
THUMBNAIL = 48
CACHE_VERSION = 4   # 2: the segmentation's failure tiles are kept with the masks; 3: and their mid-level columns;
# 4: and their depth-shape columns


@dataclass
class MaskSet:
    """Every kept mask of a recording, as parallel arrays.

    ``category`` and ``instance`` are ground truth, -1 where a mask covers no
    annotated object (automatic segmentation of clutter); only evaluation
    reads them.
    """

    features: np.ndarray          # (n, d) float32: Phi
    sequence_index: np.ndarray    # (n,) int64, into sequence_ids
    video_index: np.ndarray       # (n,) int64, into video_ids
    frame_index: np.ndarray       # (n,) int64
    category: np.ndarray          # (n,) int64, -1 = no ground truth
    instance: np.ndarray          # (n,) int64, -1 = no ground truth
    thumbnails: np.ndarray        # (n, THUMBNAIL, THUMBNAIL, 3) uint8
    sequence_ids: list[str]
    video_ids: list[str]
    skipped: dict[str, int] = field(default_factory=dict)
    segmentation: dict | None = None
    # automatic segmentation: the worst frames drawn (services.segmenter.quality.failure_tile), in the order of
    # segmentation["failures"], which says which frames they are
    failure_tiles: list[np.ndarray] = field(default_factory=list)
    # (n, m) float32: the mid-level columns that came after Phi (common.descriptors); (n, 0) where there are none
    mid_level: np.ndarray | None = None
    # (n, SHAPE_COLUMNS) float32: each mask's depth-shape columns (services.segmenter.shape; flag 0 where the mask
    # had too little depth); (n, 0) where none were computed (no depth, an extractor without a listed layout)
    shape: np.ndarray | None = None

    def __post_init__(self) -> None:
        for name, said in (("mid_level", "mid-level"), ("shape", "depth-shape")):
            if getattr(self, name) is None:
                setattr(self, name, np.zeros((len(self.features), 0), dtype=np.float32))
            if len(getattr(self, name)) != len(self.features):
                raise ValueError(f"{len(getattr(self, name))} {said} rows for {len(self.features)} masks")

    @property
    def video_of_sequence(self) -> np.ndarray:
        out = np.zeros(len(self.sequence_ids), dtype=np.int64)
        out[self.sequence_index] = self.video_index
        return out

    def sequence_category(self) -> np.ndarray:
        """Majority ground-truth category of each sequence (-1 if none of its masks has one)."""
        out = np.full(len(self.sequence_ids), -1, dtype=np.int64)
        for s in range(len(self.sequence_ids)):
            cats = self.category[(self.sequence_index == s) & (self.category >= 0)]
            if len(cats):
                out[s] = np.bincount(cats).argmax()
        return out

    def save(self, path: str) -> None:
        np.savez(path, features=self.features, sequence_index=self.sequence_index,
                 video_index=self.video_index, frame_index=self.frame_index, category=self.category,
                 instance=self.instance, thumbnails=self.thumbnails, mid_level=self.mid_level, shape=self.shape,
                 meta=json.dumps({"sequence_ids": self.sequence_ids, "video_ids": self.video_ids,
                                  "skipped": self.skipped, "segmentation": self.segmentation}),
                 **{f"failure_tile_{i}": tile for i, tile in enumerate(self.failure_tiles)})

    @classmethod
    def load(cls, path: str) -> "MaskSet":
        with np.load(path) as z:
            meta = json.loads(str(z["meta"]))
            tiles = [z[f"failure_tile_{i}"] for i in range(sum(k.startswith("failure_tile_") for k in z.files))]
            return cls(z["features"], z["sequence_index"], z["video_index"], z["frame_index"], z["category"],
                       z["instance"], z["thumbnails"], meta["sequence_ids"], meta["video_ids"],
                       meta["skipped"], meta["segmentation"], tiles,
                       z["mid_level"] if "mid_level" in z.files else None,
                       z["shape"] if "shape" in z.files else None)


@dataclass
class _OpenVideo:
    """A video being read: its tracks (each mask's payload is (crop, thumbnail, category, instance, depth-shape
    columns or None)) and the
    sequences closed so far, featurized together when the video ends."""

    tracks: VideoTracks
    closed: list[tuple[Sequence, list]] = field(default_factory=list)


def _gt_segments(frame: Frame, gt: GroundTruth) -> list[tuple[Segment, int]]:
    out = []
    for instance in np.unique(gt.instance_mask):
        if instance == 0:
            continue
        segment = Segment.from_full_mask(frame.video_id, frame.index, gt.instance_mask == instance)
        if segment is not None:
            out.append((segment, int(instance)))
    return out


class NoMasksError(ValueError):
    """Nothing in the input made a usable mask sequence."""


class _Counter(dict):
    def add(self, reason: str, n: int = 1) -> None:
        self[reason] = self.get(reason, 0) + n


def collect_masks(frames: Iterable[tuple[Frame, GroundTruth | None]], segmentation: str,
                  extractor: FeatureExtractor, segmenter_params: SegmenterParams | None = None,
                  min_iou: float = 0.3, max_gap: int = 1, min_sequence_length: int = MIN_TRACK_LENGTH,
                  crop_context: float = 0.1, track_by_instance: bool = False, progress: bool = False,
                  total_frames: int | None = None, join_touching: bool = True) -> MaskSet:
    """Segment, track and featurize a stream of (frame, ground truth) pairs.

    segmentation : "given" takes masks from the ground truth; "auto" runs the
        depth segmenter and uses the ground truth only to label masks.
    track_by_instance : with given segmentation, link masks by their ground-truth
        instance instead of box IoU; for data sets where a video is one tracked
        object (CORe50, RGB-D Object), so tracking is skipped as in the paper.
    join_touching : with automatic segmentation, join the tracks of one video
        that touch in most of their shared frames (the parts of one object;
        services.tracker.tracking.touching_groups), as the live tracker does.
    min_sequence_length : shorter tracked sequences (a mask seen in a few frames
        is usually clutter or a segmentation flicker) are dropped and counted;
        with ``track_by_instance`` the data set's own sequences need only 2 frames.
    Each mask's depth-shape columns (services.segmenter.shape) are computed
    from the frame's depth, as the live segmenter does, where the extractor's
    layout carries them (common.descriptors.carries_shape); all 0 for a frame
    without depth.
    Frames that cannot be used (no depth for "auto", no ground truth for
    "given", no valid depth pixel) are skipped and counted in ``skipped``.
    """
    if segmentation not in ("given", "auto"):
        raise ValueError(f"segmentation must be 'given' or 'auto', got {segmentation!r}")
    if track_by_instance and segmentation != "given":
        raise ValueError("track_by_instance needs given segmentation")
    segmenter_params = segmenter_params or SegmenterParams()
    skipped = _Counter()
    states: dict[str, _OpenVideo] = {}
    pending_crops: list[np.ndarray] = []
    features: list[np.ndarray] = []
    rows: list[tuple[int, int, int, int, int]] = []  # sequence, video, frame, category, instance
    shapes: list[np.ndarray] = []
    # depth-shape columns ride with the listed layouts' features, as the live featurizer appends them
    with_shape = carries_shape(extractor.name)
    thumbnails: list[np.ndarray] = []
    sequence_ids: list[str] = []
    video_ids: list[str] = []
    quality_segments: list[list[Segment]] = []
    quality_masks: list[np.ndarray] = []
    quality_parts: list[dict] = []
    size_parts: list[dict] = []
    frame_recall: list[np.ndarray] = []
    frame_precision: list[np.ndarray] = []
    worst_frames = WorstFrames(n=3)

    # an extractor that can submit (rws.distributed) runs its batches elsewhere while this loop goes on;
    # the futures are read back in order at the end
    submit = getattr(extractor, "submit", None)

    def flush_features(force: bool = False) -> None:
        while pending_crops and (force or len(pending_crops) >= 256):
            batch, pending_crops[:] = pending_crops[:256], pending_crops[256:]
            features.append(submit(batch) if submit is not None else extractor.extract(batch))

    shortest = min(min_sequence_length, 2) if track_by_instance else min_sequence_length

    def close(video_id: str) -> None:
        state = states.pop(video_id)
        state.closed.extend(state.tracks.finish())
        if state.tracks.dropped_short:
            skipped.add(f"sequences shorter than {shortest} frames", state.tracks.dropped_short)
        video = len(video_ids)
        video_ids.append(video_id)
        for sequence, payloads in state.closed:
            s = len(sequence_ids)
            sequence_ids.append(sequence.sequence_id)
            for segment, (crop, thumb, category, instance, shape) in zip(sequence.segments, payloads):
                pending_crops.append(crop)
                thumbnails.append(thumb)
                if with_shape:
                    shapes.append(shape)
                rows.append((s, video, segment.frame_index, category, instance))
        flush_features()

    def flush_quality() -> None:
        if quality_segments:
            quality_parts.append(segmentation_quality(quality_segments, quality_masks))
            size_parts.append(quality_by_size(quality_segments, quality_masks))
            per_frame = quality_per_frame(quality_segments, quality_masks)
            frame_recall.append(per_frame["recall"])
            frame_precision.append(per_frame["precision"])
            quality_segments.clear()
            quality_masks.clear()

    iterator = tqdm(frames, total=total_frames, desc=f"masks ({segmentation} segmentation)", unit="frame",
                    disable=not progress)
    n_frames = 0
    for frame, gt in iterator:
        n_frames += 1
        if frame.video_id not in states:
            for other in list(states):
                close(other)
            if frame.video_id in video_ids:
                log.warning("video %s resumes after another video; its later frames form new sequences",
                            frame.video_id)
            states[frame.video_id] = _OpenVideo(VideoTracks(frame.video_id, min_iou, max_gap, shortest,
                                                            by_instance=track_by_instance,
                                                            join_touching=join_touching and segmentation == "auto"))
        state = states[frame.video_id]
        if frame.color.size == 0:
            skipped.add("empty frames")
            continue
        if segmentation == "given":
            if gt is None:
                skipped.add("frames without ground-truth masks (given segmentation)")
                continue
            labelled = _gt_segments(frame, gt)
        else:
            if frame.depth_mm is None or frame.intrinsics is None:
                skipped.add("frames without depth or intrinsics (automatic segmentation)")
                continue
            if not np.any(frame.depth_mm > 0):
                skipped.add("frames without a valid depth reading")
                continue
            segments = segment_frame(frame, segmenter_params)
            labelled = [(s, assign_instances(s, gt.instance_mask) if gt is not None else 0) for s in segments]
            if gt is not None:
                quality_segments.append(segments)
                quality_masks.append(gt.instance_mask)
                worst_frames.add(frame.video_id, frame.index, frame.color, segments, gt.instance_mask)
                if len(quality_segments) >= 200:
                    flush_quality()
        payloads = []
        shape = (segment_shape_columns(frame, [s for s, _ in labelled]) if with_shape
                 else [None] * len(labelled))
        for (segment, instance), columns in zip(labelled, shape):
            crop = crop_segment(frame.color, segment, context=crop_context)
            thumb = cv2.resize(crop, (THUMBNAIL, THUMBNAIL), interpolation=cv2.INTER_AREA)
            category = gt.instance_category.get(instance, -1) if (gt is not None and instance > 0) else -1
            payloads.append((crop, thumb, int(category), int(instance) if instance > 0 else -1, columns))
        try:
            state.closed.extend(state.tracks.add(frame.index, [s for s, _ in labelled], payloads,
                                                 [i for _, i in labelled]))
        except ValueError as exc:
            skipped.add("frames out of order")
            log.warning("skipped a frame: %s", exc)
    for other in list(states):
        close(other)
    flush_features(force=True)
    flush_quality()
    if not rows:
        reasons = "; ".join(f"{n} {reason}" for reason, n in skipped.items())
        hint = ""
        short = skipped.get(f"sequences shorter than {shortest} frames")
        if short and len(skipped) == 1:
            hint = (f": all {short} tracked sequences had fewer than {shortest} frames (a video of one frame makes "
                    "no sequence; see --min-sequence-length)")
        raise NoMasksError(f"no usable mask sequence in {n_frames} frames with {segmentation} segmentation"
                           + (hint or (f" (skipped: {reasons})" if reasons else "")))
    table = np.array(rows, dtype=np.int64)
    if submit is not None:
        features = [future.result() for future in features]
    quality = combine_quality(quality_parts)
    worst = worst_frames.frames()
    if quality is not None:   # pooled, then per object size, the spread over the frames and the worst frames
        quality["by_size"] = combine_by_size(size_parts)
        quality["per_frame"] = per_frame_summary(np.concatenate(frame_recall), np.concatenate(frame_precision))
        quality["failures"] = [caption for caption, _ in worst]
    phi, mid_level = split_mid_level(np.concatenate(features).astype(np.float32), extractor.name)
    return MaskSet(np.ascontiguousarray(phi), table[:, 0], table[:, 1], table[:, 2], table[:, 3], table[:, 4],
                   np.stack(thumbnails), sequence_ids, video_ids, dict(skipped), quality, [tile for _, tile in worst],
                   np.ascontiguousarray(mid_level),
                   np.stack(shapes).astype(np.float32) if with_shape else None)


def _trained_embedding(masks: MaskSet, triplets: Triplets, params: TrainParams, seed: int) -> np.ndarray:
    """Gamma(Phi) of every mask, Gamma trained on the mask triplets drawn from ``triplets``."""
    mask_level = mask_triplets(triplets, masks.sequence_index, seed=seed)
    model, _ = train_projection(masks.features, mask_level, params)
    return embed(model, masks.features)


def method_labels(method: str, masks: MaskSet, graph: SequenceGraph, binary_graph: SequenceGraph,
                  n_categories: int, params: MethodParams, seed: int, trained: dict | None = None,
                  our_graph: SequenceGraph | None = None) -> np.ndarray:
    """Category label of every mask under one compared method, for one seed.

    ``graph`` is the paper's (on Phi); ``our_graph`` the one ours' triplets come
    from (builder.ours_graph; ``graph`` where None). ``trained`` (one dict per
    seed) keeps each trained Gamma(Phi); where ours walks the paper's graph,
    without false-negative cancelling (the default) and with no partial track
    (always so with given masks, or with ``--partial-track-share 0``)
    rws-sequence-spectral clusters the very embedding rws-weighted trains
    (same triplets, same seed), which is then trained once.
    """
    # the paper's rows train as the paper does; only ours may cancel false negatives (TrainParams says when) and
    # leaves partial tracks out of anchors and positives (GraphParams.partial_track_share)
    ours = method == "rws-sequence-spectral"
    our_graph = graph if our_graph is None else our_graph
    train = TrainParams(**{**asdict(params.train), "seed": seed,
                           "cancel_false_negatives": ours and params.train.cancel_false_negatives})
    n = params.n_triplets
    partial_left_out = False
    trained = {} if trained is None else trained
    if method == "kmeans":
        return category_labels(masks.features, n_categories, seed=seed, n_init=params.kmeans_n_init)
    if method == "dec":
        return dec_labels(masks.features, n_categories, seed=seed)
    if method == "deepcluster":
        return deepcluster_labels(masks.features, n_categories, seed=seed)
    if method == "features-sequence-spectral":   # the partition on Phi itself (and the mid-level columns): no graph
        return label_masks(masks.features, masks.sequence_index, n_categories, seed, "sequence-spectral",
                           partition=params.partition, graph_weights=graph.weights, mid_level=masks.mid_level,
                           shape=masks.shape)
    if method == "tracking":
        triplets = tracking_triplets(masks.video_of_sequence, n, seed=seed)
    elif method == "transitive":
        triplets = transitive_triplets(graph.weights, masks.video_of_sequence, n, seed=seed)
    elif method == "rws-binary":
        triplets = random_walk_triplets(binary_graph.walk, binary_graph.weights, n, seed, params.positive_self)
    elif method in ("rws-weighted", "rws-standard-triplet", "rws-sequence-spectral"):
        walked = our_graph if ours else graph
        triplets = random_walk_triplets(walked.walk, walked.weights, n, seed, params.positive_self)
        if method == "rws-standard-triplet":
            train.loss = "standard"
        if ours:
            partial = partial_tracks(np.bincount(masks.sequence_index), params.graph.partial_track_share)
            partial_left_out = bool(partial.any())
            triplets = without_partial_tracks(triplets, partial) if partial_left_out else triplets
    else:
        raise ValueError(f"unknown method {method!r}; choose from {', '.join(METHODS)}")
    # on the paper's graph, without cancelling and with no partial track left out, ours clusters the very Gamma
    # rws-weighted trains (same triplets, same seed): trained once
    shared = our_graph is graph and not train.cancel_false_negatives and not partial_left_out
    gamma = "rws-weighted" if ours and shared else method
    if gamma not in trained:
        trained[gamma] = _trained_embedding(masks, triplets, train, seed)
    if ours:
        # ours: Gamma on the paper's weighted-graph triplets less those of partial tracks (with
        # --cancel-false-negatives, likely false negatives left out in its second half), then the sequences
        # partitioned on Gamma beside the mid-level columns, each mask taking its sequence's label
        return label_masks(trained[gamma], masks.sequence_index, n_categories, seed, "sequence-spectral",
                           partition=params.partition, graph_weights=our_graph.weights, mid_level=masks.mid_level,
                           shape=masks.shape)
    return category_labels(trained[gamma], n_categories, seed=seed, n_init=params.kmeans_n_init)


def _summary(values: list[float]) -> dict:
    return {"mean": float(np.mean(values)), "std": float(np.std(values)), "runs": [float(v) for v in values]}


def run_methods(masks: MaskSet, n_categories: int | str, seeds: Iterable[int], params: MethodParams = MethodParams(),
                methods: Iterable[str] = METHODS, progress: bool = False, timings: dict | None = None,
                estimated: list | None = None, skipped: dict | None = None) -> tuple[dict, dict, SequenceGraph]:
    """Score each method over the seeds; returns (scores, labels and graph of the first seed).

    scores[method][metric] = {"mean", "std", "runs"} with ACC in percent.
    Only masks with a ground-truth category are scored; with none, the
    labels are still made and ``scores`` is empty. A method the data cannot
    serve (the tracking baselines need two videos) is left out with its
    reason in ``skipped``, instead of failing the others. ``n_categories``
    "auto": K is estimated for each seed from the features alone
    (services.grapher.partition.estimate_categories), every method of that
    seed uses it, and the estimates are appended to ``estimated``.
    """
    seeds = list(seeds)
    methods = list(methods)
    n_sequences = len(masks.sequence_ids)
    auto = n_categories == "auto"
    if not auto and n_categories > n_sequences:
        raise ValueError(f"K = {n_categories} categories is more than the {n_sequences} sequences found")
    scored = masks.category >= 0   # with none (a robot's own recording), the labels are made but not scored
    runs: dict[str, dict[str, list[float]]] = {m: {"acc": [], "ari": [], "nmi": []} for m in methods}
    first_labels: dict[str, np.ndarray] = {}
    first_graph: SequenceGraph | None = None
    timings = timings if timings is not None else {}
    cannot_run = skipped if skipped is not None else {}
    steps = tqdm(total=len(seeds) * len(methods), desc="methods", unit="run", disable=not progress)
    for seed in seeds:
        if auto:
            t0 = time.perf_counter()
            n_categories, _ = estimate_categories(masks.features, masks.sequence_index, seed=seed)
            timings.setdefault("estimate_categories_s", []).append(time.perf_counter() - t0)
            if estimated is not None:
                estimated.append(int(n_categories))
        t0 = time.perf_counter()
        graph = build_graph(masks.features, masks.sequence_index, params.graph, seed=seed)
        binary = graph.with_binary(True, params.graph.horizon)
        timings.setdefault("graph_s", []).append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        our_graph = (ours_graph(graph, masks.mid_level, masks.sequence_index, params.graph, seed=seed)
                     if DEFAULT_METHOD in methods else graph)
        our_graph_s = time.perf_counter() - t0   # counted in ours' time below
        first_graph = first_graph or graph
        trained: dict = {}
        for method in methods:
            if method in cannot_run:
                steps.update()
                continue
            t0 = time.perf_counter()
            try:
                labels = method_labels(method, masks, graph, binary, n_categories, params, seed, trained,
                                       our_graph)
            except ValueError as exc:
                cannot_run[method] = str(exc)
                log.warning("%s left out: %s", method, exc)
                steps.update()
                continue
            timings.setdefault(f"{method}_s", []).append(time.perf_counter() - t0
                                                         + (our_graph_s if method == DEFAULT_METHOD else 0.0))
            if scored.any():
                for metric, value in clustering_scores(masks.category[scored], labels[scored]).items():
                    runs[method][metric].append(value)
            first_labels.setdefault(method, labels)
            steps.update()
    steps.close()
    scores = {m: {metric: _summary(v) for metric, v in r.items()} for m, r in runs.items()
              if m not in cannot_run} if scored.any() else {}
    return scores, first_labels, first_graph


def sequence_distances(masks: MaskSet, method: str, n_viewpoints: int = 5, n_parts: int = 10,
                       seed: int = 0) -> np.ndarray:
    """(n_sequences, n_sequences) distances of one Table II matching method.

    - mean-feature-distance: L2 between the sequences' mean features.
    - top-ten-nearest-viewpoints: mean of the ten smallest L2 distances between
      the viewpoint centroids of the two sequences, without alignment.
    - cut-sequence-matching: each sequence cut evenly in time into ``n_parts``;
      mean L2 between the means of corresponding parts.
    - viewpoint-matching: ours, the mean optimal-assignment distance (W-).
    """
    n = len(masks.sequence_ids)
    f, s = masks.features, masks.sequence_index
    if method == "mean-feature-distance":
        means = np.stack([f[s == i].mean(axis=0) for i in range(n)])
        return cdist(means, means)
    if method in ("top-ten-nearest-viewpoints", "viewpoint-matching"):
        centroids = viewpoint_centroids(f, s, n, n_viewpoints, seed=seed)
        if method == "viewpoint-matching":
            return viewpoint_distance(centroids, "mean")
        flat = centroids.reshape(n * n_viewpoints, -1)
        pair = cdist(flat, flat).reshape(n, n_viewpoints, n, n_viewpoints).transpose(0, 2, 1, 3).reshape(n, n, -1)
        k = min(10, pair.shape[-1])
        return np.sort(pair, axis=-1)[..., :k].mean(axis=-1)
    if method == "cut-sequence-matching":
        parts = np.zeros((n, n_parts, f.shape[1]))
        for i in range(n):
            rows = f[np.flatnonzero(s == i)[np.argsort(masks.frame_index[s == i], kind="stable")]]
            edges = np.linspace(0, len(rows), n_parts + 1)
            for p in range(n_parts):
                lo = int(edges[p])
                hi = max(int(edges[p + 1]), lo + 1)
                parts[i, p] = rows[lo:min(hi, len(rows))].mean(axis=0) if lo < len(rows) else rows[-1]
        return np.mean([cdist(parts[:, p], parts[:, p]) for p in range(n_parts)], axis=0)
    raise ValueError(f"unknown matching method {method!r}")


def matching_scores(masks: MaskSet, beta: float = 0.5, seed: int = 0) -> dict:
    """Table II: best f_beta of "same category when distance <= threshold" per method.

    Pairs are all unordered pairs of sequences from different videos (two
    sequences of one video are always different objects) whose category is
    known.
    """
    category = masks.sequence_category()
    video = masks.video_of_sequence
    i, j = np.triu_indices(len(category), k=1)
    keep = (category[i] >= 0) & (category[j] >= 0) & (video[i] != video[j])
    i, j = i[keep], j[keep]
    same = category[i] == category[j]
    out = {}
    for method in MATCHING_METHODS:
        d = sequence_distances(masks, method, seed=seed)
        f, threshold = best_f_beta(d[i, j], same, beta)
        out[method] = {"f_beta": f, "threshold": threshold}
    return out


def feature_cache_key(source: str, segmentation: str, extractor: FeatureExtractor, extra: dict) -> str:
    """A key that changes whenever the recording or anything shaping the masks does."""
    stat = os.stat(source)
    blob = json.dumps({"path": os.path.abspath(source), "size": stat.st_size, "mtime": stat.st_mtime_ns,
                       "segmentation": segmentation, "extractor": extractor.name,
                       "extractor_config": getattr(extractor, "config", {}), "extra": extra,
                       "version": CACHE_VERSION}, sort_keys=True, default=str)
    return hashlib.sha1(blob.encode()).hexdigest()[:16]


def cached_masks(cache_dir: str | None, key: str, build: Callable[[], MaskSet]) -> tuple[MaskSet, bool]:
    """The MaskSet stored under ``key``, or build and store it. Returns (masks, came_from_cache)."""
    if cache_dir is None:
        return build(), False
    path = os.path.join(cache_dir, f"masks-{key}.npz")
    if os.path.exists(path):
        try:
            return MaskSet.load(path), True
        except (OSError, ValueError, KeyError) as exc:
            log.warning("ignoring an unreadable feature cache %s: %s", path, exc)
    masks = build()
    os.makedirs(cache_dir, exist_ok=True)
    tmp = path + ".tmp.npz"
    masks.save(tmp)
    os.replace(tmp, path)
    return masks, False


def iter_limited(frames: Iterator, limit: int | None) -> Iterator:
    for n, item in enumerate(frames):
        if limit is not None and n >= limit:
            return
        yield item
