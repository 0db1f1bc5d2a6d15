import json
import logging
import os
import shutil

import cv2
import numpy as np
import pytest

from services.recorder.datasets import DatasetError, open_dataset
from rws.testing.datasets import (BACKGROUND_MM, YCB_CLASSES, YCB_K, object_box, object_color, object_depth_mm, rgbd_loc,
                              write_core50, write_folder, write_png, write_rgbd_object, write_ycb_video)


def read_all(source):
    return list(source.iter_frames())


def box_mask(shape, box):
    x0, y0, x1, y1 = box
    out = np.zeros(shape, bool)
    out[y0:y1, x0:x1] = True
    return out


def assert_timestamps_increase(items):
    stamps = [f.timestamp_ns for f, _ in items]
    assert all(b > a for a, b in zip(stamps, stamps[1:]))


def corrupt(path):
    with open(path, "wb") as f:
        f.write(b"\x89PNG\r\n\x1a\n this is not a png")


# ------------------------------------------------------------------ CORe50

def test_core50_fixture_videos_labels_and_frames(tmp_path):
    write_core50(tmp_path, sessions=(1, 2), objects=(1, 6, 11), frames=(0, 1, 2))
    source = open_dataset("core50", tmp_path)
    assert source.one_object_per_video and not source.has_depth
    assert source.category_names[:3] == ["plug_adapter", "mobile_phone", "scissors"]
    assert len(source.category_names) == 10 and source.n_frames == 18
    items = read_all(source)
    assert len(items) == 18 and source.skipped == {}
    videos = list(dict.fromkeys(f.video_id for f, _ in items))
    assert videos == ["s1/o1", "s1/o6", "s1/o11", "s2/o1", "s2/o6", "s2/o11"]
    for frame, truth in items:
        obj = int(frame.video_id.split("/o")[1])
        assert frame.color.dtype == np.uint8 and frame.color.shape == (32, 32, 3)
        assert tuple(frame.color[0, 0]) == object_color(obj)          # RGB, not cv2's BGR
        assert frame.depth_mm is None and frame.intrinsics is None
        assert truth.instance_mask.dtype == np.uint16 and (truth.instance_mask == obj).all()
        assert truth.instance_category == {obj: (obj - 1) // 5}
        assert (truth.video_id, truth.index) == (frame.video_id, frame.index)
    assert [f.index for f, _ in items[:3]] == [0, 1, 2]
    # 20 fps inside a video, strictly increasing over the pass
    assert items[1][0].timestamp_ns - items[0][0].timestamp_ns == 50_000_000
    assert_timestamps_increase(items)
    # the tree itself is also a valid root
    assert open_dataset("core50", tmp_path / "core50_128x128").n_frames == 18


def test_core50_depth_is_read_only_with_a_stated_scale(tmp_path):
    write_core50(tmp_path, sessions=(1,), objects=(3,), frames=(0, 1), depth_units=np.uint8)
    plain = open_dataset("core50", tmp_path)
    assert not plain.has_depth and all(f.depth_mm is None for f, _ in read_all(plain))
    scaled = open_dataset("core50", tmp_path, depth_mm_per_unit=10.0)
    assert scaled.has_depth
    for frame, _ in read_all(scaled):
        assert frame.depth_mm.dtype == np.uint16 and (frame.depth_mm == 30).all()
    # depth maps in a tree of their own, the scale given as text (as from a command line)
    folder = tmp_path / "core50_128x128" / "s1" / "o3"
    depth_folder = tmp_path / "depth" / "s1" / "o3"
    depth_folder.mkdir(parents=True)
    for p in folder.glob("D_*.png"):
        p.rename(depth_folder / p.name)
    apart = open_dataset("core50", tmp_path, depth_root=tmp_path / "depth", depth_mm_per_unit="2")
    assert [int(f.depth_mm[0, 0]) for f, _ in read_all(apart)] == [6, 6]
    os.remove(depth_folder / "D_01_03_001.png")
    items = read_all(apart)
    assert items[1][0].depth_mm is None
    assert apart.skipped == {"missing depth image (frame read without depth)": 1}


def test_core50_chooses_between_trees(tmp_path):
    write_core50(tmp_path, objects=(1,), frames=(0,), size=16, tree="core50_128x128")
    with pytest.raises(DatasetError, match="core50_350x350"):
        open_dataset("core50", tmp_path, size=350)
    write_core50(tmp_path, objects=(1,), frames=(0,), size=24, tree="core50_350x350")
    assert read_all(open_dataset("core50", tmp_path))[0][0].color.shape == (16, 16, 3)
    assert read_all(open_dataset("core50", tmp_path, size=350))[0][0].color.shape == (24, 24, 3)


def test_core50_bad_files_are_counted_and_the_rest_read(tmp_path, caplog):
    tree = write_core50(tmp_path, sessions=(1,), objects=(1, 2), frames=(0, 1, 2))
    folder = os.path.join(tree, "s1", "o1")
    corrupt(os.path.join(folder, "C_01_01_001.png"))
    write_png(os.path.join(folder, "C_1_1_5.png"), np.zeros((8, 8, 3), np.uint8))       # misnamed
    write_png(os.path.join(folder, "C_02_01_007.png"), np.zeros((8, 8, 3), np.uint8))   # wrong session
    open(os.path.join(folder, "notes.txt"), "w").close()
    os.makedirs(os.path.join(tree, "s1", "o99"))
    os.makedirs(os.path.join(tree, "extra"))
    source = open_dataset("core50", tmp_path)
    with caplog.at_level(logging.WARNING):
        items = read_all(source)
    assert len(items) == 5
    assert source.skipped == {"unreadable colour image": 1, "misnamed file": 2,
                              "file name does not match its folder": 1, "misnamed object folder": 1,
                              "misnamed session folder": 1}
    assert "C_01_01_001.png" in caplog.text
    summary = source.summary()
    assert summary.startswith("1 frame skipped: 1 unreadable colour image (first: ")
    assert "5 files or folders ignored" in summary


def test_core50_real_sample(core50_sample):
    source = open_dataset("core50", core50_sample)
    items = read_all(source)
    assert len(items) == 90 and source.skipped == {}
    assert len({f.video_id for f, _ in items}) == 90
    categories = {c for _, t in items for c in t.instance_category.values()}
    assert categories == set(range(10))
    by_video = {f.video_id: (f, t) for f, t in items}
    # checked by hand against the file names: s1/o12/C_01_12_007.png, s7/o1/C_07_01_007.png, s9/o50/C_09_50_012.png
    for video, index, category, name, file in [("s1/o12", 7, 2, "scissors", "s1/o12/C_01_12_007.png"),
                                               ("s7/o1", 7, 0, "plug_adapter", "s7/o1/C_07_01_007.png"),
                                               ("s9/o50", 12, 9, "remote_control", "s9/o50/C_09_50_012.png")]:
        frame, truth = by_video[video]
        assert frame.index == index and source.category_names[category] == name
        obj = int(video.split("/o")[1])
        assert truth.instance_category == {obj: category} and (truth.instance_mask == obj).all()
        bgr = cv2.imread(os.path.join(core50_sample, "core50_128x128", file))
        assert frame.color.shape == (128, 128, 3)
        assert np.array_equal(frame.color, bgr[..., ::-1])
    assert [f.video_id for f, _ in items[:3]] == ["s1/o3", "s1/o12", "s1/o16"]
    assert_timestamps_increase(items)


# ------------------------------------------------------------------ RGB-D Object

def test_rgbd_object_fixture_masks_depth_and_intrinsics(tmp_path):
    write_rgbd_object(tmp_path, videos=(1, 2), frames=(1, 2, 3), crop=(30, 40))
    source = open_dataset("rgbd-object", tmp_path)
    assert source.category_names == ["apple", "food_bag"]
    assert source.one_object_per_video and source.has_depth and source.n_frames == 18
    items = read_all(source)
    assert len(items) == 18 and source.skipped == {}
    videos = list(dict.fromkeys(f.video_id for f, _ in items))
    assert videos == ["apple/apple_1/1", "apple/apple_1/2", "apple/apple_2/1", "apple/apple_2/2",
                      "food_bag/food_bag_1/1", "food_bag/food_bag_1/2"]
    for frame, truth in items:
        instance = {"apple_1": 1, "apple_2": 2, "food_bag_1": 3}[frame.video_id.split("/")[1]]
        category = 1 if frame.video_id.startswith("food_bag") else 0
        assert truth.instance_category == {instance: category}
        inside = box_mask((30, 40), object_box(0, frame.index))
        assert np.array_equal(truth.instance_mask > 0, inside)
        assert (truth.instance_mask[inside] == instance).all()
        assert (frame.color[inside] == object_color(1)).all()
        assert frame.depth_mm.dtype == np.uint16
        assert (frame.depth_mm[inside] == object_depth_mm(1)).all()
        assert (frame.depth_mm[~inside] == BACKGROUND_MM).all()
        x0, y0 = rgbd_loc(int(frame.video_id[-1]), frame.index)
        k = frame.intrinsics
        assert (k.fx, k.fy, k.cx, k.cy, k.width, k.height) == (570.3, 570.3, 320 - x0, 240 - y0, 40, 30)
    assert [f.index for f, _ in items[:3]] == [1, 2, 3]
    assert items[1][0].timestamp_ns - items[0][0].timestamp_ns == round(1e9 / 30)
    assert_timestamps_increase(items)


def test_rgbd_object_release_folder_stride_and_max_frames(tmp_path):
    write_rgbd_object(tmp_path / "rgbd-dataset", instances={"bowl": (1,)}, videos=(1,), frames=(1, 2, 3, 4, 5))
    strided = open_dataset("rgbd-object", tmp_path, stride=2)
    items = read_all(strided)
    assert [f.index for f, _ in items] == [1, 3, 5] and strided.n_frames == 3
    # a stride keeps the real spacing of the frames it drops
    assert items[1][0].timestamp_ns - items[0][0].timestamp_ns == round(2e9 / 30)
    capped = open_dataset("rgbd-object", tmp_path, max_frames=2)
    assert [f.index for f, _ in read_all(capped)] == [1, 2] and capped.n_frames == 2


def test_rgbd_object_bad_input_is_counted_and_the_rest_read(tmp_path):
    write_rgbd_object(tmp_path, videos=(1,), frames=(1, 2, 3))
    apple2 = tmp_path / "apple" / "apple_2"
    for p in apple2.glob("*_depthcrop.png"):       # an instance without depth crops
        p.unlink()
    apple1 = tmp_path / "apple" / "apple_1"
    write_png(str(apple1 / "apple_1_1_2_maskcrop.png"), np.zeros((12, 12), np.uint8))   # wrong size
    corrupt(apple1 / "apple_1_1_3_crop.png")
    (tmp_path / "food_bag" / "food_bag_1" / "food_bag_1_1_1_loc.txt").unlink()
    (tmp_path / "food_bag" / "food_bag_1" / "food_bag_1_1_2_maskcrop.png").unlink()
    write_png(str(apple1 / "apple_1_1_x_crop.png"), np.zeros((4, 4, 3), np.uint8))      # misnamed
    (tmp_path / "bowl").mkdir()                                                         # empty category
    source = open_dataset("rgbd-object", tmp_path)
    assert source.category_names == ["apple", "food_bag"]
    assert source.skipped == {"empty category folder": 1}      # found when opening, before any pass
    items = read_all(source)
    assert [(f.video_id, f.index) for f, _ in items] == [("apple/apple_1/1", 1), ("apple/apple_2/1", 1),
                                                         ("apple/apple_2/1", 2), ("apple/apple_2/1", 3),
                                                         ("food_bag/food_bag_1/1", 1),
                                                         ("food_bag/food_bag_1/1", 3)]
    assert all(f.depth_mm is None for f, _ in items if "apple_2" in f.video_id)
    assert all(t.instance_mask.any() for _, t in items)
    assert items[4][0].intrinsics is None and items[5][0].intrinsics is not None
    assert source.skipped == {"empty category folder": 1, "misnamed file": 1, "mask size mismatch": 1,
                              "unreadable colour image": 1, "missing mask crop": 1,
                              "missing depth image (frame read without depth)": 3,
                              "missing _loc.txt (frame read without intrinsics)": 1}
    summary = source.summary()
    assert "3 frames skipped" in summary and "4 parts dropped from frames read: 3 missing depth" in summary
    # a second pass counts afresh
    read_all(source)
    assert source.skipped["missing depth image (frame read without depth)"] == 3


# ------------------------------------------------------------------ YCB-Video

@pytest.mark.parametrize("factor_depth, classes_file", [(10000.0, os.path.join("image_sets", "classes.txt")),
                                                        (1000.0, "classes.txt")])
def test_ycb_video_labels_depth_scale_and_intrinsics(tmp_path, factor_depth, classes_file):
    write_ycb_video(tmp_path, frames=(1, 2, 3), factor_depth=factor_depth, classes_file=classes_file)
    source = open_dataset("ycb-video", tmp_path)
    assert source.category_names == YCB_CLASSES and not source.one_object_per_video and source.has_depth
    items = read_all(source)
    assert len(items) == 6 and source.skipped == {}        # -box.txt files belong to the layout
    assert [(f.video_id, f.index) for f, _ in items[:4]] == [("0000", 1), ("0000", 2), ("0000", 3), ("0001", 1)]
    for frame, truth in items:
        classes = (1, 19, 20) if frame.video_id == "0000" else (2, 21)
        assert truth.instance_category == {c: c - 1 for c in classes}
        for slot, c in enumerate(classes):
            inside = box_mask((40, 64), object_box(slot, frame.index))
            assert (truth.instance_mask[inside] == c).all()
            assert (frame.color[inside] == object_color(c)).all()
            assert (frame.depth_mm[inside] == object_depth_mm(c)).all()     # mm whatever factor_depth
        assert (frame.depth_mm[truth.instance_mask == 0] == BACKGROUND_MM).all()
        k = frame.intrinsics
        assert (k.fx, k.fy, k.cx, k.cy, k.width, k.height) == (YCB_K[0, 0], YCB_K[1, 1], YCB_K[0, 2],
                                                               YCB_K[1, 2], 64, 40)
    assert_timestamps_increase(items)


def test_ycb_video_merge_clamps(tmp_path):
    write_ycb_video(tmp_path, videos={"0007": (19, 20, 21)}, frames=(1,))
    merged = open_dataset("ycb-video", tmp_path, merge_clamps=True)
    assert len(merged.category_names) == 20
    assert merged.category_names[18] == "051_large_clamp+052_extra_large_clamp"
    assert merged.category_names[19] == "061_foam_brick"
    (_, truth), = read_all(merged)
    assert truth.instance_category == {19: 18, 20: 18, 21: 19}
    (_, plain), = read_all(open_dataset("ycb-video", tmp_path))
    assert plain.instance_category == {19: 18, 20: 19, 21: 20}


def test_ycb_video_bad_input_is_counted_and_the_rest_read(tmp_path):
    write_ycb_video(tmp_path, videos={"0000": (1, 2)}, frames=(1, 2, 3, 4))
    data = tmp_path / "data" / "0000"
    write_png(str(data / "000001-label.png"), np.zeros((10, 10), np.uint8))        # wrong size
    (data / "000002-meta.mat").unlink()
    corrupt(data / "000003-depth.png")
    (data / "readme.md").write_text("x")
    source = open_dataset("ycb-video", tmp_path)
    items = read_all(source)
    assert [f.index for f, _ in items] == [2, 3, 4]
    by_index = {f.index: f for f, _ in items}
    assert by_index[2].depth_mm is None and by_index[2].intrinsics is None
    assert by_index[3].depth_mm is None and by_index[3].intrinsics is not None
    assert by_index[4].depth_mm is not None
    assert source.skipped == {"misnamed file": 1, "mask size mismatch": 1,
                              "missing -meta.mat (frame read without depth and intrinsics)": 1,
                              "unreadable depth image (frame read without depth)": 1}


def test_ycb_video_needs_data_and_classes(tmp_path):
    with pytest.raises(DatasetError, match="data/"):
        open_dataset("ycb-video", tmp_path)
    write_ycb_video(tmp_path, frames=(1,))
    os.remove(tmp_path / "image_sets" / "classes.txt")
    with pytest.raises(DatasetError, match="classes.txt"):
        open_dataset("ycb-video", tmp_path)


# ------------------------------------------------------------------ folder

def test_folder_labels_by_instance(tmp_path):
    write_folder(tmp_path, labels={"1": "cup", "2": "bowl", "3": "cup"}, by="instances")
    source = open_dataset("folder", tmp_path)
    assert source.category_names == ["bowl", "cup"] and not source.one_object_per_video and source.has_depth
    items = read_all(source)
    assert len(items) == 6 and source.skipped == {}
    assert [(f.video_id, f.index) for f, _ in items[:3]] == [("desk", 0), ("desk", 10), ("desk", 20)]
    for frame, truth in items:
        instances = (2, 3) if frame.video_id == "desk" else (1, 2)
        assert truth.instance_category == {i: {1: 1, 2: 0, 3: 1}[i] for i in instances}
        for slot, i in enumerate(instances):
            inside = box_mask((32, 48), object_box(slot, frame.index))
            assert (truth.instance_mask[inside] == i).all() and (frame.depth_mm[inside] == object_depth_mm(i)).all()
            assert (frame.color[inside] == object_color(i)).all()
        assert frame.intrinsics is None
    # 30 fps and frame numbers 0, 10, 20: a third of a second apart
    assert items[1][0].timestamp_ns - items[0][0].timestamp_ns == round(10e9 / 30)
    assert_timestamps_increase(items)


def test_folder_labels_by_video_csv_with_binary_and_without_masks(tmp_path):
    write_folder(tmp_path, videos={"mug_a": (5,), "bowl_b": (7,)}, labels={"mug_a": "mug", "bowl_b": "bowl"},
                 by="videos", fmt="csv", binary_masks=True)
    for p in (tmp_path / "bowl_b").glob("*.mask.png"):
        p.unlink()
    source = open_dataset("folder", tmp_path)
    assert source.one_object_per_video and source.category_names == ["bowl", "mug"]
    items = read_all(source)
    assert source.skipped == {}
    for frame, truth in items:
        if frame.video_id == "bowl_b":      # no mask: the whole frame is the object; bowl_b sorts first -> id 1
            assert truth.instance_category == {1: 0} and (truth.instance_mask == 1).all()
        else:
            inside = box_mask((32, 48), object_box(0, frame.index))
            assert truth.instance_category == {2: 1}
            assert np.array_equal(truth.instance_mask, np.where(inside, 2, 0))


def test_folder_without_labels_jpg_and_unnumbered_names(tmp_path):
    write_folder(tmp_path, videos={"v": (1,)}, labels=None, ext=".jpg", depth=False, masks=False)
    for old, new in [("000000.jpg", "first.jpg"), ("000010.jpg", "second.jpg"), ("000020.jpg", "third.jpg")]:
        os.rename(tmp_path / "v" / old, tmp_path / "v" / new)
    source = open_dataset("folder", tmp_path, fps=10.0)
    assert source.category_names == [] and not source.has_depth
    items = read_all(source)
    assert [f.index for f, _ in items] == [0, 1, 2] and all(t is None for _, t in items)
    assert items[1][0].timestamp_ns - items[0][0].timestamp_ns == 100_000_000
    assert items[0][0].color.shape == (32, 48, 3)


def test_folder_intrinsics_file(tmp_path):
    write_folder(tmp_path, videos={"v": (1,)}, frames=(0,), labels=None)
    k = {"fx": 500.0, "fy": 501.0, "cx": 24.0, "cy": 16.0, "width": 48, "height": 32}
    (tmp_path / "intrinsics.json").write_text(json.dumps(k))
    (frame, _), = read_all(open_dataset("folder", tmp_path))
    assert frame.intrinsics.as_dict() == k


def test_folder_bad_input_is_counted_and_the_rest_read(tmp_path):
    write_folder(tmp_path, videos={"a": (1, 9)}, frames=(0, 1, 2, 3), labels={"1": "cup"}, by="instances")
    write_png(str(tmp_path / "a" / "000001.mask.png"), np.zeros((5, 5), np.uint8))       # wrong size
    corrupt(tmp_path / "a" / "000002.png")
    write_png(str(tmp_path / "a" / "000009.depth.png"), np.zeros((32, 48), np.uint16))   # no colour frame
    (tmp_path / "a" / "thumbs.db").write_text("x")
    (tmp_path / "README.txt").write_text("x")
    (tmp_path / "empty").mkdir()
    source = open_dataset("folder", tmp_path)
    items = read_all(source)
    assert [f.index for f, _ in items] == [0, 3]
    for _, truth in items:                  # instance 9 has no label: background
        assert truth.instance_category == {1: 0} and set(np.unique(truth.instance_mask)) == {0, 1}
    assert source.skipped == {"misnamed file": 2, "video folder without colour frames": 1,
                              "depth or mask without its colour frame": 1, "mask size mismatch": 1,
                              "unreadable colour image": 1, "mask ids without a label (set to background)": 2}


@pytest.mark.parametrize("files, message", [
    ({"labels.json": "{not json"}, "not valid JSON"),
    ({"labels.json": json.dumps({"cats": {}})}, '"videos"'),
    ({"labels.json": json.dumps({"instances": {"x": "cup"}})}, "instance id"),
    ({"labels.csv": "name,label\na,cup\n"}, "header"),
    ({"labels.csv": "video,category\na,cup\na,bowl\n"}, "labelled twice"),
    ({"labels.csv": "video,category\n", "labels.json": "{}"}, "both"),
    ({"intrinsics.json": json.dumps({"fx": 1})}, "fx, fy"),
])
def test_folder_malformed_index_files_raise_dataset_error(tmp_path, files, message):
    write_folder(tmp_path, videos={"a": (1,)}, frames=(0,), labels=None)
    for name, text in files.items():
        (tmp_path / name).write_text(text)
    with pytest.raises(DatasetError, match=message):
        open_dataset("folder", tmp_path)


# ------------------------------------------------------------------ open_dataset

@pytest.mark.parametrize("kind", ["core50", "rgbd-object", "ycb-video", "folder"])
def test_missing_or_empty_roots_raise_dataset_error(tmp_path, kind):
    with pytest.raises(DatasetError, match="does not exist"):
        open_dataset(kind, tmp_path / "nowhere")
    with pytest.raises(DatasetError):
        open_dataset(kind, tmp_path)
    (tmp_path / "stuff").mkdir()
    (tmp_path / "stuff" / "x.txt").write_text("x")
    with pytest.raises(DatasetError):
        open_dataset(kind, tmp_path)
    assert issubclass(DatasetError, ValueError)


def test_open_dataset_rejects_bad_arguments(tmp_path):
    write_folder(tmp_path, videos={"a": (1,)}, frames=(0,), labels=None)
    with pytest.raises(DatasetError, match="unknown data set kind"):
        open_dataset("kitti", tmp_path)
    with pytest.raises(DatasetError, match="unknown option"):
        open_dataset("folder", tmp_path, merge_clamps=True)
    with pytest.raises(DatasetError, match="stride"):
        open_dataset("folder", tmp_path, stride=0)
    with pytest.raises(DatasetError, match="max_frames"):
        open_dataset("folder", tmp_path, max_frames=0)
    with pytest.raises(DatasetError, match="fps"):
        open_dataset("folder", tmp_path, fps="fast")
    with pytest.raises(DatasetError, match="size"):
        open_dataset("core50", tmp_path, size=64)


def test_passes_are_independent_and_lazy(tmp_path):
    write_core50(tmp_path, sessions=(1,), objects=(1, 2), frames=(0, 1))
    tree = tmp_path / "core50_128x128"
    source = open_dataset("core50", tmp_path)
    first = source.iter_frames()
    frame, _ = next(first)
    assert frame.video_id == "s1/o1"
    # the second video is listed only when the pass reaches it
    shutil.rmtree(tree / "s1" / "o2")
    assert len(list(first)) == 1
    assert source.skipped == {"video folder without colour frames": 1}
    assert len(read_all(source)) == 2 and source.skipped == {}
