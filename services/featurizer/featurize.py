"""Crop and featurize many segments, a chunk at a time.

Crops are cut lazily per chunk so memory stays bounded by ``chunk_size``
crops however many segments a recording holds.
"""
from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from common.descriptors import SHAPE_COLUMNS, carries_shape
from common.params import param
from common.types import Frame, Segment
from services.featurizer.crops import crop_segment
from services.featurizer.backends import AUTO, FP32, backend_choices, precision_choices
from services.featurizer.extractors import EXTRACTORS, EfficientNetLite0Extractor, FeatureExtractor, extractor_names, make_extractor


@dataclass(frozen=True)
class FeaturizerParams:
    """The featurizer's parameters (the live service's flags; rws eval's --extractor)."""

    extractor: str = param("efficientnet-lite0", choices=extractor_names,
                           help="generic features Phi: an ImageNet CNN or the weight-free HOG + colour histogram")
    crop_context: float = param(0.1, help="margin around each mask's box, as a fraction of its longer side "
                                          "(as rws eval)")
    backend: str = param(AUTO, choices=backend_choices,
                         help="how the CNN runs: eager torch, or the same network and weights exported to ONNX "
                              "(cached beside the feature cache) and run, fp32, by onnxruntime or openvino; auto: "
                              "the fastest installed (openvino, onnxruntime, torch)")
    precision: str = param(FP32, choices=precision_choices,
                           help="the CNN's arithmetic: fp32, or bf16 on the openvino backend where the CPU computes "
                                "it natively (AVX-512 BF16, AMX), with the first block kept nearly exact: about twice "
                                "the crops per second, features within cosine 0.995 of fp32's; auto: bf16 where it "
                                "runs natively, fp32 elsewhere. fp32 stays the default because bf16 moved the paper's "
                                "weighted-graph row of the turntable benchmark by +0.85 ACC over 120 seeds, more "
                                "than the 0.5 allowed (README)")


def extractor_from_params(params: FeaturizerParams, model_cache_dir: str | None = None) -> FeatureExtractor:
    """The extractor ``params`` name, on ``params.backend`` where the extractor runs a network."""
    if issubclass(EXTRACTORS.get(params.extractor, FeatureExtractor), EfficientNetLite0Extractor):
        return make_extractor(params.extractor, backend=params.backend, model_cache_dir=model_cache_dir,
                              precision=params.precision)
    return make_extractor(params.extractor)


def featurize(pairs: Sequence[tuple[np.ndarray, Segment]], extractor: FeatureExtractor,
              chunk_size: int = 256, context: float = 0.1, background: str = "mean-grey",
              progress: bool = False) -> np.ndarray:
    """Features of each (colour frame, segment) pair, in order.

    Parameters
    ----------
    pairs : (H, W, 3) uint8 RGB frame and one of its segments.
    extractor : any :class:`FeatureExtractor`.
    chunk_size : crops cut and handed to ``extractor.extract`` at once.
    context, background : passed to :func:`crop_segment`.
    progress : show a tqdm bar counting segments.

    Returns a float32 array (len(pairs), extractor.dim). Raises ValueError if
    a segment cannot be cropped (e.g. empty mask) or the extractor returns a
    wrong shape or a non-finite value.
    """
    if int(chunk_size) != chunk_size or chunk_size < 1:
        raise ValueError(f"chunk_size must be a positive integer, got {chunk_size!r}")
    out = np.empty((len(pairs), extractor.dim), dtype=np.float32)
    with tqdm(total=len(pairs), desc=f"featurize ({extractor.name})", unit="seg",
              disable=not progress) as bar:
        for start in range(0, len(pairs), chunk_size):
            chunk = pairs[start:start + chunk_size]
            crops = [crop_segment(color, segment, context=context, background=background)
                     for color, segment in chunk]
            features = np.asarray(extractor.extract(crops))
            if features.shape != (len(chunk), extractor.dim):
                raise ValueError(f"extractor {extractor.name!r} returned shape {features.shape}, "
                                 f"expected {(len(chunk), extractor.dim)}")
            bad = ~np.isfinite(features).all(axis=1)
            if bad.any():
                first = chunk[int(np.argmax(bad))][1]
                raise ValueError(f"extractor {extractor.name!r} gave non-finite features for "
                                 f"{int(bad.sum())} segment(s), first: video {first.video_id!r} "
                                 f"frame {first.frame_index} box {first.box}")
            out[start:start + len(chunk)] = features
            bar.update(len(chunk))
    return out


def frame_features(color: np.ndarray, segments: Sequence[Segment], extractor: FeatureExtractor,
                   shape: np.ndarray | None = None, context: float = 0.1) -> np.ndarray:
    """(n, extractor.dim [+ SHAPE_COLUMNS]) float32 vectors of one frame's segments, as the live featurizer
    sends them: the extractor's features, then the segments' depth-shape columns ``shape`` (from the segmenter)
    where they came and the extractor's layout is listed (common.descriptors), so that every consumer can
    split them off again. ``rws eval`` computes the same columns itself (rws.evaluate.collect_masks)."""
    if segments:
        features = featurize([(color, s) for s in segments], extractor, context=context)
    else:
        features = np.zeros((0, extractor.dim), dtype=np.float32)
    if shape is not None and carries_shape(extractor.name):
        shape = np.asarray(shape, dtype=np.float32)
        if shape.shape != (len(segments), SHAPE_COLUMNS):
            raise ValueError(f"{shape.shape} depth-shape columns for {len(segments)} segments")
        features = np.concatenate([features, shape], axis=1)
    return features


def featurize_segments(frames_by_key: Mapping[tuple[str, int], Frame], segments: Iterable[Segment],
                       extractor: FeatureExtractor, **kwargs) -> np.ndarray:
    """Like :func:`featurize`, looking each segment's frame up by (video_id, frame_index).

    ``kwargs`` go to :func:`featurize`. Raises KeyError naming the first
    segment whose frame is missing.
    """
    pairs = []
    for segment in segments:
        key = (segment.video_id, segment.frame_index)
        if key not in frames_by_key:
            raise KeyError(f"no frame for segment of video {segment.video_id!r} "
                           f"frame {segment.frame_index}")
        pairs.append((frames_by_key[key].color, segment))
    return featurize(pairs, extractor, **kwargs)
