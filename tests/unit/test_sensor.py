"""Tests of the realistic sensor models (services.recorder.sensor) and of the --sensor choice of rws synth.

Each noise component is checked on a hand-made View against a value computed by hand from its formula.
"""
import dataclasses
import hashlib

import numpy as np
import pytest

from services.recorder.render import Lighting, Material, Surface, View, corner_normals, render_view
from services.recorder.sensor import (MATTE, SENSOR_MODELS, SHINY, axial_sigma_m, depth_step_m, quantise_depth,
                                      sense_color_realistic, sense_depth_realistic, video_misalignment)
from services.recorder.synth import camera_intrinsics, iter_frames, preset_config

KINECT = SENSOR_MODELS["kinect"]
# Only the component under test: no lateral noise, speckle holes, edge effects, misalignment.
QUIET = dataclasses.replace(KINECT, lateral_px=0.0, lateral_angle_px=0.0, speckle_fraction=0.0, edge_missing=0.0,
                            edge_flying=0.0, misalign_px=0.0)


def flat_view(depth=1.0, albedo=0.5, shape=(100, 100), cos=1.0):
    h, w = shape
    z = np.full(shape, depth, np.float32) if np.isscalar(depth) else depth.astype(np.float32)
    return View(np.full((h, w, 3), 0.5, np.float32), z, np.zeros(shape, np.uint16), np.full(shape, cos, np.float32),
                np.zeros(shape, bool), np.full((h, w, 3), albedo, np.float32))


def digest(config):
    h = hashlib.sha256()
    for frame, truth in iter_frames(config):
        for a in (frame.color, frame.depth_mm, truth.instance_mask):
            h.update(a.tobytes())
    return h.hexdigest()


# ---------------------------------------------------------------- the ideal sensor is today's renderer

# (turntable, tabletop) digests of the configs below, rendered by the code before the sensor models existed
# (the parent of ee64e8d). The renderer's floating point depends on the library versions, so each pair is
# from one environment: the first from the one the sensor models were written in, the second with open3d
# 0.20.0, opencv-python-headless 5.1.0.95 and numpy 2.4.6 (where the first pair no longer reproduces).
ORIGINAL_RENDERINGS = {
    ("4eed371fe9f6393cd8dfb37ca908f83ec76b05e8ae306e5c971d758ec1680d17",
     "a698814e802ee81781515e633ffdc5e854a40ef7d51c6d67c0166d2aec9260fa"),
    ("1fc770706e9d25d7d83eada0add46bdc0621bc4d0ece36b655740bcfa98ddc05",
     "0f48f7c1ecb7bc10813279995e40c91a0794ea790a51e019ff26b865d4929919"),
}


def test_ideal_sensor_gives_the_original_rendering_bit_for_bit():
    small = dict(width=160, height=120, frames_per_video=2, sensor="ideal", seed=5)
    turntable = preset_config("turntable", n_categories=2, instances_per_category=2, videos_per_instance=1, **small)
    tabletop = preset_config("tabletop", n_categories=3, instances_per_category=2, n_scenes=1, **small)
    assert (digest(turntable), digest(tabletop)) in ORIGINAL_RENDERINGS


def test_the_realistic_sensor_is_the_default_and_seeded():
    assert preset_config("turntable").sensor == preset_config("tabletop").sensor == "kinect"
    with pytest.raises(ValueError):
        preset_config("turntable", sensor="sonar")
    small = dict(n_categories=2, instances_per_category=1, videos_per_instance=1, frames_per_video=2, width=160,
                 height=120)
    for sensor in ("kinect", "realsense"):
        a, b = digest(preset_config("turntable", 3, sensor=sensor, **small)), digest(
            preset_config("turntable", 3, sensor=sensor, **small))
        assert a == b != digest(preset_config("turntable", 4, sensor=sensor, **small))
    assert digest(preset_config("turntable", 3, **small)) != digest(preset_config("turntable", 3, sensor="ideal",
                                                                                   **small))


def test_sensor_flag_reaches_rws_synth_and_the_recorder():
    from rws.cli import build_parser
    from services.recorder.service import build_parser as recorder_parser
    assert build_parser().parse_args(["synth", "--out", "x.mcap"]).sensor == "kinect"
    assert build_parser().parse_args(["synth", "--out", "x.mcap", "--sensor", "ideal"]).sensor == "ideal"
    assert recorder_parser().parse_args(["--synth", "tabletop", "--sensor", "realsense"]).sensor == "realsense"


# ---------------------------------------------------------------- depth

def test_quantisation_step_grows_with_depth_squared():
    step_1m = 1.0 / 8 / (580.0 * 0.075)                     # z^2 * (1/8 px) / (f b) at z = 1 m: 2.87 mm
    assert depth_step_m(KINECT, 1.0) == pytest.approx(step_1m)
    assert depth_step_m(KINECT, 2.0) == pytest.approx(4 * step_1m)
    for z in (1.0, 2.0):
        levels = np.unique(quantise_depth(KINECT, np.linspace(z - 0.02, z + 0.02, 20001)))
        assert np.median(np.diff(levels)) == pytest.approx(depth_step_m(KINECT, z), rel=0.02)
    # The sensor's output takes only those levels (noise off).
    ramp = np.linspace(0.9, 1.1, 100, dtype=np.float32)[None].repeat(4, 0)
    mm = sense_depth_realistic(flat_view(ramp, shape=(4, 100)),
                               dataclasses.replace(QUIET, axial_a_m=0.0, axial_b_m=0.0, axial_angle_m=0.0),
                               np.random.default_rng(0), focal_px=580.0)
    expected = np.rint(1000 * quantise_depth(KINECT, np.linspace(0.9, 1.1, 100))).astype(np.uint16)
    assert np.array_equal(mm[0], expected)


def test_axial_noise_matches_nguyen_at_1m():
    assert axial_sigma_m(KINECT, 1.0) == pytest.approx(0.0012 + 0.0019 * 0.6 ** 2)     # 1.88 mm
    mm = sense_depth_realistic(flat_view(shape=(200, 200)), QUIET, np.random.default_rng(1), focal_px=290.0)
    readings = mm[mm > 0].astype(float)
    # Gaussian noise plus quantisation noise (step^2 / 12).
    expected = np.hypot(1000 * axial_sigma_m(KINECT, 1.0), 1000 * depth_step_m(KINECT, 1.0) / np.sqrt(12))
    assert readings.std() == pytest.approx(expected, rel=0.15)
    assert abs(readings.mean() - 1000.0) < 0.5
    realsense = SENSOR_MODELS["realsense"]
    assert axial_sigma_m(realsense, 2.0) == pytest.approx(4 * 0.08 / (447.0 * 0.05))       # z^2 subpixel / (f b)


def test_dark_surfaces_drop_out_at_the_modelled_rate():
    n = 100 * 100
    p = KINECT.dark_dropout * (1 - 0.03 / KINECT.dark_albedo)       # albedo 0.03 at 1 m: 0.45
    mm = sense_depth_realistic(flat_view(albedo=0.03), QUIET, np.random.default_rng(2), focal_px=290.0)
    assert np.mean(mm == 0) == pytest.approx(p, abs=4 * np.sqrt(p * (1 - p) / n))
    bright = sense_depth_realistic(flat_view(albedo=0.5), QUIET, np.random.default_rng(2), focal_px=290.0)
    assert np.all(bright > 0)


def test_shiny_highlights_drop_out_and_matte_ones_do_not():
    view = flat_view()
    finish = np.full(view.depth.shape, SHINY, np.uint8)
    finish[:, 50:] = MATTE
    mm = sense_depth_realistic(view, QUIET, np.random.default_rng(3), focal_px=290.0, finish=finish)
    p = KINECT.specular_dropout
    assert np.mean(mm[:, :50] == 0) == pytest.approx(p, abs=4 * np.sqrt(p * (1 - p) / 5000))
    assert np.all(mm[:, 50:] > 0)


def test_grazing_surfaces_give_no_reading():
    mm = sense_depth_realistic(flat_view(cos=np.cos(np.radians(85.0))), QUIET, np.random.default_rng(4), 290.0)
    assert np.all(mm == 0)


def test_depth_edges_lose_readings_or_fly_between_the_surfaces():
    z = np.full((60, 60), 1.0, np.float32)
    z[:, 30:] = 1.5
    flying = dataclasses.replace(QUIET, edge_flying=1.0)
    mm = sense_depth_realistic(flat_view(z, shape=(60, 60)), flying, np.random.default_rng(5), 290.0)
    edge = mm[:, 29:31].astype(float)
    assert np.mean((edge > 1020) & (edge < 1480)) > 0.5         # between the surfaces, beyond the noise
    assert np.all(np.abs(mm[:, :27].astype(float) - 1000) < 15) and np.all(np.abs(mm[:, 33:] - 1500.0) < 30)
    missing = sense_depth_realistic(flat_view(z, shape=(60, 60)), dataclasses.replace(QUIET, edge_missing=1.0),
                                    np.random.default_rng(5), 290.0)
    assert np.all(missing[:, 29:31] == 0) and np.all(missing[:, :28] > 0)


def test_lateral_noise_and_misalignment_shift_pixels():
    ramp = np.tile(np.linspace(0.8, 1.2, 80, dtype=np.float32), (20, 1))
    model = dataclasses.replace(QUIET, axial_a_m=0.0, axial_b_m=0.0, axial_angle_m=0.0, disparity_step_px=1e-4)
    # A registration error of 4 native px is 2 output px at half the native focal length.
    mm = sense_depth_realistic(flat_view(ramp, shape=ramp.shape), model, np.random.default_rng(6), focal_px=290.0,
                               shift_px=(4.0, 0.0))
    assert np.array_equal(mm[:, :70], np.rint(1000 * ramp[:, 2:72]).astype(np.uint16))
    # Lateral noise: 0.8 native px = 0.4 output px; a pixel reads its x neighbour (which, on this ramp along
    # x, changes its value) when |dx| > 0.5 px: P(|N| > 1.25 sigma) = 0.211.
    lateral = dataclasses.replace(model, lateral_px=0.8)
    mm = sense_depth_realistic(flat_view(ramp, shape=ramp.shape), lateral, np.random.default_rng(6), 290.0)
    moved = mm[:, 1:-1] != np.rint(1000 * ramp[:, 1:-1]).astype(np.uint16)
    assert moved.mean() == pytest.approx(0.211, abs=4 * np.sqrt(0.211 * 0.789 / moved.size))
    drift = video_misalignment(KINECT, np.random.default_rng(0), 24)
    assert drift.shape == (24, 2) and np.all(np.abs(drift) < 4 * KINECT.misalign_px)
    assert np.ptp(drift[:, 0]) > 0.1                                   # it drifts over the video


def test_projector_shadow_falls_left_of_a_box_in_front_of_a_wall():
    import open3d as o3d
    intr = camera_intrinsics(160, 120)
    box = o3d.geometry.TriangleMesh.create_box(0.2, 0.2, 0.1)
    box.translate((-0.1, -0.1, 0.8))
    wall = o3d.geometry.TriangleMesh.create_box(4.0, 4.0, 0.01)
    wall.translate((-2.0, -2.0, 1.5))
    white = Material("plain", np.full(3, 0.6), np.full(3, 0.6))
    surfaces = []
    for label, mesh in ((1, box), (0, wall)):
        v = np.asarray(mesh.vertices, dtype=np.float32)
        t = np.asarray(mesh.triangles, dtype=np.uint32)
        surfaces.append(Surface(v, t, corner_normals(v, t), white, label))
    view = render_view(surfaces, intr, np.eye(4), Lighting((0.0, -0.3, -1.0), 0.7, 0.3), False, KINECT.baseline_m)
    rows = np.flatnonzero((view.label == 1).any(axis=1))
    width_px = intr.fx * KINECT.baseline_m * (1 / 0.8 - 1 / 1.5)           # 6.3 px
    for r in rows[2:-2]:
        left = np.flatnonzero(view.label[r] == 1).min()
        shadow = np.flatnonzero(view.projector_shadow[r])
        assert len(shadow) and shadow.max() < left                              # only on the left
        assert len(shadow) == pytest.approx(width_px, abs=1.5)
    mm = sense_depth_realistic(view, QUIET, np.random.default_rng(7), intr.fx)
    assert np.all(mm[view.projector_shadow] == 0)


# ---------------------------------------------------------------- colour

def test_auto_exposure_settles_then_follows_with_a_lag():
    dark = np.full((40, 40, 3), 0.1, np.float32)
    image, gain = sense_color_realistic(dark, KINECT, np.random.default_rng(8))
    assert gain == pytest.approx(KINECT.ae_target / 0.1)
    assert image.mean() == pytest.approx(255 * KINECT.ae_target, abs=2)
    _, next_gain = sense_color_realistic(dark * 2, KINECT, np.random.default_rng(8), gain)
    assert next_gain == pytest.approx(gain * 0.5 ** KINECT.ae_speed)            # 30% of the way (in log)
    # Shot plus read noise: sigma^2 = read^2 + shot * level (blur does not touch a flat image).
    level = 255 * KINECT.ae_target
    assert image.astype(float).std() == pytest.approx(np.sqrt(KINECT.read_noise ** 2 + KINECT.shot_noise * level),
                                                      rel=0.1)
