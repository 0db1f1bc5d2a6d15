"""Tests of the segmenter's steps for realistic depth (issue 12): a plane band that widens with depth,
background enclosed by segments left to the watershed and the parts around it merged, and far segments
cut by the image's top edge dropped (services.segmenter.geometry, .watershed, .segment)."""
import dataclasses

import numpy as np
import pytest

from rws.testing import scenes
from services.segmenter.geometry import remove_planes
from services.segmenter.quality import assign_instances
from services.segmenter.segment import SegmenterParams, segment_frame
from services.segmenter.watershed import (BACKGROUND, enclosed_background, fill_holes, floor_front_step, merge_similar,
                                         small_parts, watershed_markers)


def floor_and_box(scatter_m: float) -> np.ndarray:
    """A floor z = 2..3 m (y = 0.5 m below the camera) whose readings scatter by +-scatter_m in y, and a
    box 10 cm above it; (N, 3) points, the box's 400 points last."""
    rng = np.random.default_rng(0)
    x, z = np.meshgrid(np.linspace(-1, 1, 60), np.linspace(2, 3, 60))
    floor = np.column_stack([x.ravel(), 0.5 + rng.uniform(-scatter_m, scatter_m, x.size), z.ravel()])
    bx, bz = np.meshgrid(np.linspace(-0.1, 0.1, 20), np.linspace(2.4, 2.6, 20))
    box = np.column_stack([bx.ravel(), np.full(bx.size, 0.4), bz.ravel()])
    return np.vstack([floor, box])


def test_far_scattered_plane_is_removed_whole_with_a_band_growing_with_depth():
    points = floor_and_box(0.015)                  # +-1.5 cm at 2-3 m: a Kinect's quantisation and noise
    fixed, _ = remove_planes(points, 0.01, 200, 1, 0.1, 2000, 0)
    grown, planes = remove_planes(points, 0.01, 200, 1, 0.1, 2000, 0, distance_growth=0.006)
    floor = np.arange(len(points)) < 3600
    assert np.count_nonzero(fixed[floor]) > 300    # a 1 cm band leaves the sixth lying more than 1 cm up
    # The band at 2 m is 0.006 * 4 = 2.4 cm > 1.5 cm: the whole floor goes, the box (10 cm up) stays.
    assert not grown[floor].any() and grown[~floor].all()
    assert len(planes) == 1 and abs(abs(planes[0][1]) - 1) < 0.01


def ring_labels() -> tuple[np.ndarray, np.ndarray]:
    """A plate seen from above, 40x40: a ring of segment 1 around a floor cut away with the table; the
    ring has a 2 px gap (missing depth at its edge). Returns (labels, background)."""
    yy, xx = np.mgrid[:40, :40]
    r = np.hypot(yy - 20, xx - 20)
    labels = ((r >= 8) & (r < 11)).astype(np.int64)
    labels[19:21, 28:32] = 0                       # the gap
    background = labels == 0
    return labels, background


def test_fill_holes_fills_what_scipy_fills():
    from scipy import ndimage
    rng = np.random.default_rng(0)
    for density in (0.2, 0.5, 0.8):  # few, many and nearly all pixels set: holes of every shape and size
        mask = rng.random((60, 80)) < density
        np.testing.assert_array_equal(fill_holes(mask), ndimage.binary_fill_holes(mask))
    ring = np.zeros((9, 9), bool)
    ring[2:7, 2:7] = True
    ring[3:6, 3:6] = False
    ring[0, :] = True  # touching the border does not enclose anything
    filled = fill_holes(ring)
    assert filled[3:6, 3:6].all() and not filled[1, 0] and filled.sum() == ring.sum() + 9


def test_background_enclosed_by_segments_is_left_to_the_watershed():
    labels, background = ring_labels()
    invalid = np.zeros_like(background)
    assert not enclosed_background(labels, background, 1000).any()  # the floor has about 200 px
    enclosed = enclosed_background(labels, background, 100)
    assert enclosed.max() == 1 and np.all(enclosed[15:26, 15:26] == 1)   # the floor, although the ring has a gap
    assert not enclosed[:5].any() and not enclosed[labels > 0].any()
    kept = watershed_markers(labels, background, invalid, 0, 400)
    freed = watershed_markers(labels, background, invalid, 0, 400, free=enclosed > 0)
    assert np.all(kept[17:24, 17:24] == BACKGROUND)
    assert np.all(freed[15:26, 15:26] == 0)
    assert np.all(freed[:5] == BACKGROUND) and np.all(freed[labels > 0] == 2)


def plate_regions() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A watershed result of the plate above: its rim in two halves (regions 2 and 3, red and blue) that flooded
    its floor, on the table (region 1), a line (-1) between the halves. Returns (regions, colour, enclosed)."""
    labels, background = ring_labels()
    enclosed = enclosed_background(labels, background, 100)
    yy, xx = np.mgrid[:40, :40]
    regions = np.where(np.hypot(yy - 20, xx - 20) < 11, np.where(xx < 20, 2, 3), 1).astype(np.int32)
    regions[:, 20][regions[:, 20] != 1] = -1
    color = np.zeros((40, 40, 3), np.uint8)
    color[regions == 2], color[regions == 3] = (200, 30, 30), (30, 30, 200)
    return regions, color, enclosed


def test_parts_that_flood_one_enclosed_floor_merge_whatever_their_colours():
    regions, color, enclosed = plate_regions()
    depth = np.full((40, 40), 1.0, np.float32)
    apart = merge_similar(regions, color, depth, 12.0, 0.3, 0.02, 5)
    joined = merge_similar(regions, color, depth, 12.0, 0.3, 0.02, 5, enclosed)
    assert apart.max() == 2                                              # colours too far apart
    assert joined.max() == 1 and np.all(joined[regions >= 2] == 1)


def test_a_part_standing_in_front_of_an_enclosed_floor_does_not_join_it():
    # The plate above, and a box (region 4) in front of its lower edge that flooded 12 px of the floor
    # (rows 24-26 x columns 16-19); the plate's rim sits 1 cm above its floor, the box 15 cm.
    regions, color, enclosed = plate_regions()
    regions[27:36, 14:22] = 4
    regions[24:27, 16:20] = 4
    color[regions == 4] = (30, 200, 30)
    depth = np.where(enclosed > 0, 1.0, 0.99).astype(np.float32)
    depth[regions == 4] = np.where(enclosed[regions == 4] > 0, 1.0, 0.85)
    n = int(regions.max()) + 1
    keys = np.array([1 * n + 2, 1 * n + 3, 1 * n + 4])
    assert floor_front_step(regions, enclosed, depth, keys, n) == pytest.approx([-0.01, -0.01, -0.15], abs=1e-6)
    everything = merge_similar(regions, color, depth, 12.0, 0.3, 0.02, 5, enclosed)
    assert everything.max() == 1                                         # the box joined the plate
    plate = merge_similar(regions, color, depth, 12.0, 0.3, 0.02, 5, enclosed, enclosing_max_front_m=0.12)
    assert plate.max() == 2 and len(np.unique(plate[regions == 2])) == 1
    assert plate[30, 18] != plate[15, 10] and plate[15, 10] == plate[15, 30]   # box apart, both rim halves one
    # without depth on the box, nothing says it stands in front: it joins, as crossings without depth do not object
    depth[(regions == 4) & (enclosed == 0)] = 0.0
    assert np.isnan(floor_front_step(regions, enclosed, depth, keys, n)[2])
    assert merge_similar(regions, color, depth, 12.0, 0.3, 0.02, 5, enclosed, enclosing_max_front_m=0.12).max() == 1


def test_a_small_part_joins_the_neighbour_it_shares_the_longest_continuous_line_with():
    # A banana's stem tip cut off by the convexity test: region 3 (6 x 4 = 24 px, brown) left of region 2
    # (10 x 20, yellow), a 6-pixel line (-1) between them; region 4 (10 x 4) above region 3, a 4-pixel line.
    regions = np.ones((30, 40), np.int32)
    regions[10:20, 12:32], regions[12:18, 7:11], regions[12:18, 11] = 2, 3, -1
    regions[7:11, 5:15], regions[11, 7:11] = 4, -1
    color = np.zeros((30, 40, 3), np.uint8)
    color[regions == 2], color[regions == 3], color[regions == 4] = (230, 220, 40), (90, 60, 20), (40, 40, 200)
    flat = np.full((30, 40), 1.0, np.float32)
    assert small_parts(regions, flat, 30, 3, 0.02).tolist() == [[3, 2]]     # 6 continuous crossings beat 4
    assert small_parts(regions, flat, 24, 3, 0.02).tolist() == []           # 24 px is not under 24
    stepped = flat.copy()
    stepped[regions == 2] = 0.9                                             # a 10 cm step: region 4 instead
    assert small_parts(regions, stepped, 30, 3, 0.02).tolist() == [[3, 4]]
    apart = merge_similar(regions, color, flat, 12.0, 0.3, 0.02, 3)
    joined = merge_similar(regions, color, flat, 12.0, 0.3, 0.02, 3, small_part_pixels=30)
    assert apart.max() == 3 and joined.max() == 2 and joined[15, 8] == joined[15, 20] != joined[8, 10]


def test_parts_along_a_long_depth_continuous_line_merge_with_the_rim_rule():
    # A mug seen from above as a watershed result: its inside (region 2, dark, a 10 x 20 block) above its outer
    # wall (region 3, light, 10 x 20), a 20-pixel line (-1) between them; the table is region 1.
    regions = np.ones((30, 30), np.int32)
    regions[4:14, 5:25], regions[15:25, 5:25], regions[14, 5:25] = 2, 3, -1
    color = np.zeros((30, 30, 3), np.uint8)
    color[regions == 2], color[regions == 3] = (40, 60, 40), (120, 200, 120)   # shading: far apart in CIELAB
    flat = np.full((30, 30), 1.0, np.float32)
    # the line is 20 px; sqrt of the smaller area (200 px) is 14.1: a ratio of 1.41
    assert merge_similar(regions, color, flat, 12.0, 0.3, 0.02, 5).max() == 2        # colours too far apart
    assert merge_similar(regions, color, flat, 12.0, 0.3, 0.02, 5, rim_ratio=1.4).max() == 1
    assert merge_similar(regions, color, flat, 12.0, 0.3, 0.02, 5, rim_ratio=1.5).max() == 2   # line too short
    # one in front of the other (a 10 cm step across the line): not merged
    step = flat.copy()
    step[regions == 3] = 0.9
    assert merge_similar(regions, color, step, 12.0, 0.3, 0.02, 5, rim_ratio=1.4).max() == 2


def mug_from_above(inside_depth: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A watershed result of a mug seen from above: its inside (region 2, dark, rows 6-16 x columns 11-29, 209 px)
    and its outer wall (region 3, light: rows 17-30 x columns 8-32 with two arms, rows 10-16 x columns 8-9 and
    31-32, that wrap the inside's lower part), a 19-pixel line (-1, row 17) between them; the wall 1 m away."""
    regions = np.ones((34, 40), np.int32)
    regions[17:31, 8:33], regions[10:17, 8:10], regions[10:17, 31:33] = 3, 3, 3
    regions[6:17, 11:30] = 2
    regions[17, 11:30] = -1
    color = np.zeros((34, 40, 3), np.uint8)
    color[regions == 2], color[regions == 3] = (40, 60, 40), (120, 200, 120)   # far apart in CIELAB
    depth = np.where(regions == 2, inside_depth, 1.0).astype(np.float32)
    return regions, color, depth


def test_a_part_inside_a_neighbours_outline_and_behind_it_joins_it():
    # The wall's convex hull starts at row 10, so it holds rows 10-16 of the inside: 7 x 19 = 133 of 209 px (0.64).
    regions, color, behind = mug_from_above(1.05)
    assert merge_similar(regions, color, behind, 12.0, 0.3, 0.02, 5).max() == 2        # colours too far apart
    assert merge_similar(regions, color, behind, 12.0, 0.3, 0.02, 5, nested_fraction=0.6).max() == 1
    assert merge_similar(regions, color, behind, 12.0, 0.3, 0.02, 5, nested_fraction=0.7).max() == 2
    # in front of the wall (an object before a larger one, which wraps it too): not joined
    _, _, in_front = mug_from_above(0.95)
    assert merge_similar(regions, color, in_front, 12.0, 0.3, 0.02, 5, nested_fraction=0.15).max() == 2
    # without the arms the inside lies outside the wall's hull: two objects, one behind the other
    regions[10:17, 8:10], regions[10:17, 31:33] = 1, 1
    assert merge_similar(regions, color, behind, 12.0, 0.3, 0.02, 5, nested_fraction=0.15).max() == 2


def test_far_segment_cut_by_the_top_edge_is_dropped_and_near_objects_kept():
    # Camera 0.8 m from the origin, 30 degrees down: its top image row meets a 0.4 m tall box 1.7 m ahead
    # at about 0.23 m, so that box is cut by the top edge and lies beyond most of the floor.
    objects = [scenes.Primitive("box", (0.1, 0.1, 0.1), (0.0, 0.0), (200, 40, 40)),
               scenes.Primitive("box", (0.6, 0.1, 0.4), (0.0, 1.0), (40, 40, 200))]
    frame, ids = scenes.render_scene(objects, wall_y=3.0)
    assert ids[0].max() == 2 and not (ids == 1)[:5].any()          # only the far box reaches the top row
    kept = [assign_instances(s, ids) for s in segment_frame(frame)]
    everything = [assign_instances(s, ids) for s in
                  segment_frame(frame, dataclasses.replace(SegmenterParams(), drop_far_top_segments=False))]
    assert 1 in kept and 2 not in kept
    assert 1 in everything and 2 in everything
