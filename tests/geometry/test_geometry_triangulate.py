"""Sparse surface points from posed RGB images (``semslam.geometry.triangulate``), on views of a
textured wall rendered exactly at known poses."""

import cv2
import numpy as np
import pytest

from semslam.geometry import Intrinsics, invert_T, look_at, transform_points
from semslam.geometry.camera import pixel_grid
from semslam.geometry.triangulate import TriangulationConfig, fundamental, keyframe_points, triangulate_pair

INTR = Intrinsics(300.0, 300.0, 159.5, 119.5, 320, 240)
WALL_Z = 2.0  # the wall is the plane z = 2 (world), textured over [-2, 2]^2


def wall_texture(px_per_m=200, seed=0):
    """A random blob texture (corners for ORB at every scale), ``(800, 800, 3) uint8`` over 4 x 4 m."""
    rng = np.random.default_rng(seed)
    n = 4 * px_per_m
    tex = np.full((n, n, 3), 128, np.uint8)
    for _ in range(1500):
        c = tuple(int(v) for v in rng.integers(0, n, 2))
        cv2.circle(tex, c, int(rng.integers(3, 18)), tuple(int(v) for v in rng.integers(0, 255, 3)), -1)
    return tex


def render_wall(T_world_cam, tex, px_per_m=200):
    """``(rgb (H, W, 3) uint8, depth (H, W) float32)`` of the wall seen from ``T_world_cam``."""
    u, v = pixel_grid(INTR.width, INTR.height)
    d_cam = np.stack([(u - INTR.cx) / INTR.fx, (v - INTR.cy) / INTR.fy, np.ones_like(u, dtype=np.float64)], -1)
    R, c = T_world_cam[:3, :3], T_world_cam[:3, 3]
    d = d_cam.reshape(-1, 3) @ R.T
    s = (WALL_Z - c[2]) / d[:, 2]
    X = c + s[:, None] * d
    mx = ((X[:, 0] + 2.0) * px_per_m).reshape(INTR.height, INTR.width).astype(np.float32)
    my = ((X[:, 1] + 2.0) * px_per_m).reshape(INTR.height, INTR.width).astype(np.float32)
    rgb = cv2.remap(tex, mx, my, cv2.INTER_LINEAR)
    z = (s * d_cam.reshape(-1, 3)[:, 2]).reshape(INTR.height, INTR.width).astype(np.float32)
    return rgb, z


def views(n=4, step=0.12):
    """``n`` cameras 2 m from the wall, ``step`` m apart sideways, all looking at it."""
    return [look_at(np.array([-0.2 + step * i, 0.05 * i, 0.0]), np.array([0.0, 0.0, WALL_Z])) for i in range(n)]


def test_fundamental_matrix_of_known_poses_holds_for_a_projected_point():
    Ta, Tb = views(2)
    X = np.array([[0.3, -0.2, WALL_Z], [-0.5, 0.4, 1.5]])
    F = fundamental(INTR.K, Ta, Tb)
    for T in (Ta, Tb):
        assert np.all(transform_points(invert_T(T), X)[:, 2] > 0)

    def pix(T):
        p = (INTR.K @ transform_points(invert_T(T), X).T).T
        return np.c_[p[:, :2] / p[:, 2:], np.ones(len(X))]

    assert np.abs(np.einsum("ni,ij,nj->n", pix(Tb), F, pix(Ta))).max() < 1e-9


def test_points_of_posed_views_lie_on_the_wall_in_each_views_frame():
    tex = wall_texture()
    poses = views(4)
    images = [render_wall(T, tex)[0] for T in poses]
    pts = keyframe_points(images, np.stack(poses), INTR, TriangulationConfig(neighbours=3))
    assert len(pts) == 4
    for T, p in zip(poses, pts):
        assert p.dtype == np.float32 and p.shape[1] == 3 and len(p) >= 30, len(p)
        assert np.all(p[:, 2] > 0)  # in front of the camera, in its own frame
        z_world = transform_points(T, p.astype(np.float64))[:, 2]
        err = np.abs(z_world - WALL_Z)
        # 2 m away at 300 px focal, 6 degrees or more of parallax: about 1 % of the depth, 3 % at the 90th
        assert np.median(err) < 0.02 and np.percentile(err, 90) < 0.06, (np.median(err), np.percentile(err, 90))


def test_a_wrong_pose_leaves_almost_no_point_and_no_parallax_none():
    """Matches between views whose poses are wrong fail the epipolar test; a pair without baseline
    (or below the parallax) gives nothing."""
    tex = wall_texture()
    Ta, Tb = views(2, step=0.3)
    (ia, _), (ib, _) = render_wall(Ta, tex), render_wall(Tb, tex)
    from semslam.geometry.triangulate import orb_features

    cfg = TriangulationConfig(min_parallax_deg=3.0)
    fa, fb = orb_features(ia, 2000), orb_features(ib, 2000)
    good = triangulate_pair(*fa, *fb, INTR, Ta, Tb, cfg)
    wrong = Tb.copy()
    wrong[:3, 3] += np.array([0.0, 0.15, 0.0])  # the second camera said 15 cm higher than it was
    bad = triangulate_pair(*fa, *fb, INTR, Ta, wrong, cfg)
    assert len(good) >= 50 and len(bad) < 0.1 * len(good), (len(good), len(bad))
    assert len(triangulate_pair(*fa, *fa, INTR, Ta, Ta, cfg)) == 0
    assert len(triangulate_pair(*fa, *fb, INTR, Ta, Tb, TriangulationConfig(min_parallax_deg=30.0))) == 0


def test_views_without_features_get_empty_point_sets():
    blank = np.full((INTR.height, INTR.width, 3), 90, np.uint8)
    pts = keyframe_points([blank, blank], np.stack(views(2)), INTR)
    assert [p.shape for p in pts] == [(0, 3), (0, 3)]
    with pytest.raises(ValueError, match="2 images but 1 poses"):
        keyframe_points([blank, blank], np.stack(views(1)), INTR)
