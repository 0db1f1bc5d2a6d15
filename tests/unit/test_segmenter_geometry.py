"""Tests of the segmenter's own plane search and normal estimate (services.segmenter.geometry): planes and
normals known in closed form, and the eigenvector solver against LAPACK."""
import numpy as np

from common.types import Intrinsics
from services.segmenter.geometry import _least_spread_direction, back_project, image_normals, ransac_plane

INTRINSICS = Intrinsics(fx=250.0, fy=250.0, cx=79.5, cy=59.5, width=160, height=120)


def depth_of_plane(normal: np.ndarray, offset: float) -> np.ndarray:
    """(H, W) depth (m) of the plane normal . p + offset = 0 seen through INTRINSICS."""
    v, u = np.mgrid[0:INTRINSICS.height, 0:INTRINSICS.width]
    ray = np.stack([(u - INTRINSICS.cx) / INTRINSICS.fx, (v - INTRINSICS.cy) / INTRINSICS.fy, np.ones(u.shape)], -1)
    return (-offset / (ray @ normal)).astype(np.float32)


def normals_of(depth_m: np.ndarray, radius_px: int = 2, max_step_m: float = 0.015):
    points, pixel = back_project(depth_m, depth_m > 0, INTRINSICS)
    return points, pixel, image_normals(points, pixel, depth_m.shape, radius_px, max_step_m)


def test_least_spread_direction_matches_lapack_on_random_symmetric_matrices():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(500, 3, 3))
    c = a @ a.transpose(0, 2, 1)  # symmetric, positive semi-definite like a covariance
    mine = _least_spread_direction(c[:, 0, 0], c[:, 0, 1], c[:, 0, 2], c[:, 1, 1], c[:, 1, 2], c[:, 2, 2])
    lapack = np.linalg.eigh(c)[1][:, :, 0]
    np.testing.assert_allclose(np.abs(np.einsum("ij,ij->i", mine, lapack)), 1.0, atol=1e-6)


def test_normals_of_a_tilted_plane_are_its_normal_facing_the_camera():
    normal = np.array([0.0, -0.6, -0.8])  # a table seen from above, facing the camera (at the origin)
    _, _, normals = normals_of(depth_of_plane(normal, 0.8))
    np.testing.assert_allclose(normals, np.broadcast_to(normal, normals.shape), atol=1e-3)


def test_normals_of_a_sphere_point_from_its_centre():
    centre, radius = np.array([0.0, 0.0, 1.0]), 0.2
    v, u = np.mgrid[0:INTRINSICS.height, 0:INTRINSICS.width]
    ray = np.stack([(u - INTRINSICS.cx) / INTRINSICS.fx, (v - INTRINSICS.cy) / INTRINSICS.fy, np.ones(u.shape)], -1)
    ray /= np.linalg.norm(ray, axis=-1, keepdims=True)
    along = ray @ centre  # nearest root of |t ray - centre| = radius
    disc = along ** 2 - (centre @ centre - radius ** 2)
    hit = disc > 0
    depth = np.where(hit, (along - np.sqrt(np.where(hit, disc, 0))) * ray[..., 2], 0).astype(np.float32)
    points, _, normals = normals_of(depth)
    truth = (points - centre) / radius
    facing = truth[:, 2] < -0.5  # away from the silhouette, where a 5x5 window sees a steep, thin surface
    cosine = np.einsum("ij,ij->i", normals[facing], truth[facing])
    assert np.percentile(cosine, 5) > 0.999


def test_normals_at_an_occlusion_edge_ignore_the_surface_behind():
    # A wall facing the camera at 1.0 m; its left half hidden by a board at 0.6 m tilted about the vertical axis.
    wall = depth_of_plane(np.array([0.0, 0.0, -1.0]), 1.0)
    board_normal = np.array([-0.5, 0.0, -np.sqrt(0.75)])
    board = depth_of_plane(board_normal, 0.6)
    front = np.zeros(wall.shape, bool)
    front[:, :70] = True
    depth = np.where(front, board, wall)
    points, pixel, normals = normals_of(depth)
    on_board = front.ravel()[pixel]
    np.testing.assert_allclose(normals[on_board], np.broadcast_to(board_normal, (on_board.sum(), 3)), atol=1e-3)
    np.testing.assert_allclose(normals[~on_board], np.broadcast_to([0.0, 0.0, -1.0], ((~on_board).sum(), 3)),
                               atol=1e-3)


def test_a_point_without_neighbours_faces_the_camera():
    depth = np.zeros((INTRINSICS.height, INTRINSICS.width), np.float32)
    depth[60, 80] = 1.0
    depth[60, 90] = 1.0  # outside the other's 5x5 window
    _, _, normals = normals_of(depth)
    np.testing.assert_array_equal(normals, [[0.0, 0.0, -1.0]] * 2)


def test_ransac_finds_the_plane_among_outliers_and_repeats_with_its_seed():
    rng = np.random.default_rng(3)
    x, z = rng.uniform(-1, 1, 1500), rng.uniform(1, 2, 1500)
    table = np.column_stack([x, 0.5 + 0.1 * z + rng.uniform(-0.003, 0.003, x.size), z])  # y = 0.5 + 0.1 z
    clutter = rng.uniform([-1, -0.5, 1], [1, 0.4, 2], (800, 3))
    points = np.vstack([table, clutter])
    plane = ransac_plane(points, 0.01, 200, np.random.default_rng(0))
    truth = np.array([0.0, 1.0, -0.1, -0.5]) / np.linalg.norm([0.0, 1.0, -0.1])
    np.testing.assert_allclose(plane * np.sign(plane[:3] @ truth[:3]), truth, atol=2e-3)
    np.testing.assert_array_equal(plane, ransac_plane(points, 0.01, 200, np.random.default_rng(0)))
