"""Depth-shape columns of a mask: what its back-projected depth says about the object's size and form.

Colour features cannot tell a bowl from a plate seen from above, or a can from a mug of the same colour; their
depth can. Per mask, the valid depth pixels inside it are back-projected (pinhole, the frame's intrinsics),
pixels far from the mask's median depth (more than 6 median absolute deviations + 2 cm: the table or the wall
behind a ragged edge) dropped, and at most ``MAX_POINTS`` kept (a seeded draw). The columns
(common.descriptors.SHAPE_COLUMNS) are then:

- 1 where the mask was described (at least ``MIN_POINTS`` points), else 0 and all other columns 0;
- the logs of the three principal extents in metres (square roots of the covariance's eigenvalues, largest
  first): how big the visible surface is, and how flat or elongated;
- the D2 shape distribution (Osada, Funkhouser, Chazelle & Dobkin, ACM TOG 2002): an 8-bin histogram of the
  distances between ``N_PAIRS`` random point pairs, over four times the largest extent, summing to 1.

Every draw is seeded the same way for every mask, so the live segmenter and ``rws eval`` give a mask the same
columns bit for bit. Only the sequence partition reads them (services.grapher.partition).
"""
from __future__ import annotations

import numpy as np

from common.descriptors import SHAPE_COLUMNS
from common.types import Frame, Intrinsics, Segment
from services.segmenter.geometry import depth_metres, project_pixels
from services.segmenter.segment import SegmenterParams, segment_frame

MIN_POINTS = 20
MAX_POINTS = 1500
N_PAIRS = 600
D2_BINS = SHAPE_COLUMNS - 4
OUTLIER_MADS = 6.0
OUTLIER_MARGIN_M = 0.02
SEED = 0


def shape_columns(depth_m: np.ndarray, mask: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    """(SHAPE_COLUMNS,) float32 columns of the mask ``mask`` (bool, the shape of ``depth_m``, metres, 0 = no
    reading); all zero where fewer than MIN_POINTS pixels of it have depth."""
    out = np.zeros(SHAPE_COLUMNS, dtype=np.float32)
    if mask.shape != depth_m.shape:
        raise ValueError(f"mask {mask.shape} and depth {depth_m.shape} differ in shape")
    pixel = np.flatnonzero(mask & (depth_m > 0))
    if len(pixel) < MIN_POINTS:
        return out
    z = depth_m.ravel()[pixel]
    median = float(np.median(z))
    mad = float(np.median(np.abs(z - median))) + 1e-3
    pixel = pixel[np.abs(z - median) < OUTLIER_MADS * mad + OUTLIER_MARGIN_M]
    if len(pixel) < MIN_POINTS:
        return out
    rng = np.random.default_rng(SEED)
    if len(pixel) > MAX_POINTS:
        pixel = pixel[rng.choice(len(pixel), MAX_POINTS, replace=False)]
    points = project_pixels(depth_m, pixel, intrinsics)
    centred = points - points.mean(axis=0)
    variances = np.sort(np.linalg.eigvalsh(centred.T @ centred / len(centred)))[::-1]
    extents = np.sqrt(np.maximum(variances, 1e-8))
    first, second = rng.integers(0, len(points), N_PAIRS), rng.integers(0, len(points), N_PAIRS)
    distances = np.linalg.norm(points[first] - points[second], axis=1) / (4 * extents[0])
    # bins of width 1/8 on [0, 1), the last also holding everything beyond: D2_BINS equal bins of the clipped range
    histogram = np.bincount(np.minimum((distances * D2_BINS).astype(np.int64), D2_BINS - 1), minlength=D2_BINS)
    out[0] = 1.0
    out[1:4] = np.log(extents)
    out[4:] = histogram / N_PAIRS
    return out


def segment_and_describe(frame: Frame, params: SegmenterParams) -> tuple[list[Segment], np.ndarray]:
    """The segments of ``frame`` and their depth-shape columns: what the segmenter sends for one frame."""
    segments = segment_frame(frame, params)
    return segments, segment_shape_columns(frame, segments)


def segment_shape_columns(frame: Frame, segments: list[Segment]) -> np.ndarray:
    """(len(segments), SHAPE_COLUMNS) float32 columns of each segment of ``frame``; all zero for every one
    where the frame has no depth or intrinsics, or its depth is not of the colour image's size."""
    out = np.zeros((len(segments), SHAPE_COLUMNS), dtype=np.float32)
    if (frame.depth_mm is None or frame.intrinsics is None or not segments
            or frame.depth_mm.shape != frame.color.shape[:2]):
        return out
    depth_m = depth_metres(frame.depth_mm)
    i = frame.intrinsics
    for row, segment in enumerate(segments):
        x0, y0, x1, y1 = segment.box
        box_intrinsics = Intrinsics(i.fx, i.fy, i.cx - x0, i.cy - y0, x1 - x0, y1 - y0)
        out[row] = shape_columns(depth_m[y0:y1, x0:x1], np.asarray(segment.mask, dtype=bool), box_intrinsics)
    return out
