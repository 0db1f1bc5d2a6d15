"""Featurizer: weight loading, ImageNet sanity, feature properties, crops, helpers."""
from __future__ import annotations

import numpy as np
import pytest
import timm
import torch
from sklearn.datasets import load_sample_image
from timm.data import ImageNetInfo

from common.descriptors import split_mid_level
from common.types import Frame, Segment
from services.featurizer import (BACKGROUND_GREY, EfficientNetLite0Extractor, FeatureExtractor,
                                 HogColorExtractor, crop_segment, featurize, featurize_segments,
                                 make_extractor)
from services.featurizer import backbone


def _centre_square(image: np.ndarray) -> np.ndarray:
    h, w = image.shape[:2]
    s = min(h, w)
    return np.ascontiguousarray(image[(h - s) // 2:(h - s) // 2 + s, (w - s) // 2:(w - s) // 2 + s])


@pytest.fixture(scope="module")
def photos() -> dict[str, np.ndarray]:
    return {name: _centre_square(load_sample_image(f"{name}.jpg")) for name in ("china", "flower")}


@pytest.fixture(scope="module")
def lite0() -> EfficientNetLite0Extractor:
    return EfficientNetLite0Extractor(num_threads=2)


def _class_index(name: str) -> int:
    info = ImageNetInfo()
    matches = [i for i in range(1000) if info.index_to_description(i).split(",")[0] == name]
    assert len(matches) == 1, name
    return matches[0]


# -- weights ---------------------------------------------------------------------------------------

def test_key_mapping_covers_timm_model_exactly():
    source = torch.load(backbone.default_weights_path(), map_location="cpu", weights_only=True)
    converted = backbone.convert_lite0_state_dict(source)
    target = timm.create_model(backbone.TIMM_ARCH, pretrained=False).state_dict()
    assert set(converted) == set(target)
    assert all(converted[k].shape == target[k].shape for k in target)
    model = timm.create_model(backbone.TIMM_ARCH, pretrained=False)
    result = model.load_state_dict(converted, strict=True)
    assert not result.missing_keys and not result.unexpected_keys


@pytest.mark.parametrize("source, expected", [
    ("_conv_stem.weight", "conv_stem.weight"),
    ("_bn0.running_var", "bn1.running_var"),
    ("_blocks.0._depthwise_conv.weight", "blocks.0.0.conv_dw.weight"),
    ("_blocks.0._project_conv.weight", "blocks.0.0.conv_pw.weight"),
    ("_blocks.0._bn2.bias", "blocks.0.0.bn2.bias"),
    ("_blocks.1._expand_conv.weight", "blocks.1.0.conv_pw.weight"),
    ("_blocks.3._depthwise_conv.weight", "blocks.2.0.conv_dw.weight"),
    ("_blocks.4._bn0.weight", "blocks.2.1.bn1.weight"),
    ("_blocks.10._bn1.running_mean", "blocks.4.2.bn2.running_mean"),
    ("_blocks.11._expand_conv.weight", "blocks.5.0.conv_pw.weight"),
    ("_blocks.15._project_conv.weight", "blocks.6.0.conv_pwl.weight"),
    ("_blocks.15._bn2.weight", "blocks.6.0.bn3.weight"),
    ("_conv_head.weight", "conv_head.weight"),
    ("_bn1.num_batches_tracked", "bn2.num_batches_tracked"),
    ("_fc.bias", "classifier.bias"),
])
def test_key_mapping_by_name(source, expected):
    assert backbone.lite0_timm_key(source) == expected


@pytest.mark.parametrize("key", ["_blocks.16._bn0.weight", "_blocks.0._expand_conv.weight",
                                 "_blocks.2._se_reduce.weight", "_dropout.p", "conv_stem.weight"])
def test_key_mapping_rejects_unknown_keys(key):
    with pytest.raises(KeyError):
        backbone.lite0_timm_key(key)


def test_batchnorm_eps_is_tensorflows(lite0):
    eps = {m.eps for m in lite0.model.modules() if isinstance(m, torch.nn.BatchNorm2d)}
    assert eps == {1e-3}


def test_input_scaling_matches_stem_batchnorm_statistics(lite0, photos):
    # The stem BN's running variance was accumulated on training inputs: real
    # photos in the right scaling reproduce it, ImageNet mean/std inflates it ~5x.
    images = np.stack([p[::2, ::2][:200, :200] for p in photos.values()]).astype(np.float32) / 255
    running_var = lite0.model.bn1.running_var + 1e-3
    ratios = {}
    for tag, mean, std in [("half", 0.5, 0.5), ("imagenet", np.array([0.485, 0.456, 0.406]),
                                                 np.array([0.229, 0.224, 0.225]))]:
        x = torch.from_numpy(((images - mean) / std).astype(np.float32)).permute(0, 3, 1, 2)
        with torch.inference_mode():
            stem = lite0.model.conv_stem(x.contiguous())
        ratios[tag] = float((stem.var(dim=(0, 2, 3)) / running_var).median())
    assert 0.5 < ratios["half"] < 2.0
    assert ratios["imagenet"] > 3.0


def test_background_grey_normalises_to_zero():
    assert (BACKGROUND_GREY - backbone.INPUT_MEAN) / backbone.INPUT_STD == 0.0


# -- ImageNet sanity -------------------------------------------------------------------------------

@pytest.mark.parametrize("input_size", [224, 160])
def test_photos_get_sensible_imagenet_classes(lite0, photos, input_size):
    # Seen by hand: china.jpg (a Chinese temple) -> palace / bell cote /
    # monastery at both sizes; flower.jpg (a close-up blossom) -> daisy first
    # at 224, second after mushroom at 160.
    lite0.input_size = input_size
    try:
        top5 = lite0.classify([photos["china"], photos["flower"]], top_k=5)
    finally:
        lite0.input_size = 160
    china, flower = ({i for i, _ in row} for row in top5)
    assert _class_index("palace") in china
    assert _class_index("monastery") in china
    assert _class_index("daisy") in flower
    probabilities = [p for row in top5 for _, p in row]
    assert all(0 <= p <= 1 for p in probabilities)
    assert all(row[0][1] >= row[-1][1] for row in top5)


# -- features --------------------------------------------------------------------------------------

def _mixed_crops(photos) -> list[np.ndarray]:
    china, flower = photos["china"], photos["flower"]
    return [china, flower, china[50:130, 100:180].copy(), flower[::4, ::4].copy(),
            np.full((60, 60, 3), BACKGROUND_GREY, np.uint8)]


def test_lite0_features_shape_finite_deterministic(lite0, photos):
    crops = _mixed_crops(photos)
    first = lite0.extract(crops)
    assert first.shape == (5, 1280 + 112) and first.dtype == np.float32
    assert np.isfinite(first).all()
    assert (first[:, :1280] >= 0).all()        # Phi: averaged ReLU6 activations
    np.testing.assert_array_equal(first, lite0.extract(crops))
    assert lite0.extract([]).shape == (0, 1280 + 112)


def test_lite0_columns_are_timms_pooled_features_then_stage_4s_mean(lite0, photos):
    """Phi is what timm's own forward gives before the classifier; the last 112 columns are the mean over
    the map of what timm's blocks[4] outputs, read here with a forward hook on timm's own forward pass."""
    crops = _mixed_crops(photos)
    taps = []
    hook = lite0.model.blocks[4].register_forward_hook(lambda module, args, out: taps.append(out))
    try:
        with torch.inference_mode():
            x = lite0._to_tensor(crops)
            phi = lite0.model.forward_head(lite0.model.forward_features(x), pre_logits=True).numpy()
    finally:
        hook.remove()
    assert taps[0].shape[1] == 112
    phi_ours, mid_ours = split_mid_level(lite0.extract(crops), lite0.name)
    np.testing.assert_allclose(phi_ours, phi, atol=1e-5, rtol=0)
    np.testing.assert_allclose(mid_ours, taps[0].mean(dim=(2, 3)).numpy(), atol=1e-5, rtol=0)


def test_lite0_batching_does_not_change_features(lite0, photos):
    crops = _mixed_crops(photos)
    together = lite0.extract(crops)
    lite0.batch_size = 1
    try:
        one_by_one = lite0.extract(crops)
    finally:
        lite0.batch_size = 64
    np.testing.assert_allclose(one_by_one, together, atol=1e-4, rtol=0)


def test_lite0_rejects_bad_inputs(lite0):
    with pytest.raises(ValueError, match="uint8"):
        lite0.extract([np.zeros((10, 10, 3), np.float32)])
    with pytest.raises(ValueError, match="uint8"):
        lite0.extract([np.zeros((10, 10), np.uint8)])
    with pytest.raises(ValueError, match="input_size"):
        EfficientNetLite0Extractor(input_size=16)


def test_hog_color_dims_and_determinism(photos):
    extractor = make_extractor("hog-color")
    assert isinstance(extractor, FeatureExtractor) and extractor.name == "hog-color"
    assert extractor.dim == 7 * 7 * 4 * 9 + 8 * 4 * 4 == 1892
    crops = _mixed_crops(photos)
    features = extractor.extract(crops)
    assert features.shape == (5, 1892) and features.dtype == np.float32
    np.testing.assert_array_equal(features, extractor.extract(crops))
    # Each textured crop has two unit-norm parts; the all-grey crop has none.
    np.testing.assert_allclose(np.linalg.norm(features[:4], axis=1), np.sqrt(2), rtol=1e-5)
    assert not features[4].any()
    assert HogColorExtractor(hog_size=32, cell=8, hsv_bins=(4, 2, 2)).dim == 3 * 3 * 36 + 16


def test_hog_color_ignores_background_grey_in_colour():
    red = np.zeros((40, 40, 3), np.uint8)
    red[..., 0] = 200
    on_grey = np.full((80, 80, 3), BACKGROUND_GREY, np.uint8)
    on_grey[20:60, 20:60] = red
    extractor = HogColorExtractor()
    colour = extractor.extract([red, on_grey])[:, extractor.hog_dim:]
    np.testing.assert_allclose(colour[0], colour[1], atol=1e-6)


def test_make_extractor_unknown_name():
    with pytest.raises(ValueError, match="unknown extractor"):
        make_extractor("resnet50")


# -- crops -----------------------------------------------------------------------------------------

def _frame(height=60, width=80) -> np.ndarray:
    rng = np.random.default_rng(0)
    # Never equal to BACKGROUND_GREY, so any grey pixel in a crop was painted.
    return rng.integers(128, 256, size=(height, width, 3), dtype=np.uint8)


def _l_shaped_segment() -> Segment:
    mask = np.zeros((10, 20), bool)          # box 20 wide, 10 high
    mask[:, :5] = True
    mask[7:, :] = True
    return Segment("v", 3, (30, 20, 50, 30), mask)


def test_crop_segment_greys_exactly_outside_the_mask():
    frame, segment = _frame(), _l_shaped_segment()
    crop = crop_segment(frame, segment, context=0.1)
    assert crop.shape == (24, 24, 3) and crop.dtype == np.uint8   # ceil(20 * 1.2)
    # The 24x24 square centred on the box starts at x = 28, y = 13.
    expected_mask = np.zeros((24, 24), bool)
    expected_mask[7:17, 2:22] = segment.mask
    np.testing.assert_array_equal(crop[expected_mask], frame[13:37, 28:52][expected_mask])
    assert (crop[~expected_mask] == BACKGROUND_GREY).all()


def test_crop_segment_keep_and_blur_modes():
    frame, segment = _frame(), _l_shaped_segment()
    np.testing.assert_array_equal(crop_segment(frame, segment, background="keep"), frame[13:37, 28:52])
    blurred = crop_segment(frame, segment, background="blur")
    inside = np.zeros((24, 24), bool)
    inside[7:17, 2:22] = segment.mask
    np.testing.assert_array_equal(blurred[inside], frame[13:37, 28:52][inside])
    assert blurred[~inside].std() < frame[13:37, 28:52][~inside].std()


def test_crop_segment_pads_outside_the_image_and_resizes():
    frame = _frame()
    corner = Segment("v", 0, (0, 0, 10, 10), np.ones((10, 10), bool))
    crop = crop_segment(frame, corner, context=0.5, background="keep")   # 20x20 from (-5, -5)
    assert crop.shape == (20, 20, 3)
    assert (crop[:5] == BACKGROUND_GREY).all() and (crop[:, :5] == BACKGROUND_GREY).all()
    np.testing.assert_array_equal(crop[5:, 5:], frame[:15, :15])
    assert crop_segment(frame, corner, out_size=32).shape == (32, 32, 3)


def test_whole_image_segment():
    frame = _frame(48, 64)
    whole = Segment.from_full_mask("core50", 0, np.ones((48, 64), bool))
    crop = crop_segment(frame, whole, context=0.0)
    assert crop.shape == (64, 64, 3)
    np.testing.assert_array_equal(crop[8:56], frame)
    assert (crop[:8] == BACKGROUND_GREY).all() and (crop[56:] == BACKGROUND_GREY).all()


def test_crop_segment_rejects_bad_segments():
    frame = _frame()
    with pytest.raises(ValueError, match="empty mask"):
        crop_segment(frame, Segment("v", 1, (0, 0, 4, 4), np.zeros((4, 4), bool)))
    with pytest.raises(ValueError, match="does not match"):
        crop_segment(frame, Segment("v", 1, (0, 0, 4, 4), np.ones((3, 4), bool)))
    with pytest.raises(ValueError, match="outside"):
        crop_segment(frame, Segment("v", 1, (70, 0, 90, 4), np.ones((4, 20), bool)))
    with pytest.raises(ValueError, match="background"):
        crop_segment(frame, _l_shaped_segment(), background="white")


# -- featurize -------------------------------------------------------------------------------------

class _NaNExtractor(FeatureExtractor):
    name, dim = "nan", 3

    def extract(self, crops):
        out = np.zeros((len(crops), 3), np.float32)
        out[-1, 1] = np.nan
        return out


def test_featurize_matches_direct_extraction_in_chunks():
    frame, segment = _frame(), _l_shaped_segment()
    corner = Segment("v", 3, (0, 0, 10, 10), np.ones((10, 10), bool))
    pairs = [(frame, segment), (frame, corner), (frame, segment)]
    extractor = HogColorExtractor()
    features = featurize(pairs, extractor, chunk_size=2)
    direct = extractor.extract([crop_segment(frame, s) for _, s in pairs])
    np.testing.assert_array_equal(features, direct)

    frames = {("v", 3): Frame("v", 3, 0, frame, None, None)}
    np.testing.assert_array_equal(featurize_segments(frames, [segment, corner, segment], extractor,
                                                     chunk_size=2), direct)
    with pytest.raises(KeyError, match="no frame"):
        featurize_segments(frames, [Segment("w", 0, (0, 0, 2, 2), np.ones((2, 2), bool))], extractor)


def test_featurize_rejects_non_finite_features():
    frame, segment = _frame(), _l_shaped_segment()
    with pytest.raises(ValueError, match="non-finite"):
        featurize([(frame, segment)] * 2, _NaNExtractor())


def test_frame_features_append_the_segmenters_depth_shape_columns_to_listed_layouts_only(lite0):
    from services.featurizer.featurize import frame_features, featurize
    color, segment = _frame(), _l_shaped_segment()
    shape = np.zeros((2, 12), np.float32)
    shape[0] = [1, -3, -3.5, -6] + [0.125] * 8
    vectors = frame_features(color, [segment, segment], lite0, shape)
    assert vectors.shape == (2, lite0.dim + 12)
    np.testing.assert_array_equal(vectors[:, :lite0.dim], featurize([(color, segment)] * 2, lite0))
    np.testing.assert_array_equal(vectors[:, lite0.dim:], shape)
    assert frame_features(color, [segment], lite0).shape == (1, lite0.dim)       # none sent: none appended
    assert frame_features(color, [], lite0, np.zeros((0, 12), np.float32)).shape == (0, lite0.dim + 12)
    hog = make_extractor("hog-color")
    assert frame_features(color, [segment], hog, shape[:1]).shape == (1, hog.dim)    # no listed layout
    with pytest.raises(ValueError, match="depth-shape columns for 1 segments"):
        frame_features(color, [segment], lite0, shape)
