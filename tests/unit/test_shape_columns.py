"""Depth-shape columns (services.segmenter.shape) and how the partition reads them (services.grapher.partition)."""
import numpy as np
import pytest

from common.descriptors import SHAPE_COLUMNS, split_columns
from common.types import Frame, Intrinsics, Segment
from services.grapher.params import PartitionParams
from services.grapher.partition import filled_shape, joint_embedding, sequence_partition
from services.segmenter.shape import segment_shape_columns, shape_columns

FOCAL = 500.0


def square(side_px: int, depth_m: float = 1.0, size: int = 120):
    """A fronto-parallel square of ``side_px`` pixels at ``depth_m`` in the middle of a ``size`` image."""
    depth = np.zeros((size, size), np.float32)
    mask = np.zeros((size, size), bool)
    lo = (size - side_px) // 2
    mask[lo:lo + side_px, lo:lo + side_px] = True
    depth[mask] = depth_m
    return depth, mask, Intrinsics(FOCAL, FOCAL, size / 2, size / 2, size, size)


def grid_std(n: int, spacing: float) -> float:
    """Standard deviation of n equally spaced values: spacing * sqrt((n^2 - 1) / 12)."""
    return spacing * np.sqrt((n * n - 1) / 12)


def test_a_flat_square_has_two_equal_extents_its_side_over_root_twelve_and_no_depth_extent():
    depth, mask, intrinsics = square(50)
    columns = shape_columns(depth, mask, intrinsics)
    assert columns.shape == (SHAPE_COLUMNS,) and columns.dtype == np.float32 and columns[0] == 1.0
    expected = grid_std(50, 1.0 / FOCAL)       # 50 pixels of 2 mm at 1 m: 28.9 mm (a 1,500-point draw of 2,500)
    np.testing.assert_allclose(np.exp(columns[1:3]), expected, rtol=0.03)
    assert np.exp(columns[3]) < 1e-3            # flat: the third extent is the 1e-4 m floor
    assert columns[4:].sum() == pytest.approx(1.0) and (columns[4:] >= 0).all()


def test_twice_the_side_doubles_the_extents_and_leaves_the_d2_histogram_nearly_unchanged():
    small = shape_columns(*square(40))
    large = shape_columns(*square(80))
    np.testing.assert_allclose(large[1:3] - small[1:3], np.log(grid_std(80, 1) / grid_std(40, 1)), atol=0.03)
    assert np.abs(large[4:] - small[4:]).sum() < 0.15     # the distribution is scaled by the largest extent


def test_depth_far_behind_the_object_is_dropped_and_a_mask_without_depth_is_not_described():
    depth, mask, intrinsics = square(50)
    reference = shape_columns(depth, mask, intrinsics)
    ragged = mask.copy()
    ragged[33:37, 30:90] = True                 # a strip of the wall 1 m behind, inside the mask
    depth[33:37, 30:90][~mask[33:37, 30:90]] = 2.0
    np.testing.assert_array_equal(shape_columns(depth, ragged, intrinsics), reference)
    few = np.zeros_like(mask)
    few[60, 50:69] = True                       # 19 pixels: fewer than MIN_POINTS
    assert not shape_columns(depth, few, intrinsics).any()
    assert not shape_columns(np.zeros_like(depth), mask, intrinsics).any()
    with pytest.raises(ValueError, match="differ in shape"):
        shape_columns(depth, mask[:-1], intrinsics)


def test_a_segment_cropped_to_its_box_gets_the_columns_of_its_full_frame_mask_and_the_same_each_time():
    depth, mask, intrinsics = square(50)
    depth_mm = np.round(depth * 1000).astype(np.uint16)
    frame = Frame("v", 0, 0, np.zeros((120, 120, 3), np.uint8), depth_mm, intrinsics)
    segment = Segment.from_full_mask("v", 0, mask)
    columns = segment_shape_columns(frame, [segment, segment])
    np.testing.assert_array_equal(columns[0], shape_columns(depth, mask, intrinsics))
    np.testing.assert_array_equal(columns[0], columns[1])
    no_depth = Frame("v", 0, 0, frame.color, None, None)
    assert segment_shape_columns(no_depth, [segment]).shape == (1, SHAPE_COLUMNS)
    assert not segment_shape_columns(no_depth, [segment]).any()


def test_the_feature_vector_splits_into_phi_mid_level_and_depth_shape():
    vector = np.arange(3 * (1280 + 112 + SHAPE_COLUMNS), dtype=np.float32).reshape(3, -1)
    phi, mid, shape = split_columns(vector, "efficientnet-lite0")
    assert (phi.shape[1], mid.shape[1], shape.shape[1]) == (1280, 112, SHAPE_COLUMNS)
    np.testing.assert_array_equal(shape, vector[:, -SHAPE_COLUMNS:])
    assert split_columns(vector[:, :1392], "efficientnet-lite0")[2].shape == (3, 0)
    assert split_columns(vector[:, :50], "hog-color")[0].shape == (3, 50)
    with pytest.raises(ValueError, match="depth-shape"):
        split_columns(vector[:, :1400], "efficientnet-lite0")


def test_undescribed_masks_take_their_sequences_mean_or_else_all_masks_mean():
    shape = np.zeros((5, SHAPE_COLUMNS), np.float32)
    shape[0, :2], shape[1, :2], shape[3, :2] = (1, 2.0), (1, 4.0), (1, 9.0)
    sequence = np.array([0, 0, 0, 1, 2])
    values = filled_shape(shape, sequence)
    assert values.shape == (5, SHAPE_COLUMNS - 1)
    np.testing.assert_allclose(values[:, 0], [2.0, 4.0, 3.0, 9.0, 5.0])    # mask 2: (2 + 4) / 2; mask 4: 15 / 3
    assert filled_shape(np.zeros((5, SHAPE_COLUMNS)), sequence) is None     # no depth anywhere
    with pytest.raises(ValueError, match="NaN"):
        filled_shape(np.full((5, SHAPE_COLUMNS), np.nan), sequence)
    with pytest.raises(ValueError, match="12"):
        filled_shape(shape[:, :4], sequence)


def test_depth_shape_separates_two_categories_that_look_the_same():
    rng = np.random.default_rng(0)
    n_seq, per = 24, 10
    sequence = np.repeat(np.arange(n_seq), per)
    category = (np.arange(n_seq) % 2)[sequence]
    embeddings = rng.normal(size=(len(sequence), 16)).astype(np.float32)   # colour says nothing
    shape = np.zeros((len(sequence), SHAPE_COLUMNS), np.float32)
    shape[:, 0] = 1
    shape[:, 1:] = rng.normal(scale=0.1, size=(len(sequence), SHAPE_COLUMNS - 1)) + 3.0 * category[:, None]
    shape[::7, :] = 0                            # some masks without depth
    params = PartitionParams(n_neighbors=5)
    labels = sequence_partition(embeddings, sequence, 2, seed=0, params=params, shape=shape)
    agreement = np.mean(labels == category)
    assert max(agreement, 1 - agreement) == 1.0
    off = sequence_partition(embeddings, sequence, 2, seed=0, params=PartitionParams(n_neighbors=5, shape_weight=0),
                             shape=shape)
    np.testing.assert_array_equal(off, sequence_partition(embeddings, sequence, 2, seed=0, params=params))
    assert max(np.mean(off == category), np.mean(off != category)) < 0.8
    # no mask described: as without the columns
    np.testing.assert_array_equal(sequence_partition(embeddings, sequence, 2, seed=0, params=params,
                                                     shape=np.zeros_like(shape)), off)


def test_joint_embedding_scales_each_part_to_unit_mean_squared_norm():
    rng = np.random.default_rng(1)
    e, mid, values = rng.normal(size=(30, 8)) * 50, rng.normal(size=(30, 4)), rng.normal(size=(30, 11)) + 7
    joined = joint_embedding(e, mid, 1.0, values, 0.5).astype(np.float64)
    assert joined.shape == (30, 23)
    for part, weight in ((joined[:, :8], 1.0), (joined[:, 8:12], 1.0), (joined[:, 12:], 0.5)):
        np.testing.assert_allclose(part.mean(axis=0), 0, atol=1e-5)
        assert np.mean(np.sum(part ** 2, axis=1)) == pytest.approx(weight ** 2, rel=1e-4)
    np.testing.assert_array_equal(joint_embedding(e, mid, 1.0), joint_embedding(e, mid, 1.0, values, 0.0))
