"""The offline evaluation end to end: collecting masks from recordings and data-set layouts, the rws eval CLI."""
import json

import cv2
import numpy as np
import pytest

from common.recording import iter_recording
from common.types import Segment
from rws.cli import main
from rws.evaluate import METHODS, MaskSet, MethodParams, NoMasksError, collect_masks, run_methods
from rws.testing import datasets as dataset_fixtures
from services.featurizer.extractors import make_extractor
from services.recorder.synth import generate, preset_config
from services.tracker.tracking import MIN_TRACK_LENGTH
from services.trainer.projection import TrainParams

FAST = MethodParams(n_triplets=600, train=TrainParams(epochs=1))


@pytest.fixture(scope="module")
def tiny_recording(tmp_path_factory):
    path = str(tmp_path_factory.mktemp("rec") / "tiny.mcap")
    config = preset_config("turntable", seed=1, n_categories=3, instances_per_category=2, videos_per_instance=2,
                           frames_per_video=5, width=160, height=120, sensor="ideal")
    generate(config, path)
    return path


def test_given_segmentation_gives_one_sequence_per_turntable_video(tiny_recording):
    masks = collect_masks(iter_recording(tiny_recording), "given", make_extractor("hog-color"), min_sequence_length=2)
    assert len(masks.video_ids) == 12 and len(masks.sequence_ids) == 12
    assert len(masks.features) == 60
    assert masks.shape.shape == (60, 0)    # hog-color's vectors carry no depth-shape columns, live or offline
    # every sequence holds one instance, and its category is that instance's
    for s in range(12):
        assert len(set(masks.instance[masks.sequence_index == s])) == 1
    assert set(masks.category) == {0, 1, 2}
    assert np.all(masks.category == (masks.instance - 1) // 2)


def test_short_sequences_are_skipped_and_counted(tiny_recording):
    # no five-frame video reaches six frames, so nothing is usable, and the error says why
    with pytest.raises(NoMasksError, match="all 12 tracked sequences had fewer than 6 frames"):
        collect_masks(iter_recording(tiny_recording), "given", make_extractor("hog-color"), min_sequence_length=6)


def test_default_minimum_track_drops_short_tracks_but_keeps_a_data_sets_own_videos(tiny_recording):
    # five-frame videos: shorter than MIN_TRACK_LENGTH as IoU tracks, long enough as per-object videos
    assert MIN_TRACK_LENGTH > 5
    with pytest.raises(NoMasksError, match=f"fewer than {MIN_TRACK_LENGTH} frames"):
        collect_masks(iter_recording(tiny_recording), "given", make_extractor("hog-color"))
    masks = collect_masks(iter_recording(tiny_recording), "given", make_extractor("hog-color"), track_by_instance=True)
    assert len(masks.sequence_ids) == 12 and len(masks.features) == 60


def test_eval_cli_writes_json_report_and_uses_the_cache(tiny_recording, tmp_path):
    out = tmp_path / "r.json"
    args = [tiny_recording, "--seg", "both", "--seeds", "1", "--triplets", "500", "--epochs", "1", "--min-sequence-length", "2",
            "--extractor", "hog-color", "--cache-dir", str(tmp_path / "cache"), "--json", str(out),
            "--report", str(tmp_path / "report"), "--quiet"]
    assert main(["eval", *args]) == 0
    results = json.loads(out.read_text())
    assert results["n_categories"] == 3
    for mode in ("given", "auto"):
        r = results["modes"][mode]
        assert set(r["methods"]) == set(METHODS)
        assert r["features_from_cache"] is False
        assert "masks_and_features_s" in r["timings"]
    assert results["modes"]["auto"]["segmentation"]["n_frames"] == 60
    failures = results["modes"]["auto"]["segmentation"]["failures"]
    assert 1 <= len(failures) <= 3 and len({f["video"] for f in failures}) == len(failures)
    assert [f["errors"] for f in failures] == sorted((f["errors"] for f in failures), reverse=True)
    for name in ("report.md", "accuracy.png", "graph-given.png", "clusters-auto.png", "segmentation-failures-auto.png"):
        assert (tmp_path / "report" / name).stat().st_size > 0
    report = (tmp_path / "report" / "report.md").read_text()
    assert "segmentation-failures-auto.png" in report and f"{failures[0]['video']} #{failures[0]['frame']}" in report
    # one tile a failure, 160 x 120 frames side by side, a title line each and the legend below
    picture = cv2.imread(str(tmp_path / "report" / "segmentation-failures-auto.png"))
    assert picture.shape == (len(failures) * (120 + 4) + 20, 2 * 160 + 4, 3)
    assert main(["eval", *args]) == 0
    cached = json.loads(out.read_text())
    assert cached["modes"]["given"]["features_from_cache"] is True
    assert cached["modes"]["auto"]["segmentation"]["failures"] == failures     # kept with the cached masks
    assert cv2.imread(str(tmp_path / "report" / "segmentation-failures-auto.png")).shape == picture.shape


def test_eval_cli_on_bad_input_says_what_is_wrong(tmp_path, capsys):
    assert main(["eval", str(tmp_path / "missing.mcap"), "--quiet"]) == 2
    assert "no such recording" in capsys.readouterr().err
    corrupt = tmp_path / "corrupt.mcap"
    corrupt.write_bytes(b"\x89MCAP0\r\n" + b"garbage" * 100)
    assert main(["eval", str(corrupt), "--quiet", "--no-cache"]) == 2
    assert "corrupt.mcap" in capsys.readouterr().err


def test_eval_says_a_truncated_recording_is_truncated(tiny_recording, tmp_path, capsys):
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(open(tiny_recording, "rb").read()[:20000])
    assert main(["eval", str(cut), "--quiet", "--no-cache"]) == 2
    err = capsys.readouterr().err
    assert "truncated" in err and "20,000 bytes" in err


def test_eval_of_one_frame_videos_says_why_no_sequence_forms(core50_sample, capsys):
    assert main(["eval", core50_sample, "--dataset", "core50", "--seg", "given", "--extractor", "hog-color",
                 "--quiet", "--no-cache"]) == 2
    err = capsys.readouterr().err
    assert "fewer than 2 frames" in err and "a video of one frame makes no sequence" in err
    assert "{" not in err          # a sentence, not a Python dict


def test_eval_on_a_core50_layout(tmp_path):
    dataset_fixtures.write_core50(str(tmp_path / "c50"), sessions=(1, 2, 3), objects=(1, 2, 6, 7),
                                         frames=(0, 1, 2))
    out = tmp_path / "c50.json"
    assert main(["eval", str(tmp_path / "c50"), "--dataset", "core50", "--seeds", "1", "--triplets", "300",
                 "--epochs", "1", "--extractor", "hog-color", "--no-cache", "--quiet", "--json", str(out)]) == 0
    results = json.loads(out.read_text())
    given = results["modes"]["given"]
    # a CORe50 folder is one tracked object: 3 sessions x 4 objects, 3 frames each
    assert given["n_sequences"] == 12 and given["n_masks"] == 36
    assert results["modes_skipped"]["auto"] == "the data set has no depth images"
    assert results["n_categories"] == 2


@pytest.fixture(scope="module")
def rendered_turntable(tmp_path_factory):
    """2 categories x 2 instances x 2 videos x 4 frames, rendered at the Kinect's 640x480 (RGB-D Object's camera)."""
    path = str(tmp_path_factory.mktemp("rendered") / "turntable.mcap")
    generate(preset_config("turntable", seed=3, n_categories=2, instances_per_category=2, videos_per_instance=2,
                           frames_per_video=4, width=640, height=480, sensor="ideal"), path)
    return path


@pytest.mark.parametrize("layout, write, n_categories", [
    ("rgbd-object", dataset_fixtures.recording_to_rgbd_object, 2),
    ("ycb-video", dataset_fixtures.recording_to_ycb_video, 4),      # a YCB class is one object
    ("folder", dataset_fixtures.recording_to_folder, 2),
])
def test_eval_on_a_published_layout_in_both_modes(rendered_turntable, tmp_path, layout, write, n_categories):
    root = str(tmp_path / layout)
    n_frames = write(rendered_turntable, root)
    assert n_frames == 32
    out = tmp_path / "results.json"
    assert main(["eval", root, "--dataset", layout, "--seg", "both", "--seeds", "1", "--triplets", "300",
                 "--epochs", "1", "--min-sequence-length", "2", "--extractor", "hog-color", "--no-cache", "--quiet", "--json", str(out)]) == 0
    results = json.loads(out.read_text())
    assert results["n_categories"] == n_categories and "modes_skipped" not in results
    given, auto = results["modes"]["given"], results["modes"]["auto"]
    # given: the data set's mask of the one object in each frame; one sequence per video
    assert given["n_masks"] == 32 and given["n_sequences"] == 8 and given["n_videos"] == 8
    # auto: every frame segmented from depth and scored against the data set's masks
    assert auto["segmentation"]["n_frames"] == 32 and auto["segmentation"]["n_gt"] == 32
    assert auto["segmentation"]["recall"] > 0.5
    # the same scores per object size (every instance in one bin) and per frame (one object a frame here)
    by_size, per_frame = auto["segmentation"]["by_size"], auto["segmentation"]["per_frame"]
    assert sum(b["n_gt"] for b in by_size.values()) == 32
    assert sum(b["n_gt_matched"] for b in by_size.values()) == auto["segmentation"]["n_matched"]
    assert per_frame["all_found"] == pytest.approx(auto["segmentation"]["recall"])
    for mode in (given, auto):
        assert set(mode["methods"]) == set(METHODS)      # the paper's six rows and the four added since


def test_rgbd_object_crops_give_the_depth_shape_columns_of_the_full_frames(rendered_turntable, tmp_path):
    """The Washington layout's crops (depth crop + _loc.txt) back-project like the frames they were cut from.

    The reader assumes RGB-D Object's Kinect (f = 570.3 px, centre (320, 240), _loc.txt 1-based: a crop's
    centre at 320 - x) where the render has f = 576 px and its centre at 319.5 - x in the crop: the crop's points
    are then the full frame's scaled by 576 / 570.3 across the view and looked at from half a pixel aside, so each
    log extent differs by about log(576 / 570.3) = 0.0099 and the D2 histogram (distances over the largest extent,
    so the scale cancels) only by pairs on a bin's edge."""
    from services.recorder.datasets import open_dataset
    from services.segmenter.shape import segment_shape_columns
    root = str(tmp_path / "rgbd")
    assert dataset_fixtures.recording_to_rgbd_object(rendered_turntable, root) == 32

    def columns(frame, gt):
        segment = Segment.from_full_mask(frame.video_id, frame.index, gt.instance_mask > 0)   # one object a frame
        return segment_shape_columns(frame, [segment])[0]

    # a crop is found again by its corner in the frame and its mask's area (the layout sorts videos by name)
    full = {}
    for frame, gt in iter_recording(rendered_turntable):
        mask = gt.instance_mask > 0
        x0, y0, _, _ = dataset_fixtures.crop_window(mask)
        full[(x0, y0, int(mask.sum()))] = columns(frame, gt)
    crops = {}
    for frame, gt in open_dataset("rgbd-object", root).iter_frames():
        i = frame.intrinsics
        corner = int(round(320 - i.cx)), int(round(240 - i.cy))
        crops[corner + (int((gt.instance_mask > 0).sum()),)] = columns(frame, gt)
    assert len(full) == len(crops) == 32 and set(full) == set(crops)
    full, crops = np.array([full[k] for k in sorted(full)]), np.array([crops[k] for k in sorted(full)])
    assert np.all(full[:, 0] == 1) and np.all(crops[:, 0] == 1)                    # every mask described
    np.testing.assert_allclose(crops[:, 1:4], full[:, 1:4], atol=0.0099 + 1e-3)
    assert np.abs(crops[:, 4:] - full[:, 4:]).max() < 0.05
    # and rws eval's collection reads them from the layout for every mask
    masks = collect_masks(open_dataset("rgbd-object", root).iter_frames(), "given",
                          make_extractor("efficientnet-lite0"), min_sequence_length=2)
    assert masks.shape.shape == (32, 12) and np.all(masks.shape[:, 0] == 1)


def test_weighted_graph_beats_kmeans_end_to_end(tmp_path):
    """Render, segment (given), track, featurize with the CNN and compare: the paper's claim, small."""
    path = str(tmp_path / "e2e.mcap")
    config = preset_config("turntable", seed=0, n_categories=4, instances_per_category=3, videos_per_instance=2,
                           frames_per_video=10, width=160, height=120, sensor="ideal")
    generate(config, path)
    masks = collect_masks(iter_recording(path), "given", make_extractor("efficientnet-lite0"))
    assert len(masks.features) == 240 and len(masks.sequence_ids) == 24
    # Phi and the mid-level columns the featurizer sends after it, apart; both kept by the cache file
    assert masks.features.shape[1] == 1280 and masks.mid_level.shape == (240, 112)
    # and each mask's depth-shape columns (services.segmenter.shape), computed from the recording's depth
    assert masks.shape.shape == (240, 12) and masks.shape[:, 0].mean() > 0.9
    masks.save(str(tmp_path / "masks.npz"))
    back = MaskSet.load(str(tmp_path / "masks.npz"))
    np.testing.assert_array_equal(back.mid_level, masks.mid_level)
    np.testing.assert_array_equal(back.shape, masks.shape)
    scores, _, _ = run_methods(masks, 4, seeds=[0, 1], params=MethodParams(n_triplets=5000),
                               methods=["kmeans", "rws-weighted"])
    assert scores["rws-weighted"]["acc"]["mean"] > scores["kmeans"]["acc"]["mean"]


def test_eval_categories_takes_a_positive_int_or_auto(tiny_recording, tmp_path, capsys):
    from rws.cli import _eval_options, build_parser
    assert _eval_options(build_parser().parse_args(["eval", "x.mcap", "--categories", "4"])).n_categories == 4
    assert _eval_options(build_parser().parse_args(["eval", "x.mcap", "--categories", "auto"])).n_categories == "auto"
    assert _eval_options(build_parser().parse_args(["eval", "x.mcap"])).n_categories is None
    with pytest.raises(SystemExit):
        build_parser().parse_args(["eval", "x.mcap", "--categories", "0"])


def test_eval_on_a_slice_of_the_real_dev_set_estimates_k_and_scores_every_method(fruits360, tmp_path):
    out = tmp_path / "fruits.json"
    assert main(["eval", fruits360, "--dataset", "rgbd-object", "--stride", "4", "--seg", "given", "--seeds", "1",
                 "--categories", "auto", "--triplets", "1000", "--epochs", "1", "--json", str(out), "--quiet",
                 "--no-cache"]) == 0
    results = json.loads(out.read_text())
    given = results["modes"]["given"]
    assert given["n_sequences"] == 66 and given["n_masks"] == 66 * 6     # 66 videos, every 4th of 24 frames
    categories = given["categories"]
    assert categories["true"] == 5 and categories["used"] == "auto"
    assert len(categories["estimated"]) == 1 and 3 <= categories["estimated"][0] <= 11
    assert set(given["methods"]) == set(METHODS)
    for scores in given["methods"].values():
        assert 0 <= scores["acc"]["mean"] <= 100 and -1 <= scores["ari"]["mean"] <= 1 and 0 <= scores["nmi"]["mean"] <= 1
