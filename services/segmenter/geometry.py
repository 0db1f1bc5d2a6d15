"""3-D half of the segmenter: depth -> points -> planes removed -> convex segments.

Each function takes plain numpy arrays and explicit parameters and returns
numpy arrays, so every step can be tested and timed on its own.  Points are in
the camera frame (metres, x right, y down, z forward; the camera is at the
origin).
"""
from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from common.types import Intrinsics


def depth_metres(depth: np.ndarray) -> np.ndarray:
    """(H, W) depth in millimetres (uint16, or float) -> float32 metres, 0 = no reading.

    0, negative, NaN and inf millimetre values all mean "no reading".
    """
    depth_m = depth.astype(np.float32) * np.float32(0.001)
    with np.errstate(invalid="ignore"):  # NaN compares False: it becomes "no reading"
        reading = np.isfinite(depth_m) & (depth_m > 0)
    return np.where(reading, depth_m, np.float32(0.0))


def back_project(depth_m: np.ndarray, valid: np.ndarray, intrinsics: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Pinhole back-projection of the valid pixels.

    Returns (points (N, 3) float64 metres, pixel (N,) int64 flat indices into
    the (H, W) image, in row-major order).
    """
    pixel = np.flatnonzero(valid)
    return project_pixels(depth_m, pixel, intrinsics), pixel


def project_pixels(depth_m: np.ndarray, pixel: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    """(N, 3) float64 points in metres of the flat pixel indices ``pixel`` into the (H, W) image, in their order."""
    v, u = np.divmod(pixel, depth_m.shape[1])
    z = depth_m.ravel()[pixel].astype(np.float64)
    x = (u - intrinsics.cx) * z / intrinsics.fx
    y = (v - intrinsics.cy) * z / intrinsics.fy
    return np.column_stack([x, y, z])


def remove_planes(points: np.ndarray, distance_m: float, iterations: int, max_planes: int,
                  min_fraction: float, sample_points: int, seed: int,
                  min_extent_m: float = float("inf"), min_extent_fraction: float = 0.01,
                  max_behind_fraction: float = 1.0,
                  distance_growth: float = 0.0) -> tuple[np.ndarray, list[np.ndarray]]:
    """Find up to ``max_planes`` large planes (table, back wall) and cut them away.

    RANSAC (:func:`ransac_plane`) runs on an evenly strided subsample of
    at most ``sample_points`` of the points still searched, because the plane
    model is found as reliably from a few thousand points as from all of
    them; inliers are then counted on all points.  A plane is accepted only
    if it holds at least ``min_fraction`` of all points, so that the face of
    a single object is not mistaken for a support plane, or if it holds at
    least ``min_extent_fraction`` of them spread over more than
    ``min_extent_m`` (the diagonal of the inliers' bounding box): a strip of
    wall at the image edge is small in the image but larger than any object
    face.  Each plane is oriented with the camera on its positive side and
    only points more than ``distance_m`` on that side survive: this drops the
    plane and anything under the table or behind the wall.

    A support surface has the scene in front of it. A plane with more than
    ``max_behind_fraction`` of the other kept points behind it (farther than
    ``distance_m`` on the side away from the camera) is an object's face
    filling much of a close-up view (an object-centred crop): it is not
    removed, its inliers are left out of the search, and the search goes on,
    trying at most ``2 * max_planes`` planes in all.

    Depth error grows with the square of the depth on triangulating sensors (structured light, stereo), so
    a point's inlier band is max(``distance_m``, ``distance_growth`` * z^2) (z in metres): a far wall or the
    far end of the table is removed whole although its readings scatter by centimetres.

    Returns (keep (N,) bool, planes: list of (4,) [a, b, c, d] with unit
    normal, a x + b y + c z + d > 0 on the camera side).
    """
    keep = np.ones(len(points), dtype=bool)
    searched = keep.copy()
    planes: list[np.ndarray] = []
    min_inliers = max(3, int(np.ceil(min_fraction * len(points))))
    band = np.maximum(distance_m, distance_growth * points[:, 2] ** 2)
    for k in range(2 * max_planes):
        candidates = np.flatnonzero(searched)
        if len(planes) == max_planes or len(candidates) < min_inliers:
            break
        sample = candidates[:: max(1, len(candidates) // sample_points)]
        plane = ransac_plane(points[sample], distance_m, iterations, np.random.default_rng([seed, k]))
        if plane[3] < 0:  # the camera (origin) has signed distance d: make it positive
            plane = -plane
        signed = points @ plane[:3] + plane[3]
        inliers = searched & (np.abs(signed) <= band)
        n_inliers = np.count_nonzero(inliers)
        if n_inliers < min_inliers:
            if n_inliers < max(3, min_extent_fraction * len(points)):
                break
            span = points[inliers].max(axis=0) - points[inliers].min(axis=0)
            if np.linalg.norm(span) < min_extent_m:
                break
        others = keep & (np.abs(signed) > band)
        if np.count_nonzero(others & (signed < 0)) > max_behind_fraction * max(np.count_nonzero(others), 1):
            searched &= ~inliers
            continue
        planes.append(plane)
        keep &= signed > band
        searched &= keep
    return keep, planes


def ransac_plane(points: np.ndarray, distance_m: float, iterations: int, rng: np.random.Generator) -> np.ndarray:
    """The plane through the most points within ``distance_m``, refined by least squares on them.

    All ``iterations`` hypotheses (planes through 3 random points) are scored in one matrix product, in
    float32: a count within a centimetre does not need float64, and this is 3-4x faster than open3d's
    ``segment_plane`` loop on the segmenter's 2,000-point subsample.  Returns (4,) [a, b, c, d], unit normal.
    """
    corners = points[rng.integers(0, len(points), size=(iterations, 3))]
    normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    length = np.linalg.norm(normals, axis=1)
    normals /= np.maximum(length, 1e-12)[:, None]
    offsets = -np.einsum("ij,ij->i", normals, corners[:, 0])
    distance = points.astype(np.float32) @ normals.T.astype(np.float32)
    distance += offsets.astype(np.float32)
    np.abs(distance, out=distance)
    counts = np.count_nonzero(distance <= distance_m, axis=0)
    counts[length <= 1e-12] = -1  # three collinear (or repeated) points span no plane
    inliers = points[distance[:, int(np.argmax(counts))] <= distance_m]
    centre = inliers.mean(axis=0)
    normal = np.linalg.eigh((inliers - centre).T @ (inliers - centre))[1][:, 0]
    return np.r_[normal, -normal @ centre]


def image_normals(points: np.ndarray, pixel: np.ndarray, shape: tuple[int, int], radius_px: int,
                  max_step_m: float) -> np.ndarray:
    """Unit surface normal of every point, oriented towards the camera, from its neighbours in the image.

    points (N, 3) and their flat pixel indices into an (H, W) image.  The normal is the direction of least
    spread (PCA) of the points in the (2 ``radius_px`` + 1)^2 window around a point's pixel, leaving out
    window pixels that are not in ``points`` and those more than ``max_step_m`` in front of or behind it
    (another surface across an occlusion edge).  The depth image is organised, so the window replaces a
    3-D nearest-neighbour search: at 320x240 and 0.5-1.5 m a 5x5 window holds about the 20 nearest points
    within 1.5 cm that a k-d tree search would find.  A point with fewer than 3 such neighbours faces the
    camera.  Returns (N, 3) float64.
    """
    height, width = shape
    padded_width = width + 2 * radius_px
    v, u = np.divmod(pixel, width)
    centre = (v + radius_px) * padded_width + u + radius_px
    grid = np.zeros(((height + 2 * radius_px) * padded_width, 4), dtype=np.float32)
    grid[centre, :3] = points
    grid[centre, 3] = 1.0
    xs, ys, zs, present = grid.T
    x0, y0, z0 = (points[:, a].astype(np.float32) for a in range(3))
    sums = np.zeros((10, len(points)), dtype=np.float32)  # count, first and second moments about the point
    for dy in range(-radius_px, radius_px + 1):
        for dx in range(-radius_px, radius_px + 1):
            neighbour = centre + dy * padded_width + dx
            z = zs[neighbour] - z0
            weight = present[neighbour] * (np.abs(z) <= max_step_m)
            x, y = (xs[neighbour] - x0) * weight, (ys[neighbour] - y0) * weight
            z *= weight
            for row, value in enumerate((weight, x, y, z, x * x, x * y, x * z, y * y, y * z, z * z)):
                sums[row] += value
    count = np.maximum(sums[0], 1.0)
    mean = sums[1:4] / count
    xx, xy, xz, yy, yz, zz = (sums[4 + k] / count - mean[a] * mean[b]
                              for k, (a, b) in enumerate(((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))))
    normals = _least_spread_direction(xx, xy, xz, yy, yz, zz).astype(np.float64)
    normals[sums[0] < 3] = (0.0, 0.0, -1.0)
    normals[np.einsum("ij,ij->i", normals, points) > 0] *= -1  # the camera is at the origin
    return normals


def _least_spread_direction(xx, xy, xz, yy, yz, zz) -> np.ndarray:
    """Unit eigenvector of the smallest eigenvalue of each symmetric 3x3 matrix [[xx, xy, xz], [xy, yy, yz],
    [xz, yz, zz]] (arrays of N), in closed form: the eigenvalue by the trigonometric solution of the
    characteristic cubic, the vector as the longest cross product of two rows of (C - lambda I).  Per-matrix
    LAPACK calls would cost more than the whole normal estimate."""
    mean = (xx + yy + zz) / 3
    a, d, f = xx - mean, yy - mean, zz - mean
    off = xy * xy + xz * xz + yz * yz
    scale = np.sqrt(np.maximum((a * a + d * d + f * f + 2 * off) / 6, 1e-30))
    determinant = a * (d * f - yz * yz) - xy * (xy * f - yz * xz) + xz * (xy * yz - d * xz)
    angle = np.arccos(np.clip(determinant / (2 * scale ** 3), -1.0, 1.0)) / 3
    smallest = mean + 2 * scale * np.cos(angle + 2 * np.pi / 3)
    rows = (np.stack([xx - smallest, xy, xz], 1), np.stack([xy, yy - smallest, yz], 1),
            np.stack([xz, yz, zz - smallest], 1))
    candidates = np.stack([np.cross(rows[0], rows[1]), np.cross(rows[0], rows[2]), np.cross(rows[1], rows[2])])
    lengths = np.einsum("cni,cni->cn", candidates, candidates)
    best = np.argmax(lengths, axis=0)
    chosen = candidates[best, np.arange(len(best))]
    return chosen / np.sqrt(np.maximum(lengths[best, np.arange(len(best))], 1e-30))[:, None]


def supervoxels(points: np.ndarray, normals: np.ndarray, voxel_m: float, normal_bins: int,
                min_points: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Group points into small surface patches: voxel-grid cells split by normal direction.

    A cell of edge ``voxel_m`` that straddles a fold (an object's side and the
    table, or two touching objects) holds two groups of points with different
    normals, and one averaged normal would make the fold look flat.  So each
    cell is split by normal direction, quantised to ``normal_bins`` bins per
    axis component; a flat surface cut by a bin border just becomes two
    coplanar patches, which the convexity test joins again.  Pieces with
    fewer than ``min_points`` points are splinters of normal noise and join
    the largest piece of their cell; a cell whose largest piece is still too
    small is left out.  A patch is summarised by its centroid and mean normal.

    Returns (cell (N,) int64: index of each point's supervoxel or -1,
    centroids (M, 3), normals (M, 3) unit).
    """
    keys = np.floor(points / voxel_m).astype(np.int64)
    keys -= keys.min(axis=0)
    voxel = np.ravel_multi_index(keys.T, keys.max(axis=0) + 1)
    bins = np.minimum(((normals + 1.0) * (normal_bins / 2.0)).astype(np.int64), normal_bins - 1)
    directions = normal_bins ** 3
    piece, inverse, counts = np.unique(voxel * directions + np.ravel_multi_index(bins.T, (normal_bins,) * 3),
                                       return_inverse=True, return_counts=True)

    # Pieces are sorted by voxel; find each voxel's largest piece.
    piece_voxel = piece // directions
    order = np.lexsort((-counts, piece_voxel))
    starts = np.r_[True, piece_voxel[order][1:] != piece_voxel[order][:-1]]
    group = np.cumsum(np.r_[True, piece_voxel[1:] != piece_voxel[:-1]]) - 1
    owner = np.where(counts >= min_points, np.arange(len(piece)), order[starts][group])
    inverse = owner[inverse]
    counts = np.bincount(inverse, minlength=len(piece))
    good = counts >= min_points

    def cell_sums(values: np.ndarray) -> np.ndarray:
        return np.stack([np.bincount(inverse, weights=values[:, a], minlength=len(piece))[good]
                         for a in range(3)], axis=1)

    centroids = cell_sums(points) / counts[good, None]
    mean_normals = cell_sums(normals)
    mean_normals /= np.maximum(np.linalg.norm(mean_normals, axis=1, keepdims=True), 1e-12)
    renumber = np.full(len(piece), -1, dtype=np.int64)
    renumber[good] = np.arange(np.count_nonzero(good))
    return renumber[inverse], centroids, mean_normals


def pixel_adjacency(cells: np.ndarray, depth_m: np.ndarray, max_step_m: float) -> np.ndarray:
    """Pairs of supervoxels that touch in the image on a continuous surface.

    cells: (H, W) int, supervoxel index of each pixel or -1; depth_m: (H, W)
    metres.  Two supervoxels are neighbours when some 4-connected pixel pair
    joins them with a depth step of at most ``max_step_m``.  Using image
    adjacency rather than a 3-D radius keeps occlusion edges apart: an object
    seen just in front of another is close to it in 3-D but steps in depth.
    Returns (E, 2) int64 unique pairs (i < j).
    """
    n = int(cells.max()) + 1
    keys = []
    for a, b, za, zb in ((cells[:, :-1], cells[:, 1:], depth_m[:, :-1], depth_m[:, 1:]),
                         (cells[:-1], cells[1:], depth_m[:-1], depth_m[1:])):
        joined = (a >= 0) & (b >= 0) & (a != b) & (np.abs(za - zb) <= max_step_m)
        low, high = np.minimum(a[joined], b[joined]), np.maximum(a[joined], b[joined])
        keys.append(low.astype(np.int64) * n + high)
    return np.column_stack(np.divmod(np.unique(np.concatenate(keys)), n))


def convex_components(centroids: np.ndarray, normals: np.ndarray, pairs: np.ndarray,
                      tolerance: float) -> np.ndarray:
    """Cluster supervoxels into locally convex segments (LCCP-style).

    pairs: (E, 2) neighbouring supervoxels.  The edge between neighbours i, j
    is kept when the surface bends outwards there, i.e. each patch lies on
    or behind the other's tangent plane:
    n_i . u > -tolerance and n_j . (-u) > -tolerance with
    u = (p_i - p_j) / |p_i - p_j|.  A coplanar pair gives 0 for both, a
    convex edge two positive values and a concave fold (an object against
    the table or against another object) a clearly negative one.  Testing
    both patches, rather than their sum (n_i - n_j) . u, also cuts two
    surfaces facing each other across a contact that the camera sees along
    its depth axis, where one large positive term hides a negative one.
    Segments are the connected components of the kept edges.

    Returns (M,) int64 segment label of each supervoxel, 0..K-1.
    """
    i, j = pairs[:, 0], pairs[:, 1]
    offset = centroids[i] - centroids[j]
    offset /= np.maximum(np.linalg.norm(offset, axis=1, keepdims=True), 1e-12)
    convex = ((np.einsum("ij,ij->i", normals[i], offset) > -tolerance)
              & (np.einsum("ij,ij->i", normals[j], -offset) > -tolerance))
    graph = coo_matrix((np.ones(np.count_nonzero(convex)), (i[convex], j[convex])),
                       shape=(len(centroids), len(centroids)))
    _, labels = connected_components(graph, directed=False)
    return labels.astype(np.int64)
