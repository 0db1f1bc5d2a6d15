"""Unsupervised object segmentation of one RGB-D frame (paper, "Segmentation").

The paper segments the point cloud of a frame by merging supervoxels under
the assumption that object surfaces are roughly convex, then merges
over-segmented objects with colour watershed.  This module does the same in
five steps, each a small function in :mod:`.cleanup`, :mod:`.geometry` or
:mod:`.watershed`:

1. Fill holes of missing depth guided by colour (``fill_depth_holes``): small
   holes, and the scattered holes of shiny and transparent surfaces, a ring
   at a time from the neighbour of nearest colour.  Back-project the valid
   depth pixels (0 / NaN / inf or outside [min_depth_m, max_depth_m] are
   ignored) with the pinhole intrinsics.
2. Remove up to ``max_planes`` support planes (the table, a back wall) with
   seeded RANSAC and keep only points on the camera side of each.  The
   inlier band widens with depth (``plane_distance_growth``), as the error of
   a triangulating depth sensor does (with z^2).
3. Estimate point normals (PCA over each point's window in the image) and over-segment the points into
   supervoxels: voxel-grid cells of ``voxel_m``, split by quantised normal
   direction so that no patch straddles a fold, each with a centroid and a
   mean normal.  A fixed grid is used instead of seeded region growing
   (VCCS) because it is one vectorised pass (``np.unique`` +
   ``np.bincount``), which keeps a frame within a few tens of milliseconds.
4. Link supervoxels that touch in the image without a depth step larger
   than ``depth_step_m`` (so occlusion edges stay cut) when the surface
   between them is convex (each patch on or behind the other's tangent
   plane, within ``convexity_tolerance``), and take the connected
   components as segments: the LCCP partition of the convexity graph.  We
   chose connected components over the paper's spectral clustering of the
   same graph because the cut it makes (every concave edge) is exactly what
   the convexity assumption asks for, it needs no number of clusters per
   frame (which varies and is unknown), it is linear in the number of edges
   instead of an eigen-decomposition, and it is deterministic.
5. Project the segments to pixels, run ``cv2.watershed`` on the colour image
   seeded by them and by the removed background, merge adjacent parts with
   similar colour that are depth-continuous across their watershed line, merge
   parts of any colour whose shared line is long and depth-continuous (a mug's
   inside and outer wall, cut along the rim: ``merge_rim_ratio``), join a
   merged part to a neighbour whose outline it lies in and which it is behind
   (a mug's inside behind its near rim: ``merge_nested_fraction``), and drop
   segments under ``min_segment_pixels``.  Removed background that the
   segments enclose (a plate's floor, within the table's band) is left to the
   watershed, and the parts around one such floor merge
   (``free_enclosed_background``, ``merge_enclosing``), except a part standing
   well in front of the floor (an object before the plate:
   ``enclosing_max_front_m``). A part still under ``min_segment_pixels``
   after the merges joins the neighbour it shares the most depth-continuous
   line with (a thin object's tip: ``merge_small_parts``) before the rest are
   dropped.  Segments cut by the
   image's top edge that lie beyond most of the removed planes are dropped as
   the far end of the scene (``drop_far_top_segments``).

Thresholds of the steps added for realistic depth (issue 12) were chosen on
the synthetic development recordings of ``benches/bench_sensor.py`` (seed 0,
reduced presets, ideal and kinect sensors), not on held-out data.

Everything is deterministic for a given ``seed``.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage

from common.params import non_negative_int, param, positive_int
from common.types import Frame, Segment
from services.segmenter.cleanup import fill_small_holes, remove_flying_pixels
from services.segmenter.geometry import (back_project, convex_components, depth_metres, pixel_adjacency,
                                         image_normals, remove_planes, supervoxels)
from services.segmenter.watershed import enclosed_background, merge_similar, watershed_markers


class SegmentationError(ValueError):
    """The frame cannot be segmented: no depth image, no intrinsics or mismatched shapes."""


@dataclass(frozen=True)
class SegmenterParams:
    """Parameters of :func:`segment_frame`; defaults suit 320x240 tabletop frames at 0.5-1.5 m."""

    min_depth_m: float = param(0.2, help="Depth readings nearer than this (m) are ignored (sensor dead zone).")
    max_depth_m: float = param(2.0, help="Depth readings farther than this (m) are ignored: far background, "
                                         "not objects.")
    plane_distance_m: float = param(0.01, help="RANSAC inlier threshold (m); points must also be farther than "
                                               "this above a removed plane.")
    plane_distance_growth: float = param(0.006, help="The inlier band of a point at depth z is max("
                                                   "plane_distance_m, this * z^2) (1/m): triangulated depth "
                                                   "scatters with z^2, so far planes need a wider band.")
    plane_iterations: int = param(200, help="RANSAC iterations per plane.")
    max_planes: int = param(2, help="Most support planes to remove: the table and a back wall.")
    min_plane_fraction: float = param(0.1, help="A plane must hold at least this fraction of the valid points "
                                                "to be removed (a single object face holds less).")
    min_plane_extent_m: float = param(0.5, help="A plane holding fewer than min_plane_fraction of the points "
                                                "is still removed if its inliers span more than this (m, "
                                                "bounding-box diagonal) and hold at least "
                                                "min_plane_extent_fraction of the points: a wall strip at the "
                                                "image edge, larger than any object face.")
    min_plane_extent_fraction: float = param(0.01, help="See min_plane_extent_m (fraction of the valid "
                                                        "points).")
    max_plane_behind_fraction: float = param(0.2, help="A plane with more than this fraction of the other "
                                                       "points behind it is an object's face, not a support "
                                                       "(a close-up or object-centred crop), and is kept (see "
                                                       "geometry.remove_planes).")
    plane_sample_points: int = param(2000, help="RANSAC runs on an evenly strided subsample of about this "
                                                "many points (count).")
    voxel_m: float = param(0.015, help="Supervoxel (voxel-grid cell) edge length (m); also the farthest a "
                                       "neighbour may be in depth in a point's normal estimate.")
    normal_radius_px: int = param(2, type=positive_int,
                                  help="A point's normal is estimated from the points in the square of this "
                                       "half-width (px) around its pixel.")
    normal_bins: int = param(3, help="Supervoxel cells are split by normal direction into this many bins per "
                                     "normal component (count).")
    min_voxel_points: int = param(4, help="Normal-direction pieces of a cell with fewer points (count) join "
                                          "the cell's largest piece; a cell still smaller has no reliable "
                                          "normal and its pixels are left to the watershed.")
    depth_step_m: float = param(0.02, help="Neighbouring pixels farther apart in depth (m) are on different "
                                           "surfaces (an occlusion edge): their supervoxels are not linked, "
                                           "and segments do not merge across such a boundary.")
    convexity_tolerance: float = param(0.1, help="Neighbours i, j are joined when n_i . u > -tolerance and "
                                                 "-n_j . u > -tolerance, u = unit(p_i - p_j) (dimensionless "
                                                 "cosine; 0 = coplanar).")
    watershed_band_px: int = param(2, help="Width (px) of the band along segment outlines that the colour "
                                           "watershed may reassign.")
    free_enclosed_background: bool = param(True, help="Background (cut away with a plane) that segments "
                                                       "enclose in the image is left to the watershed: the "
                                                       "floor of a plate (segmenter.watershed).")
    merge_enclosing: bool = param(True, help="Segments that flooded the same enclosed background merge "
                                            "(the pieces of a plate's rim; needs free_enclosed_background).")
    enclosing_max_front_m: float = param(0.12, help="merge_enclosing: a segment does not join an enclosed floor it "
                                                    "stands more than this far in front of (metres, the median step "
                                                    "where they meet; a plate's rim is 1-2 cm above its floor, a "
                                                    "box in front of the plate decimetres); 0: no depth test")
    min_enclosed_pixels: int = param(100, help="free_enclosed_background: only enclosed background of at "
                                               "least this many pixels (a plate's floor, not the table seen "
                                               "through a handle or between two objects).")
    max_hole_pixels: int = param(400, help="Holes of missing depth up to this area (px) are filled by the "
                                           "watershed; larger ones are background.")
    merge_color_distance: float = param(12.0, help="Adjacent segments merge if their mean CIELAB colours "
                                                   "differ by at most this (Delta E units).")
    merge_lightness_weight: float = param(0.3, help="Scale of the lightness difference in that distance "
                                                    "(dimensionless): shading varies lightness.")
    merge_min_boundary_px: int = param(5, help="Segments merge only if their shared watershed line is at "
                                               "least this long (px).")
    # 2.0 against 1.5 and 3.0 on benches/bench_sensor.py (ideal and kinect) and the automatic-segmentation ACC of
    # the three synthetic recordings: the README's "A mug's inside and outer wall" has the figures.
    merge_rim_ratio: float = param(2.0, help="Adjacent segments merge whatever their colours if their shared line "
                                             "is at least this times the square root of the smaller one's area "
                                             "and depth-continuous: a mug or bowl cut along its rim into its "
                                             "inside and outer wall; 0 = off.")
    merge_rim_continuity: float = param(0.9, help="merge_rim_ratio: the share of the line's crossings that must be "
                                                  "depth-continuous.")
    # 0.15 against 0.1, 0.2 and 0.3 on benches/bench_sensor.py (ideal and kinect): the README's "A mug's inside
    # behind its near rim" has the figures.
    merge_nested_fraction: float = param(0.15, help="A merged segment joins a neighbour when at least this share of "
                                                    "its pixels lies in the neighbour's convex hull (in the image) "
                                                    "and it lies behind it across their line: a mug's or bowl's "
                                                    "inside behind its near rim; 0 = off.")
    min_segment_pixels: int = param(150, help="Segments with fewer pixels (count) are dropped as noise.")
    merge_small_parts: bool = param(True, help="A merged part under min_segment_pixels first joins the neighbour it "
                                               "shares the longest depth-continuous line with (a thin object's tip "
                                               "cut off by the convexity test), whatever their colours")
    merge_small_min_line_px: int = param(3, type=positive_int,  # 3 against 2 and 5: README, "Small parts"
                                         help="merge_small_parts: the fewest depth-continuous crossings of the "
                                              "line a small part joins its neighbour across (a tip is a few "
                                              "pixels wide where it was cut)")
    fill_depth_holes: bool = param(True, help="Before plane removal, fill holes of missing depth of at most "
                                              "max_fill_pixels, and sparse readings (see "
                                              "fill_max_core_fraction), from the neighbour of nearest colour, "
                                              "a ring at a time (segmenter.cleanup): real structured-light or "
                                              "stereo depth has holes on shiny, dark and transparent surfaces.")
    max_fill_pixels: int = param(1500, help="fill_depth_holes: largest hole (px) that is filled.")
    fill_max_core_fraction: float = param(0.2, help="fill_depth_holes: a larger hole is filled too when at "
                                                    "most this fraction of its pixels have no reading in "
                                                    "their whole 5x5 square: scattered readings of a "
                                                    "transparent or shiny surface, not a solid void.")
    drop_flying_pixels: bool = param(False, help="Before plane removal, drop readings in the middle of a depth "
                                                 "step (more than depth_step_m from their 3x3 median, or "
                                                 "between two flat surfaces) (segmenter.cleanup). Off: it did "
                                                 "not help on either sensor.")
    drop_far_top_segments: bool = param(True, help="Drop segments that touch the top image row and lie "
                                                   "farther (median depth) than the median reading cut away "
                                                   "with the planes: the far end of the scene (a wall, far "
                                                   "furniture) of a camera looking down at a table.")
    seed: int = param(0, type=non_negative_int, help="Seed of the RANSAC plane search.")


def _check_frame(frame: Frame) -> None:
    """Raise SegmentationError unless the frame has depth, intrinsics and matching shapes."""
    name = f"frame {frame.video_id}#{frame.index}"
    if frame.depth_mm is None:
        raise SegmentationError(f"{name} has no depth image; the segmenter needs RGB-D frames")
    if frame.intrinsics is None:
        raise SegmentationError(f"{name} has no camera intrinsics; cannot back-project its depth")
    expected = (frame.intrinsics.height, frame.intrinsics.width)
    if frame.depth_mm.shape != expected:
        raise SegmentationError(f"{name}: depth shape {frame.depth_mm.shape} does not match "
                                f"intrinsics {expected[1]}x{expected[0]}")
    if frame.color.shape != expected + (3,):
        raise SegmentationError(f"{name}: colour shape {frame.color.shape} is not {expected + (3,)}")


def label_convex_segments(frame: Frame, params: SegmenterParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Steps 1-4: the 3-D segmentation projected to pixels.

    Returns (labels (H, W) int64: segment k >= 1 or 0, background (H, W)
    bool: pixels with a reading that is out of range or was cut away with a
    plane, depth_m (H, W) float32 metres, 0 = no reading).
    """
    return _label_convex_segments(frame, params)[:3]


def _label_convex_segments(frame: Frame, params: SegmenterParams
                           ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """:func:`label_convex_segments`, plus the median depth (m) of the readings cut away with the planes
    (inf when none was)."""
    depth_m = depth_metres(frame.depth_mm)
    if params.drop_flying_pixels:
        depth_m = remove_flying_pixels(depth_m, params.depth_step_m)
    if params.fill_depth_holes:
        depth_m = fill_small_holes(depth_m, frame.color, params.max_fill_pixels,
                                   max_core_fraction=params.fill_max_core_fraction)
    valid = (depth_m >= params.min_depth_m) & (depth_m <= params.max_depth_m)
    background = (depth_m > 0) & ~valid
    labels = np.zeros(depth_m.shape, dtype=np.int64)
    if not valid.any():
        return labels, background, depth_m, np.inf
    points, pixel = back_project(depth_m, valid, frame.intrinsics)
    keep, _ = remove_planes(points, params.plane_distance_m, params.plane_iterations, params.max_planes,
                            params.min_plane_fraction, params.plane_sample_points, params.seed,
                            params.min_plane_extent_m, params.min_plane_extent_fraction,
                            params.max_plane_behind_fraction, params.plane_distance_growth)
    background.ravel()[pixel[~keep]] = True
    support_depth = float(np.median(points[~keep, 2])) if not keep.all() else np.inf
    points, pixel = points[keep], pixel[keep]
    if len(points) == 0:
        return labels, background, depth_m, support_depth
    normals = image_normals(points, pixel, depth_m.shape, params.normal_radius_px, params.voxel_m)
    cell, centroids, normals = supervoxels(points, normals, params.voxel_m, params.normal_bins,
                                           params.min_voxel_points)
    if len(centroids) == 0:
        return labels, background, depth_m, support_depth
    cells = np.full(depth_m.shape, -1, dtype=np.int64)
    cells.ravel()[pixel] = cell
    pairs = pixel_adjacency(cells, depth_m, params.depth_step_m)
    component = convex_components(centroids, normals, pairs, params.convexity_tolerance)
    labels.ravel()[pixel] = np.where(cell >= 0, component[cell] + 1, 0)
    return labels, background, depth_m, support_depth


def segment_frame(frame: Frame, params: SegmenterParams = SegmenterParams()) -> list[Segment]:
    """Object masks of one RGB-D frame, largest first.

    frame: colour (H, W, 3) RGB uint8, depth (H, W) millimetres (uint16, or
    float where NaN / inf also mean "no reading"), intrinsics of that size.
    Returns one :class:`Segment` per object found, [] when the frame has no
    valid depth.  Raises SegmentationError for frames without depth or
    intrinsics.
    """
    _check_frame(frame)
    labels, background, depth_m, support_depth = _label_convex_segments(frame, params)
    if not labels.any():
        return []
    invalid = depth_m == 0
    enclosed = (enclosed_background(labels, background, params.min_enclosed_pixels)
                if params.free_enclosed_background else None)
    markers = watershed_markers(labels, background, invalid, params.watershed_band_px, params.max_hole_pixels,
                                None if enclosed is None else enclosed > 0)
    regions = cv2.watershed(cv2.cvtColor(frame.color, cv2.COLOR_RGB2BGR), markers)
    merged = merge_similar(regions, frame.color, depth_m, params.merge_color_distance,
                           params.merge_lightness_weight, params.depth_step_m,
                           params.merge_min_boundary_px, enclosed if params.merge_enclosing else None,
                           params.merge_rim_ratio, params.merge_rim_continuity, params.merge_nested_fraction,
                           params.min_segment_pixels if params.merge_small_parts else 0,
                           params.enclosing_max_front_m, params.merge_small_min_line_px)

    far = support_depth if params.drop_far_top_segments else np.inf
    segments = []
    for k, box in enumerate(ndimage.find_objects(merged), start=1):
        if box is None:
            continue
        mask = merged[box] == k
        if np.count_nonzero(mask) < params.min_segment_pixels:
            continue
        ys, xs = box
        readings = depth_m[box][mask]
        readings = readings[readings > 0]
        if ys.start == 0 and len(readings) and np.median(readings) > far:
            continue  # the far end of the scene, cut by the image's top edge
        segments.append(Segment(frame.video_id, frame.index, (xs.start, ys.start, xs.stop, ys.stop), mask))
    segments.sort(key=lambda s: (-s.area, s.box))
    return segments
