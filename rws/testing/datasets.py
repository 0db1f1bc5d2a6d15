"""Writers of small data sets in the published layouts, with real PNG files, for tests.

Every writer draws the same kind of scene (:func:`draw_scene`): a grey
background 1 m away and each object an upright box of its own colour, nearer
to the camera, where :func:`object_box` says. Tests use that to check that
masks land on the object's pixels and that depth comes back in millimetres;
other tests can run the pipeline (``rws eval``) on the written folders.
"""
from __future__ import annotations

import json
import os

import cv2
import numpy as np
import scipy.io

YCB_CLASSES = ["002_master_chef_can", "003_cracker_box", "004_sugar_box", "005_tomato_soup_can",
               "006_mustard_bottle", "007_tuna_fish_can", "008_pudding_box", "009_gelatin_box",
               "010_potted_meat_can", "011_banana", "019_pitcher_base", "021_bleach_cleanser", "024_bowl",
               "025_mug", "035_power_drill", "036_wood_block", "037_scissors", "040_large_marker",
               "051_large_clamp", "052_extra_large_clamp", "061_foam_brick"]
YCB_K = np.array([[1066.778, 0.0, 312.9869], [0.0, 1067.487, 241.3109], [0.0, 0.0, 1.0]])
BACKGROUND_MM = 1000


def object_color(instance: int) -> tuple[int, int, int]:
    """RGB colour of object ``instance``: distinct per id, R != B so a channel swap shows."""
    return (40 + (37 * instance) % 200, 40 + (91 * instance) % 200, 10 + (53 * instance) % 30)


def object_depth_mm(instance: int) -> int:
    """Distance of object ``instance`` from the camera, nearer than the background."""
    return 600 + 10 * instance


def object_box(slot: int, frame: int) -> tuple[int, int, int, int]:
    """(x0, y0, x1, y1) of the slot-th object of a scene in its frame-th frame: a 10x8 box drifting right."""
    x0, y0 = 2 + 14 * slot + frame % 3, 4 + 2 * (slot % 2)
    return x0, y0, x0 + 10, y0 + 8


def draw_scene(shape: tuple[int, int], instances: tuple[int, ...], frame: int
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(RGB uint8, depth uint16 mm, instance mask uint16) of a (H, W) scene holding ``instances``."""
    h, w = shape
    rgb = np.empty((h, w, 3), np.uint8)
    rgb[:] = np.linspace(90, 150, w, dtype=np.uint8)[None, :, None]
    depth = np.full((h, w), BACKGROUND_MM, np.uint16)
    mask = np.zeros((h, w), np.uint16)
    for slot, instance in enumerate(instances):
        x0, y0, x1, y1 = object_box(slot, frame)
        rgb[y0:y1, x0:x1] = object_color(instance)
        depth[y0:y1, x0:x1] = object_depth_mm(instance)
        mask[y0:y1, x0:x1] = instance
    return rgb, depth, mask


def write_png(path: str, image: np.ndarray) -> None:
    """Write ``image`` (RGB for 3 channels, else as is) as a PNG, creating folders."""
    os.makedirs(os.path.dirname(path), exist_ok=True)
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    ok, data = cv2.imencode(".png", image)
    assert ok, path
    data.tofile(path)


def write_core50(root: str, sessions=(1, 2), objects=(1, 6, 11), frames=(0, 1, 2), size: int = 32,
                 tree: str = "core50_128x128", depth_units: np.dtype | None = None) -> str:
    """CORe50 tree ``root``/``tree``/s<s>/o<o>/C_<ss>_<oo>_<fff>.png; returns the tree's path.

    Each crop shows object o filling it in :func:`object_color`; with
    ``depth_units`` (np.uint8 or np.uint16) a D_ file holding ``o`` per pixel
    lies beside each colour frame.
    """
    base = os.path.join(root, tree)
    for s in sessions:
        for o in objects:
            for f in frames:
                folder = os.path.join(base, f"s{s}", f"o{o}")
                write_png(os.path.join(folder, f"C_{s:02d}_{o:02d}_{f:03d}.png"),
                          np.full((size, size, 3), object_color(o), np.uint8))
                if depth_units is not None:
                    write_png(os.path.join(folder, f"D_{s:02d}_{o:02d}_{f:03d}.png"),
                              np.full((size, size), o, depth_units))
    return base


def rgbd_loc(video: int, frame: int) -> tuple[int, int]:
    """The crop top-left written to ``_loc.txt`` for a video and frame."""
    return 100 + 10 * video, 200 + frame


def write_rgbd_object(root: str, instances: dict[str, tuple[int, ...]] | None = None, videos=(1, 2),
                      frames=(1, 2, 3), crop: tuple[int, int] = (30, 40), depth: bool = True) -> str:
    """RGB-D Object tree ``root``/<category>/<category>_<n>/<category>_<n>_<video>_<frame>_*; returns root.

    ``instances`` maps category -> instance numbers (default apple 1, 2 and
    food_bag 1, an underscore name). Each crop of (H, W) ``crop`` shows the
    object in slot 0 of :func:`draw_scene` with id 1, the mask 255 there.
    """
    instances = instances if instances is not None else {"apple": (1, 2), "food_bag": (1,)}
    for category, numbers in instances.items():
        for n in numbers:
            folder = os.path.join(root, category, f"{category}_{n}")
            os.makedirs(folder, exist_ok=True)
            for v in videos:
                for f in frames:
                    stem = os.path.join(folder, f"{category}_{n}_{v}_{f}_")
                    rgb, depth_mm, mask = draw_scene(crop, (1,), f)
                    write_png(stem + "crop.png", rgb)
                    write_png(stem + "maskcrop.png", (mask > 0).astype(np.uint8) * 255)
                    if depth:
                        write_png(stem + "depthcrop.png", depth_mm)
                    with open(stem + "loc.txt", "w") as fh:
                        fh.write("%d,%d\n" % rgbd_loc(v, f))
    return root


def write_ycb_video(root: str, videos: dict[str, tuple[int, ...]] | None = None, frames=(1, 2, 3),
                    shape: tuple[int, int] = (40, 64), factor_depth: float = 10000.0,
                    classes_file: str = os.path.join("image_sets", "classes.txt")) -> str:
    """YCB-Video tree ``root``/data/<video>/<frame:06d>-{color,depth,label}.png, -meta.mat, -box.txt; returns root.

    ``videos`` maps video -> class ids in the scene (default "0000": 1, 19, 20
    and "0001": 2, 21); the i-th class of a scene lies in slot i of
    :func:`draw_scene`, the label holds its class id there, the depth png holds mm * factor_depth / 1000.
    """
    videos = videos if videos is not None else {"0000": (1, 19, 20), "0001": (2, 21)}
    os.makedirs(os.path.dirname(os.path.join(root, classes_file)), exist_ok=True)
    with open(os.path.join(root, classes_file), "w") as fh:
        fh.write("\n".join(YCB_CLASSES) + "\n")
    for video, classes in videos.items():
        folder = os.path.join(root, "data", video)
        for f in frames:
            stem = os.path.join(folder, f"{f:06d}-")
            rgb, depth_mm, label = draw_scene(shape, classes, f)
            write_png(stem + "color.png", rgb)
            write_png(stem + "depth.png", np.rint(depth_mm * factor_depth / 1000.0).astype(np.uint16))
            write_png(stem + "label.png", label.astype(np.uint8))
            scipy.io.savemat(stem + "meta.mat", {"cls_indexes": np.array(classes, float).reshape(-1, 1),
                                                 "intrinsic_matrix": YCB_K,
                                                 "factor_depth": np.array([[factor_depth]])})
            with open(stem + "box.txt", "w") as fh:
                fh.writelines(f"{YCB_CLASSES[c - 1]} 0 0 1 1\n" for c in classes)
    return root


def write_folder(root: str, videos: dict[str, tuple[int, ...]] | None = None, frames=(0, 10, 20),
                 labels: dict[str, str] | None = None, by: str = "instances", fmt: str = "json",
                 masks: bool = True, binary_masks: bool = False, depth: bool = True, ext: str = ".png",
                 shape: tuple[int, int] = (32, 48)) -> str:
    """Folder layout ``root``/<video>/<frame:06d><ext> (+ .depth.png, .mask.png, labels file); returns root.

    ``videos`` maps video -> instance ids drawn in it (default "kitchen": 1, 2
    and "desk": 2, 3). ``labels`` (key -> category) is written as
    labels.json ({by: labels}) or labels.csv (header "<video|instance>,category")
    per ``fmt``; None writes no labels. ``binary_masks`` writes 0/255 masks.
    """
    videos = videos if videos is not None else {"kitchen": (1, 2), "desk": (2, 3)}
    for video, instances in videos.items():
        folder = os.path.join(root, video)
        for f in frames:
            rgb, depth_mm, mask = draw_scene(shape, instances, f)
            stem = os.path.join(folder, f"{f:06d}")
            os.makedirs(folder, exist_ok=True)
            ok, data = cv2.imencode(ext, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
            assert ok
            data.tofile(stem + ext)
            if depth:
                write_png(stem + ".depth.png", depth_mm)
            if masks:
                write_png(stem + ".mask.png", (mask > 0).astype(np.uint8) * 255 if binary_masks
                          else mask.astype(np.uint8))
    if labels is not None:
        if fmt == "json":
            with open(os.path.join(root, "labels.json"), "w") as fh:
                json.dump({by: labels}, fh)
        else:
            with open(os.path.join(root, "labels.csv"), "w") as fh:
                fh.write(f"{by[:-1]},category\n" + "".join(f"{k},{v}\n" for k, v in labels.items()))
    return root


# ------------------------------------------------------------------ from rendered recordings
# The writers above draw flat boxes, enough to check reading; these write a
# `rws synth` recording (rendered RGB-D with a table, shading and sensor noise)
# into a published layout, so that automatic segmentation has real scenes to work on.

def _videos(recording: str):
    """(frames, truths) of each video of ``recording``, one video at a time."""
    from common.recording import iter_recording
    video, frames, truths = None, [], []
    for frame, truth in iter_recording(recording):
        if frame.video_id != video and frames:
            yield frames, truths
            frames, truths = [], []
        video = frame.video_id
        frames.append(frame)
        truths.append(truth)
    if frames:
        yield frames, truths


def crop_window(mask: np.ndarray, margin: float = 0.25) -> tuple[int, int, int, int]:
    """(x0, y0, x1, y1): the mask's bounding box grown by ``margin`` of its size on each side, inside the image."""
    h, w = mask.shape
    ys, xs = np.nonzero(mask)
    if not len(xs):
        return 0, 0, w, h
    grow_x, grow_y = int(margin * (xs.max() - xs.min() + 1)), int(margin * (ys.max() - ys.min() + 1))
    return (max(int(xs.min()) - grow_x, 0), max(int(ys.min()) - grow_y, 0),
            min(int(xs.max()) + 1 + grow_x, w), min(int(ys.max()) + 1 + grow_y, h))


def ping_pong(n_source: int, n_out: int) -> list[int]:
    """Frame order 0, 1, .., n-1, n-2, .., 1, 0, 1, ... of length ``n_out`` (a turntable seen again)."""
    cycle = list(range(n_source)) + list(range(n_source - 2, 0, -1))
    return [cycle[i % len(cycle)] for i in range(n_out)]


def recording_to_rgbd_object(recording: str, root: str, margin: float = 0.25,
                             frames_per_video: int | None = None) -> int:
    """A one-object-per-video recording (turntable preset) as an RGB-D Object tree; returns frames written.

    Each frame becomes a crop around the object, its box grown by ``margin`` (_crop, _depthcrop,
    _maskcrop, _loc.txt with the crop's corner); instances are numbered within
    their category in order of appearance, videos within their instance. With
    ``frames_per_video`` a video's frames are played forth and back to that length.
    The reader assumes the Kinect's 640x480 camera, so render the recording at 640x480.
    """
    from common.recording import read_info
    names = read_info(recording).category_names
    numbers: dict[int, dict[int, int]] = {}   # category -> recording instance id -> number in the category
    videos_seen: dict[int, int] = {}
    written = 0
    for frames, truths in _videos(recording):
        (instance, category), = truths[0].instance_category.items()
        n = numbers.setdefault(category, {}).setdefault(instance, len(numbers[category]) + 1)
        videos_seen[instance] = v = videos_seen.get(instance, 0) + 1
        name = names[category]
        folder = os.path.join(root, name, f"{name}_{n}")
        os.makedirs(folder, exist_ok=True)
        order = ping_pong(len(frames), frames_per_video) if frames_per_video else range(len(frames))
        for out_index, i in enumerate(order, start=1):
            x0, y0, x1, y1 = crop_window(truths[i].instance_mask == instance, margin)
            stem = os.path.join(folder, f"{name}_{n}_{v}_{out_index}_")
            write_png(stem + "crop.png", frames[i].color[y0:y1, x0:x1])
            write_png(stem + "depthcrop.png", frames[i].depth_mm[y0:y1, x0:x1])
            write_png(stem + "maskcrop.png", (truths[i].instance_mask[y0:y1, x0:x1] == instance).astype(np.uint8) * 255)
            with open(stem + "loc.txt", "w") as fh:
                fh.write(f"{x0},{y0}\n")
            written += 1
    return written


def recording_to_ycb_video(recording: str, root: str, factor_depth: float = 10000.0) -> int:
    """A recording as a YCB-Video tree, one class per rendered instance ("<category>_<id>"); returns frames."""
    from common.recording import read_info
    names = read_info(recording).category_names
    classes: dict[int, str] = {}
    written = 0
    for v, (frames, truths) in enumerate(_videos(recording)):
        folder = os.path.join(root, "data", f"{v:04d}")
        for frame, truth in zip(frames, truths):
            for instance, category in truth.instance_category.items():
                classes.setdefault(instance, f"{names[category]}_{instance}")
            stem = os.path.join(folder, f"{frame.index + 1:06d}-")
            write_png(stem + "color.png", frame.color)
            write_png(stem + "depth.png", np.rint(frame.depth_mm * (factor_depth / 1000.0)).astype(np.uint16))
            write_png(stem + "label.png", truth.instance_mask.astype(np.uint8))
            k = frame.intrinsics
            present = sorted(set(np.unique(truth.instance_mask)) - {0})
            scipy.io.savemat(stem + "meta.mat", {
                "cls_indexes": np.array(present, float).reshape(-1, 1),
                "intrinsic_matrix": np.array([[k.fx, 0, k.cx], [0, k.fy, k.cy], [0, 0, 1]]),
                "factor_depth": np.array([[factor_depth]])})
            written += 1
    # class id = line number: instance ids of the recording are 1..n
    with open(os.path.join(root, "classes.txt"), "w") as fh:
        fh.write("\n".join(classes.get(i, f"unused_{i}") for i in range(1, max(classes) + 1)) + "\n")
    return written


def recording_to_folder(recording: str, root: str) -> int:
    """A recording in our folder layout: colour, .depth.png, .mask.png, labels.json by instance, intrinsics.json."""
    from common.recording import read_info
    names = read_info(recording).category_names
    labels: dict[str, str] = {}
    written = 0
    for frames, truths in _videos(recording):
        for frame, truth in zip(frames, truths):
            stem = os.path.join(root, frame.video_id, f"{frame.index:06d}")
            write_png(stem + ".png", frame.color)
            write_png(stem + ".depth.png", frame.depth_mm)
            write_png(stem + ".mask.png", truth.instance_mask.astype(np.uint16))
            labels.update({str(i): names[c] for i, c in truth.instance_category.items()})
            written += 1
    k = frames[0].intrinsics
    with open(os.path.join(root, "intrinsics.json"), "w") as fh:
        json.dump(k.as_dict(), fh)
    with open(os.path.join(root, "labels.json"), "w") as fh:
        json.dump({"instances": labels}, fh)
    return written
