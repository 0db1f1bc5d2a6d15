"""Tests of the depth segmenter and of segmentation-quality scoring.

Scenes are ray-cast with tests/scenes.py (floor + textured back wall +
primitives, camera 0.8 m away looking down 30 degrees), so every expected
outcome can be checked against the ray-cast instance ids.
"""
from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest

from common.types import Segment
from rws.testing import scenes
from services.segmenter.quality import (MATCHED, MISSED, UNMATCHED, WorstFrames, assign_instances, combine_by_size,
                                       failure_tile, frame_errors, per_frame_summary, quality_by_size,
                                       quality_per_frame, segmentation_quality)
from services.segmenter.segment import SegmentationError, SegmenterParams, label_convex_segments, segment_frame


def iou(segment: Segment, truth: np.ndarray) -> float:
    mask = segment.full_mask(*truth.shape)
    return float((mask & truth).sum() / (mask | truth).sum())


@pytest.fixture(scope="module")
def separated():
    return scenes.render_scene(scenes.separated_objects())


@pytest.fixture(scope="module")
def touching():
    return scenes.render_scene(scenes.touching_pair())


@pytest.fixture(scope="module")
def step():
    return scenes.render_scene(scenes.step_object())


def assert_one_segment_per_object(segments: list[Segment], ids: np.ndarray, min_iou: float = 0.8) -> None:
    """Exactly one segment per ray-cast object, each with IoU > min_iou, and nothing else."""
    labels = [assign_instances(s, ids) for s in segments]
    assert sorted(labels) == list(range(1, ids.max() + 1))
    for segment, label in zip(segments, labels):
        assert iou(segment, ids == label) > min_iou, f"object {label}"


# --- segment_frame -----------------------------------------------------------------------------

def test_separated_objects_come_out_as_one_segment_each(separated):
    frame, ids = separated
    segments = segment_frame(frame)
    assert len(segments) == 3
    assert_one_segment_per_object(segments, ids)
    for s in segments:
        x0, y0, x1, y1 = s.box
        assert s.mask.dtype == bool and s.mask.shape == (y1 - y0, x1 - x0)
        assert s.video_id == frame.video_id and s.frame_index == frame.index


def test_touching_objects_are_cut_at_their_concave_contact(touching):
    frame, ids = touching
    segments = segment_frame(frame)
    assert_one_segment_per_object(segments, ids)
    assert segmentation_quality([segments], [ids])["n_under_segmented"] == 0


def test_table_and_wall_produce_no_segment(separated):
    empty, ids = scenes.render_scene([])
    assert ids.max() == 0
    assert segment_frame(empty) == []
    frame, ids = separated
    assert segmentation_quality([segment_frame(frame)], [ids])["n_background"] == 0


def test_non_convex_object_is_split_in_3d_and_merged_by_colour_watershed(step):
    frame, ids = step
    labels, _, _ = label_convex_segments(frame, SegmenterParams())
    big = [k for k in range(1, labels.max() + 1) if (labels == k).sum() >= 150]
    parts = sum(assign_instances(Segment.from_full_mask("v", 0, labels == k), ids) == 1 for k in big)
    assert parts >= 2  # the slab's top and the block's front meet in a concave fold

    assert_one_segment_per_object(segment_frame(frame), ids)
    # the nested-part rule joins these two parts too (the slab's top is behind the block's front, inside its hull)
    unmerged = segment_frame(frame, SegmenterParams(merge_color_distance=0.0, merge_nested_fraction=0.0))
    assert segmentation_quality([unmerged], [ids])["n_over_segmented"] == 1


def test_all_zero_depth_gives_no_segments(separated):
    frame, _ = separated
    blank = dataclasses.replace(frame, depth_mm=np.zeros_like(frame.depth_mm))
    assert segment_frame(blank) == []


def test_invalid_depth_is_ignored_and_small_holes_are_filled(separated):
    frame, ids = separated
    ys, xs = np.nonzero(ids == 2)  # punch a 6x6 hole into the sphere
    cy, cx = int(ys.mean()), int(xs.mean())
    zeros = frame.depth_mm.copy()
    zeros[cy - 3:cy + 3, cx - 3:cx + 3] = 0
    zeros[:20] = 0  # and drop a large band of the wall
    as_float = zeros.astype(np.float64)
    as_float[cy - 3:cy + 3, cx - 3:cx + 3] = np.nan
    as_float[:10] = np.inf

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no "invalid value" RuntimeWarning from NaN arithmetic
        with_zeros = segment_frame(dataclasses.replace(frame, depth_mm=zeros))
        with_nan = segment_frame(dataclasses.replace(frame, depth_mm=as_float))

    assert_one_segment_per_object(with_zeros, ids)
    sphere = next(s for s in with_zeros if assign_instances(s, ids) == 2)
    assert sphere.full_mask(*ids.shape)[cy - 3:cy + 3, cx - 3:cx + 3].all()
    assert [s.box for s in with_nan] == [s.box for s in with_zeros]
    assert all(np.array_equal(a.mask, b.mask) for a, b in zip(with_nan, with_zeros))


def test_frame_without_intrinsics_or_depth_raises(separated):
    frame, _ = separated
    with pytest.raises(SegmentationError, match="intrinsics"):
        segment_frame(dataclasses.replace(frame, intrinsics=None))
    with pytest.raises(SegmentationError, match="no depth"):
        segment_frame(dataclasses.replace(frame, depth_mm=None))
    with pytest.raises(ValueError, match="does not match"):
        segment_frame(dataclasses.replace(frame, depth_mm=frame.depth_mm[:, :100]))


def test_same_seed_gives_identical_segments():
    frame, _ = scenes.render_scene(scenes.touching_pair(), depth_noise_mm=2.0, seed=3)
    first, second = segment_frame(frame, SegmenterParams(seed=7)), segment_frame(frame, SegmenterParams(seed=7))
    assert [s.box for s in first] == [s.box for s in second]
    assert all(np.array_equal(a.mask, b.mask) for a, b in zip(first, second))


def test_small_segments_are_dropped(separated):
    frame, ids = separated
    sphere_area = int((ids == 2).sum())
    segments = segment_frame(frame, SegmenterParams(min_segment_pixels=sphere_area + 50))
    assert 2 not in [assign_instances(s, ids) for s in segments]
    assert len(segments) == 2


# --- segmentation_quality and assign_instances on hand-built masks ----------------------------

def masks_to_segments(*masks: np.ndarray) -> list[Segment]:
    return [Segment.from_full_mask("v", 0, m) for m in masks]


@pytest.fixture
def two_instances() -> np.ndarray:
    gt = np.zeros((30, 40), dtype=np.int32)
    gt[5:15, 5:15] = 1    # 100 px
    gt[20:25, 20:30] = 2  # 50 px
    return gt


def test_quality_of_perfect_prediction(two_instances):
    gt = two_instances
    q = segmentation_quality([masks_to_segments(gt == 1, gt == 2)], [gt])
    assert q["mean_iou"] == 1.0 and q["recall"] == 1.0 and q["precision"] == 1.0
    assert q["n_gt"] == 2 and q["n_pred"] == 2 and q["n_matched"] == 2
    assert q["n_over_segmented"] == 0 and q["n_under_segmented"] == 0 and q["n_background"] == 0


def test_quality_counts_a_split_instance_as_over_segmented(two_instances):
    gt = two_instances
    left, right = gt == 1, gt == 1
    left[:, 11:] = False   # columns 5-10: 60 px
    right[:, :11] = False  # columns 11-14: 40 px
    q = segmentation_quality([masks_to_segments(left, right, gt == 2)], [gt])
    assert q["n_over_segmented"] == 1 and q["over_segmentation_rate"] == 0.5
    assert q["n_matched"] == 2  # the 60 px half (IoU 0.6) and instance 2
    assert q["mean_iou"] == pytest.approx((0.6 + 1.0) / 2)
    assert q["recall"] == 1.0 and q["precision"] == pytest.approx(2 / 3)
    assert q["n_under_segmented"] == 0


def test_quality_counts_merged_instances_as_under_segmented(two_instances):
    gt = two_instances
    q = segmentation_quality([masks_to_segments(gt > 0)], [gt])
    assert q["n_under_segmented"] == 1 and q["under_segmentation_rate"] == 1.0
    assert q["n_matched"] == 1 and q["mean_iou"] == pytest.approx(100 / 150)
    assert q["recall"] == 0.5 and q["precision"] == 1.0
    assert q["n_over_segmented"] == 0


def test_quality_pools_frames_and_counts_background_segments(two_instances):
    gt = two_instances
    on_background = np.zeros_like(gt, dtype=bool)
    on_background[0:4, 30:40] = True
    q = segmentation_quality([masks_to_segments(gt == 1), masks_to_segments(on_background)],
                             [gt, np.zeros_like(gt)])
    assert q["n_frames"] == 2 and q["n_gt"] == 2 and q["n_pred"] == 2
    assert q["n_matched"] == 1 and q["n_background"] == 1
    with pytest.raises(ValueError, match="frames"):
        segmentation_quality([[]], [gt, gt])


def test_quality_per_frame_scores_each_frame_alone(two_instances):
    gt = two_instances
    on_background = np.zeros_like(gt, dtype=bool)
    on_background[0:4, 30:40] = True
    frames = [masks_to_segments(gt == 1, gt == 2),          # both found: recall 1, precision 1
              masks_to_segments(gt == 1, on_background),    # one of two found, one of two predictions right: 0.5, 0.5
              masks_to_segments(on_background)]             # no instance: recall undefined, precision 0
    q = quality_per_frame(frames, [gt, gt, np.zeros_like(gt)])
    assert q["recall"][:2].tolist() == [1.0, 0.5] and np.isnan(q["recall"][2])
    assert q["precision"].tolist() == [1.0, 0.5, 0.0]
    assert q["recall_median"] == 0.75 and q["recall_p10"] == pytest.approx(0.55)
    assert q["precision_median"] == 0.5 and q["precision_p10"] == pytest.approx(0.1)
    assert q["all_found"] == 0.5 and q["all_matched"] == pytest.approx(1 / 3)
    # pooled, the same frames give recall 3/4 and precision 3/5
    pooled = segmentation_quality(frames, [gt, gt, np.zeros_like(gt)])
    assert pooled["recall"] == 0.75 and pooled["precision"] == 0.6
    # chunks of frames (as rws eval scores them) pool to the scores over all frames
    truths = [gt, gt, np.zeros_like(gt)]
    whole = quality_by_size(frames, truths)
    combined = combine_by_size([quality_by_size(frames[:1], truths[:1]), quality_by_size(frames[1:], truths[1:])])
    for name in whole:
        assert combined[name] == pytest.approx(whole[name], nan_ok=True)
    # instance 1 (100 of 1,200 px: large) is found in both frames, instance 2 (50 px: medium) in the first
    assert (whole["large"]["n_gt"], whole["large"]["n_gt_matched"]) == (2, 2)
    assert (whole["medium"]["n_gt"], whole["medium"]["n_gt_matched"]) == (2, 1) and whole["small"]["n_gt"] == 0
    first, rest = quality_per_frame(frames[:1], truths[:1]), quality_per_frame(frames[1:], truths[1:])
    joined = per_frame_summary(np.r_[first["recall"], rest["recall"]], np.r_[first["precision"], rest["precision"]])
    assert joined == {k: v for k, v in q.items() if k not in ("recall", "precision")}


def test_failure_tile_outlines_matched_unmatched_and_missed_masks(two_instances):
    gt = two_instances
    on_background = np.zeros_like(gt, dtype=bool)
    on_background[0:4, 30:40] = True
    segments = masks_to_segments(gt == 1, on_background)   # instance 1 found, instance 2 missed, one false mask
    assert frame_errors(segments, gt) == (1, 1)
    color = np.full(gt.shape + (3,), 200, np.uint8)
    tile = failure_tile(color, segments, gt)
    assert tile.shape == (30, 2 * 40 + 4, 3) and tile.dtype == np.uint8
    right = tile[:, 44:]
    assert tuple(right[5, 5]) == MATCHED and tuple(right[10, 10]) != MATCHED     # instance 1's outline, not inside
    assert tuple(right[0, 30]) == UNMATCHED and tuple(right[20, 20]) == MISSED
    assert tuple(tile[0, 30]) == (80, 80, 80)                  # left: no truth there, the frame darkened to 0.4
    assert tuple(tile[10, 10]) != (80, 80, 80)                 # instance 1 filled
    assert np.array_equal(failure_tile(color, segments, gt), tile)   # seeded colours


def test_worst_frames_keeps_the_most_errors_one_frame_per_video(two_instances):
    gt = two_instances
    color = np.zeros(gt.shape + (3,), np.uint8)
    on_background = np.zeros_like(gt, dtype=bool)
    on_background[0:4, 30:40] = True
    perfect, one_error, two_errors = (masks_to_segments(gt == 1, gt == 2), masks_to_segments(gt == 1),
                                      masks_to_segments(gt == 1, on_background))
    worst = WorstFrames(n=2)
    for video, frame, segments in [("a", 0, perfect), ("a", 1, one_error), ("a", 2, two_errors),
                                   ("b", 0, one_error), ("c", 0, one_error), ("d", 0, two_errors)]:
        worst.add(video, frame, color, segments, gt)
    captions = [c for c, _ in worst.frames()]
    # a's worst frame (2) and d's (two errors each; a came first); b and c, one error each, are left out
    assert [(c["video"], c["frame"], c["errors"]) for c in captions] == [("a", 2, 2), ("d", 0, 2)]
    assert (captions[0]["missed"], captions[0]["unmatched"]) == (1, 1)
    none = WorstFrames(n=3)
    none.add("a", 0, color, perfect, gt)
    assert none.frames() == []                                 # a frame without errors is never kept


def test_assign_instances_takes_the_majority_instance(two_instances):
    gt = two_instances
    mostly_two = np.zeros_like(gt, dtype=bool)
    mostly_two[20:25, 20:30] = True   # 50 px of instance 2
    mostly_two[20:25, 16:20] = True   # 20 px of background
    assert assign_instances(Segment.from_full_mask("v", 0, mostly_two), gt) == 2

    mostly_background = np.zeros_like(gt, dtype=bool)
    mostly_background[5:15, 13:18] = True  # 20 px of instance 1, 30 px of background
    segment = Segment.from_full_mask("v", 0, mostly_background)
    assert assign_instances(segment, gt) == 0
    assert assign_instances(segment, gt, min_fraction=0.4) == 1
