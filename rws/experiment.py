"""`rws eval`: the paper's experiment on one recording, written as JSON and a report."""
from __future__ import annotations

import json
import logging
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np

from rws.evaluate import (DEFAULT_METHOD, MaskSet, MethodParams, NoMasksError, cached_masks, collect_masks, feature_cache_key,
                             matching_scores, run_methods)
from common.recording import ReadStats, iter_recording, read_info
from rws.report import draw_accuracy_bars, draw_clusters, draw_graph, draw_segmentation_failures, markdown_report
from common.types import Frame, GroundTruth
from services.featurizer.featurize import FeaturizerParams, extractor_from_params
from services.recorder.datasets import open_dataset
from services.segmenter.segment import SegmenterParams
from services.tracker.tracking import MAX_MASKS_A_FRAME_JOINED, MIN_TRACK_LENGTH

log = logging.getLogger(__name__)


@dataclass
class Source:
    """Where frames come from: a recording, or any reader yielding (frame, ground truth)."""

    name: str
    open_frames: Callable[[], Iterator[tuple[Frame, GroundTruth | None]]]
    category_names: list[str]
    cache_path: str | None = None        # a file or folder whose identity keys the feature cache
    total_frames: int | None = None
    one_object_per_video: bool = False   # a video is one tracked object (CORe50, RGB-D Object)
    has_depth: bool = True
    cache_extra: dict = field(default_factory=dict)
    read_summary: Callable[[], dict] = dict   # what reading skipped, by reason


def dataset_source(kind: str, root: str, stride: int = 1, max_frames: int | None = None, **options) -> Source:
    """A published data set's folder (see services.recorder.datasets) as a Source."""
    data = open_dataset(kind, root, stride=stride, max_frames=max_frames, **options)
    return Source(data.name, data.iter_frames, data.category_names, data.root, data.n_frames,
                  one_object_per_video=data.one_object_per_video, has_depth=data.has_depth,
                  cache_extra={"stride": stride, "max_frames": max_frames, "options": options},
                  read_summary=lambda: dict(data.skipped))


def recording_source(path: str) -> Source:
    """An MCAP recording (from `rws synth` or `rws record`) as a Source."""
    info = read_info(path)
    stats = ReadStats()
    total = info.attributes.get("n_frames")
    return Source(path, lambda: iter_recording(path, True, stats), info.category_names, path,
                  int(total) if total and total.isdigit() else None, read_summary=lambda: dict(stats.rejected))


@dataclass
class EvalOptions:
    segmentations: tuple[str, ...] = ("given", "auto")
    seeds: tuple[int, ...] = (0, 1, 2)
    n_categories: int | str | None = None   # K; default: the number of true categories; "auto": estimated
    extractor: str = "efficientnet-lite0"
    methods: MethodParams = field(default_factory=MethodParams)
    segmenter: SegmenterParams = field(default_factory=SegmenterParams)
    min_sequence_length: int = MIN_TRACK_LENGTH
    join_touching: bool = True              # automatic segmentation: join tracks that touch (LiveTrackParams)
    cache_dir: str | None = None
    progress: bool = True
    backend: str = "auto"                   # the CNN's inference backend (FeaturizerParams.backend)
    precision: str = "fp32"                 # its arithmetic: fp32, bf16 or auto (FeaturizerParams.precision)
    model_cache_dir: str | None = None      # where its ONNX export is cached (default ~/.cache/rws/models)
    dask_scheduler: str | None = None       # featurize on this Dask cluster's workers (rws.distributed)
    dask_workers: int | None = None         # or on a local Dask cluster of this many worker processes


def _json_safe(value):
    """The same structure with NaN and infinities as null, so the file is strict JSON."""
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


def _labels_by_sequence(masks: MaskSet, labels: np.ndarray) -> dict:
    """{"sequences": {sequence id: category}, "sizes": masks per category} of one method's mask labels."""
    per_sequence = np.zeros(len(masks.sequence_ids), dtype=np.int64)
    per_sequence[masks.sequence_index] = labels     # the default method gives all masks of a sequence one label
    return {"sequences": {sid: int(c) for sid, c in zip(masks.sequence_ids, per_sequence)},
            "sizes": np.bincount(labels).tolist()}


def evaluate_source(source: Source, options: EvalOptions, json_path: str | None = None,
                    report_dir: str | None = None) -> dict:
    """Run every segmentation mode and method; write the JSON and the report if asked."""
    params = FeaturizerParams(extractor=options.extractor, backend=options.backend, precision=options.precision)
    if options.dask_scheduler is None and options.dask_workers is None:
        extractor = extractor_from_params(params, options.model_cache_dir)
        return _evaluate(source, options, extractor, "this process", json_path, report_dir)
    from rws import distributed
    client = distributed.connect(options.dask_scheduler, options.dask_workers)
    try:
        extractor = distributed.DaskExtractor(client, params, options.model_cache_dir)
        where = f"{len(client.scheduler_info()['workers'])} Dask workers"
        return _evaluate(source, options, extractor, where, json_path, report_dir)
    finally:
        distributed.close(client)


def _evaluate(source: Source, options: EvalOptions, extractor, featurized_on: str, json_path: str | None,
              report_dir: str | None) -> dict:
    results: dict = {"recording": source.name, "seeds": list(options.seeds), "extractor": extractor.name,
                     "featurized_on": featurized_on,
                     "category_names": source.category_names, "modes": {}}
    pictures: dict[str, list[str]] = {}
    for segmentation in options.segmentations:
        if segmentation == "auto" and not source.has_depth:
            log.warning("%s has no depth: automatic segmentation skipped", source.name)
            results.setdefault("modes_skipped", {})["auto"] = "the data set has no depth images"
            continue
        timings: dict = {}
        t0 = time.perf_counter()

        def build() -> MaskSet:
            masks = collect_masks(source.open_frames(), segmentation, extractor, options.segmenter,
                                 min_sequence_length=options.min_sequence_length,
                                 join_touching=options.join_touching,
                                 track_by_instance=source.one_object_per_video and segmentation == "given",
                                 progress=options.progress, total_frames=source.total_frames)
            masks.skipped.update(source.read_summary())  # kept with the cached masks
            return masks

        try:
            if source.cache_path is not None and options.cache_dir is not None:
                key = feature_cache_key(source.cache_path, segmentation, extractor,
                                        {"segmenter": repr(options.segmenter), "min_len": options.min_sequence_length,
                                         **({"join_touching": True, "max_masks_a_frame_joined": MAX_MASKS_A_FRAME_JOINED}
                                            if segmentation == "auto" and options.join_touching
                                            else {}),
                                         **source.cache_extra})
                masks, cached = cached_masks(options.cache_dir, key, build)
            else:
                masks, cached = build(), False
        except NoMasksError as exc:
            log.warning("%s: %s", source.name, exc)
            results.setdefault("modes_skipped", {})[segmentation] = str(exc)
            continue
        timings["masks_and_features_s"] = time.perf_counter() - t0
        scored = masks.category >= 0
        true_k = len(np.unique(masks.category[scored]))
        k = options.n_categories or true_k
        method_timings: dict = {}
        estimated: list[int] = []
        left_out: dict[str, str] = {}
        scores, first_labels, graph = run_methods(masks, k, options.seeds, options.methods, progress=options.progress,
                                                  timings=method_timings, estimated=estimated, skipped=left_out)
        t0 = time.perf_counter()
        matching = matching_scores(masks) if scored.any() else {}
        timings["table_ii_s"] = time.perf_counter() - t0
        timings.update({name: float(np.mean(v)) for name, v in method_timings.items()})
        results["n_categories"] = k
        results["modes"][segmentation] = {
            "methods": scores, "matching": matching, "n_masks": int(len(masks.features)),
            "n_scored": int(scored.sum()), "n_sequences": len(masks.sequence_ids), "n_videos": len(masks.video_ids),
            "skipped": masks.skipped, "methods_left_out": left_out, "segmentation": masks.segmentation,
            "features_from_cache": cached, "timings": timings,
            # K: the truth, what the methods used ("auto": estimated per seed, in seed order)
            "categories": {"true": int(true_k), "used": k, "estimated": estimated or None},
            # what the default method found (seed 0): the answer where there is no ground truth to score
            "default_labels": _labels_by_sequence(masks, first_labels[DEFAULT_METHOD])
            if DEFAULT_METHOD in first_labels else None,
        }
        if report_dir is not None:
            os.makedirs(report_dir, exist_ok=True)
            paths = [os.path.join(report_dir, f"clusters-{segmentation}.png")]
            if scored.any():    # the graph picture marks its edges true or false by ground truth
                paths.insert(0, os.path.join(report_dir, f"graph-{segmentation}.png"))
                draw_graph(graph, masks.sequence_category(), paths[0], category_names=source.category_names)
            shown = DEFAULT_METHOD if DEFAULT_METHOD in first_labels else next(iter(first_labels))
            draw_clusters(masks, first_labels[shown], paths[-1], method=shown, category_names=source.category_names)
            if masks.failure_tiles:
                paths.append(os.path.join(report_dir, f"segmentation-failures-{segmentation}.png"))
                draw_segmentation_failures(masks.failure_tiles, [f"{c['video']} #{c['frame']}" for c in
                                                                 masks.segmentation["failures"]], paths[-1])
            pictures[segmentation] = paths
    if not results["modes"]:
        why = "; ".join(f"{mode}: {reason}" for mode, reason in results.get("modes_skipped", {}).items())
        raise ValueError(f"{source.name}: nothing to evaluate. {why}")
    if report_dir is not None:
        if any(r["methods"] for r in results["modes"].values()):
            bars = os.path.join(report_dir, "accuracy.png")
            draw_accuracy_bars(results, bars)
            pictures["all"] = [bars]
        with open(os.path.join(report_dir, "report.md"), "w") as f:
            f.write(markdown_report(results, pictures))
    if json_path is not None:
        parent = os.path.dirname(os.path.abspath(json_path))
        os.makedirs(parent, exist_ok=True)
        with open(json_path, "w") as f:
            json.dump(_json_safe(results), f, indent=2, allow_nan=False)
    return results
