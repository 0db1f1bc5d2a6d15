"""CPU ray-cast rendering of synthetic RGB-D frames: materials, lighting, sensor noise.

A scene is a list of :class:`Surface` (a triangle mesh in world coordinates
with a :class:`Material` and an instance label). :func:`render_view` casts one
ray per pixel with Open3D's ``RaycastingScene`` and returns the noise-free
geometry and Lambertian radiance as a :class:`View`; :func:`sense_color` and
:func:`sense_depth` turn a view into what a Kinect-like structured-light RGB-D
camera would deliver (blur and noise; depth noise, quantisation and dropouts).

World coordinates are metres with z up. Cameras follow the OpenCV convention
(x right, y down, z forward) and are given as 4x4 world-to-camera matrices.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
import open3d as o3d

from common.threads import limit_open3d_threads
from common.types import Intrinsics

limit_open3d_threads()  # the process's thread policy, whether it was applied before this import or is after

PATTERNS = ("plain", "stripes", "sectors", "checks", "dots", "gradient", "noise", "wood", "bricks")

# Cell size of the fine albedo speckle that every material carries, in metres:
# about one pixel at 1 m, so surfaces have texture that moves with them.
_GRAIN_CELL_M = 0.003

# Rays leave a surface this far along its normal, so they do not hit the
# surface they start from (its triangles are up to a few mm off the true shape).
_SURFACE_OFFSET_M = 0.002

# Nothing nearer than this to the camera blocks the depth projector; it bounds
# how far (in pixels) from a point its projector shadow's caster can be.
_NEAREST_BLOCKER_M = 0.25


@dataclass
class Material:
    """Albedo (RGB reflectance in [0, 1]) as a function of position.

    Positions are in the surface's own frame (the object frame for objects,
    the world frame for the room), so a pattern sticks to its object.

    pattern: one of :data:`PATTERNS`.
    color, color2: the two albedos the pattern mixes, each (3,) in [0, 1].
    frequency: spatial frequency in cycles per metre ("sectors": number of sectors).
    axis: (3,) unit vector the pattern varies along (stripes, gradient, wood, and
        the horizontal direction of bricks).
    phase: offset of the pattern, in cycles.
    extent: (low, high) coordinate along ``axis`` that a gradient spans, metres.
    waves: (K, 4) plane waves (kx, ky, kz in radians per metre, phase) whose
        normalised sum of sines is the smooth noise of "noise" and "wood".
    grain: relative amplitude of a fine speckle multiplied onto every pattern.
    back_color: (3,) albedo seen from behind a surface (the inside of a mug or
        bowl), or None to use the front albedo on both sides.
    """

    pattern: str
    color: np.ndarray
    color2: np.ndarray
    frequency: float = 20.0
    axis: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))
    phase: float = 0.0
    extent: tuple[float, float] = (0.0, 1.0)
    waves: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    grain: float = 0.0
    back_color: np.ndarray | None = None

    def __post_init__(self):
        if self.pattern not in PATTERNS:
            raise ValueError(f"unknown pattern {self.pattern!r}; use one of {PATTERNS}")
        # Rendering runs in float32, which numpy's vectorised sin and friends do twice as fast.
        for name in ("color", "color2", "axis", "waves", "back_color"):
            if getattr(self, name) is not None:
                setattr(self, name, np.asarray(getattr(self, name), dtype=np.float32))


def transform(points: np.ndarray, matrix: np.ndarray, offset=None) -> np.ndarray:
    """``points @ matrix.T (+ offset)`` for (..., k) points and an (m, k) matrix (or a (k,) vector).

    Written out column by column because numpy hands such thin products to a
    multi-threaded BLAS whose thread start-up makes them 10-50x slower on a
    busy machine.
    """
    matrix = np.asarray(matrix)
    columns = [points[..., k] for k in range(points.shape[-1])]
    rows = [matrix] if matrix.ndim == 1 else matrix
    out = [sum(c * w for c, w in zip(columns, row)) for row in rows]
    out = out[0] if matrix.ndim == 1 else np.stack(out, axis=-1)
    return out if offset is None else out + offset


def _row_dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Dot products of matching rows of two (N, k) arrays."""
    return np.einsum("ij,ij->i", a, b)


def _wave_noise(points: np.ndarray, waves: np.ndarray) -> np.ndarray:
    """Smooth noise in roughly [-1, 1] at (N, 3) points: a normalised sum of plane waves."""
    if len(waves) == 0:
        return np.zeros(len(points), dtype=np.float32)
    return np.sin(transform(points, waves[:, :3], waves[:, 3])).sum(axis=1) * np.float32(np.sqrt(2.0 / len(waves)))


def _grain(points: np.ndarray) -> np.ndarray:
    """Per-cell hash in [-0.5, 0.5] of (N, 3) points: a speckle fixed to the surface."""
    cell = np.floor(points / np.float32(_GRAIN_CELL_M)).astype(np.int32)     # products wrap around: fine for a hash
    h = (cell[:, 0] * 73856093) ^ (cell[:, 1] * 19349663) ^ (cell[:, 2] * 83492791)
    return (h & 1023).astype(np.float32) / np.float32(1023.0) - np.float32(0.5)


def _pattern_weight(m: Material, p: np.ndarray) -> np.ndarray:
    """How much of ``color2`` (0..1) the pattern puts at each of the (N, 3) points."""
    if m.pattern == "plain":
        return np.zeros(len(p), dtype=np.float32)
    along = transform(p, m.axis)
    if m.pattern == "stripes":
        return (np.mod(along * m.frequency + m.phase, 1.0) < 0.5).astype(np.float32)
    if m.pattern == "sectors":
        turn = np.arctan2(p[:, 1], p[:, 0]) / (2 * np.pi)
        return (np.mod(turn * round(m.frequency) + m.phase, 1.0) < 0.5).astype(np.float32)
    if m.pattern == "checks":
        # Rounding to 10 um keeps flat faces that lie on a cell boundary (the
        # table top at z = 0) on one side of it instead of flickering.
        cells = np.floor(np.round(p, 5) * m.frequency + m.phase + np.array([0.0, 0.37, 0.71]))
        return (cells.sum(axis=1).astype(np.int64) % 2).astype(np.float32)
    if m.pattern == "dots":
        q = p * m.frequency + m.phase
        return (np.linalg.norm(q - np.round(q), axis=1) < 0.3).astype(np.float32)
    if m.pattern == "gradient":
        low, high = m.extent
        return np.clip((along - low) / max(high - low, 1e-6), 0.0, 1.0)
    if m.pattern == "noise":
        return np.clip(0.5 + 1.5 * _wave_noise(p, m.waves), 0.0, 1.0)
    if m.pattern == "wood":
        rings = along * m.frequency + 1.5 * _wave_noise(p, m.waves) + m.phase
        return (0.5 + 0.5 * np.sin(2 * np.pi * rings)) ** 3
    # bricks: rows of height 1/frequency along z, bricks twice as long along axis,
    # every other row shifted by half a brick; color2 is the mortar.
    q = np.round(p, 5)
    row = q[:, 2] * m.frequency + m.phase
    col = along * m.frequency / 2 + 0.5 * np.floor(row)
    return ((np.mod(row, 1.0) < 0.1) | (np.mod(col, 1.0) < 0.05)).astype(np.float32)


def albedo(material: Material, points: np.ndarray, back: np.ndarray | None = None) -> np.ndarray:
    """Albedo (N, 3) float32 of ``material`` at (N, 3) points of its own frame.

    ``back`` (N,) bool marks points seen from behind their surface; they get
    ``material.back_color`` when the material has one.
    """
    p = np.asarray(points)
    w = _pattern_weight(material, p)[:, None].astype(np.float32)
    rgb = (1.0 - w) * material.color + w * material.color2
    if back is not None and material.back_color is not None:
        rgb[back] = material.back_color
    if material.grain > 0:
        rgb *= (1.0 + np.float32(material.grain) * _grain(p))[:, None]
    return np.clip(rgb, 0.0, 1.0).astype(np.float32)


def corner_normals(vertices: np.ndarray, triangles: np.ndarray, crease_deg: float = 35.0) -> np.ndarray:
    """Smooth-shading normals (M, 3, 3) float32: one per corner of each of the M triangles.

    A corner's normal is the area-weighted mean of the normals of the triangles
    around its vertex that bend less than ``crease_deg`` from the corner's own
    triangle, so curved surfaces shade smoothly while box edges and the rims of
    cylinder caps stay sharp. Normals follow the right-hand winding of triangles.
    """
    v = np.asarray(vertices, dtype=np.float64)
    t = np.asarray(triangles, dtype=np.int64)
    face = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
    unit = face / np.maximum(np.linalg.norm(face, axis=1, keepdims=True), 1e-20)
    # Vertex -> incident triangles, as a padded (V, max degree) table.
    corner_vertex = t.reshape(-1)
    corner_face = np.repeat(np.arange(len(t)), 3)
    order = np.argsort(corner_vertex, kind="stable")
    counts = np.bincount(corner_vertex, minlength=len(v))
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])
    rank = np.arange(len(order)) - first[corner_vertex[order]]
    incident = np.full((len(v), max(int(counts.max()), 1)), -1, dtype=np.int64)
    incident[corner_vertex[order], rank] = corner_face[order]
    around = incident[t]                                   # (M, 3, degree)
    bend = np.einsum("mcdk,mk->mcd", unit[np.maximum(around, 0)], unit)
    keep = (around >= 0) & (bend > np.cos(np.radians(crease_deg)))
    summed = np.einsum("mcd,mcdk->mck", keep.astype(float), face[np.maximum(around, 0)])
    length = np.linalg.norm(summed, axis=2, keepdims=True)
    normals = np.where(length > 1e-20, summed / np.maximum(length, 1e-20), unit[:, None, :])
    return normals.astype(np.float32)


@dataclass
class Surface:
    """One mesh of a scene, in world coordinates.

    vertices: (N, 3) float32 metres; triangles: (M, 3) uint32 vertex indices;
    normals: (M, 3, 3) float32 per-corner shading normals (see :func:`corner_normals`);
    material: its albedo; label: the instance id written into the instance
    mask (0 = background); to_local: 4x4 world-to-material-frame transform
    (the inverse object pose), or None when the material is in world coordinates.
    """

    vertices: np.ndarray
    triangles: np.ndarray
    normals: np.ndarray
    material: Material
    label: int = 0
    to_local: np.ndarray | None = None
    smooth: bool = field(init=False)

    def __post_init__(self):
        # Flat-shaded meshes (boxes, the room) can use the ray caster's face normal as they are.
        self.smooth = not np.array_equal(self.normals, np.repeat(self.normals[:, :1], 3, axis=1))


@dataclass(frozen=True)
class Lighting:
    """A directional light plus ambient light, and the colour of empty space.

    direction: (3,) unit vector from surfaces towards the light; intensity and
    ambient: scale of the direct and ambient terms; tint: (3,) RGB gain of the
    light (its colour temperature); void: (3,) radiance of rays that hit nothing.
    """

    direction: tuple[float, float, float]
    intensity: float
    ambient: float
    tint: tuple[float, float, float] = (1.0, 1.0, 1.0)
    void: tuple[float, float, float] = (0.05, 0.05, 0.05)


@dataclass
class View:
    """Noise-free result of ray casting one camera view (all arrays (H, W[, 3])).

    radiance: float32 shaded colour, ~[0, 1]; depth: float32 distance along the
    optical axis in metres, inf where the ray hits nothing; label: uint16
    instance id per pixel (0 = background or nothing); cos_incidence: float32
    cosine between the viewing ray and the surface normal (0 where nothing is
    hit); projector_shadow: bool, True where the depth sensor's projector cannot
    see the surface (no structured light there, so no depth reading); albedo:
    float32 (H, W, 3) unshaded reflectance of what each pixel sees (0 where
    nothing is hit), or None (the realistic sensors' dark-surface dropout uses it).
    """

    radiance: np.ndarray
    depth: np.ndarray
    label: np.ndarray
    cos_incidence: np.ndarray
    projector_shadow: np.ndarray
    albedo: np.ndarray | None = None


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """4x4 world-to-camera matrix of a camera at ``eye`` looking at ``target``.

    The camera's y axis points down in the image, opposite ``up``; ``up`` must
    not be parallel to the viewing direction.
    """
    eye, target, up = (np.asarray(a, dtype=np.float64) for a in (eye, target, up))
    forward = target - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    rotation = np.stack([right, down, forward])       # rows: camera axes in world coordinates
    pose = np.eye(4)
    pose[:3, :3] = rotation
    pose[:3, 3] = -rotation @ eye
    return pose


def _pinhole_rays(intrinsics: Intrinsics, world_to_camera: np.ndarray) -> np.ndarray:
    """(H, W, 6) float32 rays (origin, direction) with camera-z component of direction 1.

    Open3D samples pixel (u, v) at (u + 0.5, v + 0.5); the principal point is
    shifted by half a pixel so pixel (u, v) looks along ((u - cx) / fx, (v - cy) / fy, 1),
    the convention that whoever back-projects our depth uses.
    """
    k = np.array([[intrinsics.fx, 0.0, intrinsics.cx + 0.5],
                  [0.0, intrinsics.fy, intrinsics.cy + 0.5],
                  [0.0, 0.0, 1.0]])
    rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(
        o3d.core.Tensor(k), o3d.core.Tensor(world_to_camera), intrinsics.width, intrinsics.height)
    return rays.numpy()


def render_view(surfaces: list[Surface], intrinsics: Intrinsics, world_to_camera: np.ndarray,
                lighting: Lighting, shadows: bool = True, projector_baseline_m: float = 0.075,
                n_threads: int = 0) -> View:
    """Ray-cast ``surfaces`` from a pinhole camera and shade them (Lambertian).

    shadows: cast a shadow ray per pixel towards the light.
    projector_baseline_m: offset of the depth projector along the camera's x
        axis; surfaces it cannot see are marked in ``View.projector_shadow``
        (0 disables this).
    n_threads: Open3D ray-casting threads, 0 = all cores.
    Returns a :class:`View` of size (intrinsics.height, intrinsics.width).
    """
    scene = o3d.t.geometry.RaycastingScene()
    ids = [scene.add_triangles(o3d.core.Tensor(s.vertices), o3d.core.Tensor(s.triangles)) for s in surfaces]
    surface_of_id = np.zeros(max(ids) + 1, dtype=np.int64)
    surface_of_id[ids] = np.arange(len(surfaces))

    height, width = intrinsics.height, intrinsics.width
    rays = _pinhole_rays(intrinsics, world_to_camera).reshape(-1, 6)
    hits = scene.cast_rays(o3d.core.Tensor(rays), nthreads=n_threads)
    t_hit = hits["t_hit"].numpy()
    pix = np.flatnonzero(np.isfinite(t_hit))
    # Visit hit pixels grouped by surface, so that each surface's pixels are one slice.
    # (np.take gathers rows several times faster than fancy indexing.)
    surface_index = surface_of_id[np.take(hits["geometry_ids"].numpy(), pix)]
    order = np.argsort(surface_index, kind="stable")
    pix, surface_index = pix[order], surface_index[order]
    bounds = np.searchsorted(surface_index, np.arange(len(surfaces) + 1))

    t = np.take(t_hit, pix)
    hit_rays = np.take(rays, pix, axis=0)
    direction = hit_rays[:, 3:]
    points = hit_rays[:, :3] + t[:, None] * direction
    inverse_length = 1.0 / np.sqrt(_row_dot(direction, direction))
    geometric = np.take(hits["primitive_normals"].numpy(), pix, axis=0)
    back = _row_dot(geometric, direction) > 0
    # Shade both sides of every surface: a back face is one seen from inside.
    flip = np.where(back, np.float32(-1.0), np.float32(1.0))[:, None]
    geometric *= flip
    triangle = np.take(hits["primitive_ids"].numpy(), pix)
    uv = np.take(hits["primitive_uvs"].numpy(), pix, axis=0)
    normal = geometric.copy()
    color = np.empty_like(points)
    label = np.zeros(height * width, dtype=np.uint16)
    for k, surface in enumerate(surfaces):
        part = slice(bounds[k], bounds[k + 1])
        if part.start == part.stop:
            continue
        if surface.smooth:
            # Barycentric interpolation of the corner normals: (1 - u - v) n0 + u n1 + v n2.
            corners = np.take(surface.normals, triangle[part], axis=0)
            u, v = uv[part, :1], uv[part, 1:]
            normal[part] = corners[:, 0] + u * (corners[:, 1] - corners[:, 0]) + v * (corners[:, 2] - corners[:, 0])
            normal[part] *= flip[part]
        local = points[part]
        if surface.to_local is not None:
            to_local = surface.to_local.astype(np.float32)
            local = transform(local, to_local[:3, :3], to_local[:3, 3])
        color[part] = albedo(surface.material, local, back[part])
        label[pix[part]] = surface.label
    normal /= np.sqrt(np.maximum(_row_dot(normal, normal), 1e-24))[:, None]
    reflectance = np.zeros((height * width, 3), dtype=np.float32)
    reflectance[pix] = color

    light = np.asarray(lighting.direction, dtype=np.float32)
    direct = np.clip(transform(normal, light), 0.0, None)
    if shadows and len(pix):
        shadow_rays = np.empty((len(pix), 6), dtype=np.float32)
        shadow_rays[:, :3] = points + _SURFACE_OFFSET_M * geometric
        shadow_rays[:, 3:] = light
        direct[scene.test_occlusions(o3d.core.Tensor(shadow_rays), nthreads=n_threads).numpy()] = 0.0
    color *= (lighting.ambient + lighting.intensity * direct)[:, None] * np.asarray(lighting.tint, np.float32)
    radiance = np.empty((height * width, 3), dtype=np.float32)
    radiance[:] = lighting.void
    radiance[pix] = color

    projector_shadow = np.zeros(height * width, dtype=bool)
    if projector_baseline_m > 0 and len(pix):
        camera_to_world = np.linalg.inv(world_to_camera)
        projector = camera_to_world[:3, 3] + projector_baseline_m * camera_to_world[:3, 0]
        # Seen from the camera, whatever blocks the projector's view of a point
        # lies in the same image row, to its right, within the point's
        # disparity; only points with something nearer there need a test.
        reach = int(np.ceil(intrinsics.fx * projector_baseline_m / _NEAREST_BLOCKER_M))
        right_min = cv2.erode(t_hit.reshape(height, width), np.ones((1, reach + 1), np.uint8), anchor=(0, 0),
                              borderType=cv2.BORDER_CONSTANT, borderValue=np.inf).reshape(-1)
        suspects = np.flatnonzero(np.take(right_min, pix) < 0.995 * t)
        # Segments from the projector to each suspect, stopped 0.5% short of
        # the point so that the surface itself does not count as a blocker.
        segments = np.empty((len(suspects), 6), dtype=np.float32)
        segments[:, :3] = projector
        segments[:, 3:] = np.take(points, suspects, axis=0) - projector.astype(np.float32)
        projector_shadow[pix[suspects]] = scene.test_occlusions(o3d.core.Tensor(segments), tnear=0.0, tfar=0.995,
                                                                nthreads=n_threads).numpy()

    depth = np.full(height * width, np.inf, dtype=np.float32)
    depth[pix] = t          # rays have unit camera-z, so the ray parameter is the depth
    cos_incidence = np.zeros(height * width, dtype=np.float32)
    cos_incidence[pix] = np.abs(_row_dot(normal, direction)) * inverse_length
    return View(radiance.reshape(height, width, 3), depth.reshape(height, width), label.reshape(height, width),
                cos_incidence.reshape(height, width), projector_shadow.reshape(height, width),
                reflectance.reshape(height, width, 3))


def sense_color(radiance: np.ndarray, rng: np.random.Generator, noise_sigma: float = 2.0,
                blur_sigma_px: float = 0.6) -> np.ndarray:
    """Colour image (H, W, 3) uint8 RGB that a camera makes of ``radiance`` (H, W, 3) float.

    The optics blur by a Gaussian of ``blur_sigma_px`` (which also smooths the
    one-ray-per-pixel aliasing), the sensor adds Gaussian noise of
    ``noise_sigma`` grey levels, and values are clipped to 0..255.
    """
    image = radiance.astype(np.float32) * 255.0
    if blur_sigma_px > 0:
        image = cv2.GaussianBlur(image, (0, 0), blur_sigma_px)
    if noise_sigma > 0:
        image += np.float32(noise_sigma) * rng.standard_normal(image.shape, dtype=np.float32)
    return np.clip(np.rint(image), 0, 255).astype(np.uint8)


def _depth_edges(depth: np.ndarray, relative_jump: float = 0.03, min_jump_m: float = 0.015) -> np.ndarray:
    """(H, W) bool: pixels next to a depth discontinuity (or next to missing geometry)."""
    z = np.where(np.isfinite(depth), depth, 100.0)
    edge = np.zeros(z.shape, dtype=bool)
    for axis in (0, 1):
        a = np.moveaxis(z, axis, 0)
        jump = np.abs(a[1:] - a[:-1]) > np.maximum(min_jump_m, relative_jump * np.minimum(a[1:], a[:-1]))
        e = np.moveaxis(edge, axis, 0)
        e[1:] |= jump
        e[:-1] |= jump
    return edge


def sense_depth(view: View, rng: np.random.Generator, noise_mm_at_1m: float = 1.5,
                dropout_rate: float = 0.005, edge_dropout: float = 0.3, grazing_angle_deg: float = 80.0,
                holes_per_frame: float = 0.5, hole_radius_px: tuple[int, int] = (2, 6),
                range_m: tuple[float, float] = (0.4, 4.0)) -> np.ndarray:
    """Depth image (H, W) uint16 millimetres, 0 = no reading, that a Kinect-like sensor makes of ``view``.

    noise_mm_at_1m: standard deviation of the Gaussian depth noise at 1 m; it
        grows with the square of the depth, as for structured light.
    dropout_rate: fraction of pixels that randomly give no reading.
    edge_dropout: probability that a pixel at a depth discontinuity gives none.
    grazing_angle_deg: incidence angle beyond which no reading comes back; the
        chance of losing a reading ramps up over the 8 degrees before it.
    holes_per_frame: mean number (Poisson) of elliptic holes per frame, of
        radius ``hole_radius_px`` (low, high), as from dark or shiny spots.
    range_m: (near, far) working range; nothing is read outside it.
    Projector-shadowed pixels (``view.projector_shadow``) never give a reading.
    """
    z = view.depth
    height, width = z.shape
    valid = np.isfinite(z) & (z >= range_m[0]) & (z <= range_m[1]) & ~view.projector_shadow
    angle = np.degrees(np.arccos(np.clip(view.cos_incidence, 0.0, 1.0)))
    p_lost = np.clip((angle - (grazing_angle_deg - 8.0)) / 8.0, 0.0, 1.0)
    valid &= rng.random(z.shape, dtype=np.float32) >= p_lost
    valid &= ~(_depth_edges(z) & (rng.random(z.shape, dtype=np.float32) < edge_dropout))
    valid &= rng.random(z.shape, dtype=np.float32) >= dropout_rate
    holes = np.zeros(z.shape, dtype=np.uint8)
    for _ in range(rng.poisson(holes_per_frame)):
        cx, cy = int(rng.integers(width)), int(rng.integers(height))
        axes = tuple(int(a) for a in rng.integers(hole_radius_px[0], hole_radius_px[1] + 1, size=2))
        cv2.ellipse(holes, (cx, cy), axes, float(rng.uniform(0, 180)), 0, 360, 1, -1)
    valid &= holes == 0
    zm = np.where(valid, z, np.float32(0.0)) * np.float32(1000.0)
    sigma_mm = np.float32(noise_mm_at_1m / 1e6) * zm ** 2         # noise_mm_at_1m * (z / 1 m)^2, z in mm
    zm += sigma_mm * rng.standard_normal(z.shape, dtype=np.float32)
    return np.where(valid, np.clip(np.rint(zm), 1, 65535), 0).astype(np.uint16)
