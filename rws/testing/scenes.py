"""Synthetic RGB-D tabletop scenes ray-cast with open3d, for tests and benches.

A scene is a floor (the table, z = 0 in world metres, z up) and a textured back
wall, with a few primitives standing on the floor.  ``render_scene`` looks at it
with a pinhole camera and returns a :class:`common.types.Frame` (RGB uint8,
depth uint16 millimetres) plus the ray-cast instance mask (0 = floor, wall or
nothing; object ``k`` of the list = ``k + 1``).

Example::

    objects = [Primitive("box", (0.08, 0.08, 0.10), (-0.15, 0.0), (200, 40, 40))]
    frame, ids = render_scene(objects)
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from common.types import Frame, Intrinsics

#: 320x240 camera with a Kinect-like 57 degree horizontal field of view.
DEFAULT_INTRINSICS = Intrinsics(fx=290.0, fy=290.0, cx=159.5, cy=119.5, width=320, height=240)


@dataclass(frozen=True)
class Primitive:
    """One object standing on the floor.

    kind: "box" (size = x, y, z extents), "sphere" (size = (radius,)) or
    "cylinder" (size = (radius, height)), all in metres; xy: centre of its
    footprint on the floor (m); color: RGB 0-255 before shading; instance:
    ground-truth id, by default its position in the object list + 1 (give
    several primitives one id to build a non-convex object).
    """

    kind: str
    size: tuple[float, ...]
    xy: tuple[float, float]
    color: tuple[int, int, int]
    instance: int | None = None


def _mesh(p: Primitive) -> o3d.geometry.TriangleMesh:
    """Legacy triangle mesh of ``p`` placed on the floor at ``p.xy``."""
    x, y = p.xy
    if p.kind == "box":
        sx, sy, sz = p.size
        mesh = o3d.geometry.TriangleMesh.create_box(sx, sy, sz)
        mesh.translate((x - sx / 2, y - sy / 2, 0.0))
    elif p.kind == "sphere":
        (r,) = p.size
        mesh = o3d.geometry.TriangleMesh.create_sphere(r, resolution=40)
        mesh.translate((x, y, r))
    elif p.kind == "cylinder":
        r, h = p.size
        mesh = o3d.geometry.TriangleMesh.create_cylinder(r, h, resolution=48)
        mesh.translate((x, y, h / 2))  # open3d centres the cylinder on the origin
    else:
        raise ValueError(f"unknown primitive kind {p.kind!r}")
    return mesh


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """4x4 world-to-camera matrix, OpenCV axes (x right, y down, z forward)."""
    eye, target, up = (np.asarray(v, dtype=float) for v in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    extrinsic = np.eye(4)
    extrinsic[:3, :3] = np.stack([x, y, z])
    extrinsic[:3, 3] = -extrinsic[:3, :3] @ eye
    return extrinsic


def default_camera(distance: float = 0.8, elevation_deg: float = 30.0,
                   target=(0.0, 0.0, 0.05)) -> np.ndarray:
    """World-to-camera matrix ``distance`` m from ``target``, looking down ``elevation_deg``."""
    e = np.deg2rad(elevation_deg)
    target = np.asarray(target, dtype=float)
    eye = target + distance * np.array([0.0, -np.cos(e), np.sin(e)])
    return look_at(eye, target)


def _wall_texture(points: np.ndarray) -> np.ndarray:
    """Checkerboard of 5 cm tiles on the wall plane: two beige tones per tile, RGB float."""
    tiles = (np.floor(points[:, 0] / 0.05) + np.floor(points[:, 2] / 0.05)).astype(int) % 2
    return np.where(tiles[:, None] == 1, [[190.0, 170.0, 140.0]], [[120.0, 100.0, 80.0]])


def render_scene(objects: list[Primitive],
                 extrinsic: np.ndarray | None = None,
                 intrinsics: Intrinsics = DEFAULT_INTRINSICS,
                 wall_y: float = 0.35,
                 depth_noise_mm: float = 0.0,
                 seed: int = 0,
                 video_id: str = "synthetic",
                 index: int = 0) -> tuple[Frame, np.ndarray]:
    """Ray-cast floor + back wall (plane y = ``wall_y``) + ``objects``.

    Returns (frame, instance_ids): the frame has Lambert-shaded colour and depth
    in mm (``depth_noise_mm`` Gaussian noise, seeded); instance_ids is an int32
    (H, W) array, 0 on floor/wall/miss and ``objects[k].instance`` (default
    k + 1) on ``objects[k]``.
    """
    extrinsic = default_camera() if extrinsic is None else extrinsic
    scene = o3d.t.geometry.RaycastingScene()
    floor = o3d.geometry.TriangleMesh.create_box(4.0, 4.0, 0.01).translate((-2.0, -2.0, -0.01))
    wall = o3d.geometry.TriangleMesh.create_box(4.0, 0.01, 3.0).translate((-2.0, wall_y, -0.01))
    meshes = [floor, wall] + [_mesh(p) for p in objects]
    geometry_ids = [scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(m)) for m in meshes]

    K = np.array([[intrinsics.fx, 0, intrinsics.cx], [0, intrinsics.fy, intrinsics.cy], [0, 0, 1]])
    rays = scene.create_rays_pinhole(o3d.core.Tensor(K), o3d.core.Tensor(extrinsic),
                                     intrinsics.width, intrinsics.height)
    hit = scene.cast_rays(rays)
    rays = rays.numpy()
    t_hit = hit["t_hit"].numpy()
    geometry = hit["geometry_ids"].numpy()
    normals = hit["primitive_normals"].numpy()
    valid = np.isfinite(t_hit)

    points = rays[..., :3] + np.where(valid, t_hit, 0.0)[..., None] * rays[..., 3:]
    # Depth is the camera-frame z of the hit point, whatever the ray direction's norm.
    z = (points @ extrinsic[2, :3] + extrinsic[2, 3])
    rng = np.random.default_rng(seed)
    depth = z * 1000.0 + rng.normal(0.0, depth_noise_mm, z.shape) if depth_noise_mm else z * 1000.0
    depth_mm = np.where(valid, np.clip(np.round(depth), 0, 65535), 0).astype(np.uint16)

    base = np.zeros(points.shape, dtype=float)
    instance_ids = np.zeros(t_hit.shape, dtype=np.int32)
    floor_px = valid & (geometry == geometry_ids[0])
    wall_px = valid & (geometry == geometry_ids[1])
    base[floor_px] = (150.0, 150.0, 155.0)
    base[wall_px] = _wall_texture(points[wall_px])
    for k, (p, gid) in enumerate(zip(objects, geometry_ids[2:])):
        px = valid & (geometry == gid)
        base[px] = p.color
        instance_ids[px] = k + 1 if p.instance is None else p.instance
    light = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    shade = 0.45 + 0.55 * np.clip(np.abs(normals @ light), 0.0, 1.0)
    color = np.clip(base * shade[..., None], 0, 255).astype(np.uint8)

    frame = Frame(video_id=video_id, index=index, timestamp_ns=index * 33_333_333,
                  color=color, depth_mm=depth_mm, intrinsics=intrinsics)
    return frame, instance_ids


def separated_objects() -> list[Primitive]:
    """Three primitives well apart (>= 8 cm gaps): a red box, a green sphere, a blue cylinder."""
    return [
        Primitive("box", (0.08, 0.08, 0.10), (-0.18, 0.0), (200, 40, 40)),
        Primitive("sphere", (0.045,), (0.0, 0.02), (40, 180, 60)),
        Primitive("cylinder", (0.035, 0.12), (0.17, -0.02), (50, 70, 200)),
    ]


def touching_pair() -> list[Primitive]:
    """A yellow box with a purple sphere resting against its right side, plus a separate cylinder."""
    return [
        Primitive("box", (0.08, 0.08, 0.12), (-0.06, 0.0), (220, 200, 40)),
        Primitive("sphere", (0.04,), (0.02, 0.0), (150, 50, 170)),  # touches x = -0.02
        Primitive("cylinder", (0.03, 0.09), (-0.22, 0.05), (40, 160, 170)),
    ]


def step_object() -> list[Primitive]:
    """A non-convex orange object (instance 1): a tall block standing on the back half of a wide
    low slab, so the slab's top meets the block's front in a concave fold; plus a grey box."""
    return [
        Primitive("box", (0.14, 0.08, 0.04), (-0.05, 0.0), (230, 130, 30), instance=1),
        Primitive("box", (0.05, 0.04, 0.12), (-0.05, 0.02), (230, 130, 30), instance=1),
        Primitive("box", (0.06, 0.06, 0.07), (0.16, 0.0), (90, 90, 110), instance=2),
    ]
