"""Subspace grid helpers and frustum assignment on hand-made frusta."""

from __future__ import annotations

import numpy as np
import pytest

from semslam.geometry import Intrinsics, is_rigid, make_T
from semslam.keyframes.frustum import frustum_subspaces, ray_endpoints_cam, ray_samples_cam
from semslam.keyframes.subspace import (
    clip_to_subspace,
    key_id,
    parse_key_id,
    subspace_bounds,
    subspace_center,
    subspace_keys,
)

# a narrow camera (half field of view ~ 11 degrees): at 7 m it spans +-1.4 m sideways
NARROW = Intrinsics(fx=20.0, fy=20.0, cx=3.5, cy=2.5, width=8, height=6)
# camera z (forward) = world +x, camera y (down) = world -z
R_LOOK_X = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def _depth(value: float) -> np.ndarray:
    return np.full((NARROW.height, NARROW.width), value, np.float32)


def test_key_ids_centres_and_bounds():
    assert key_id((1, 0, 0)) == "1_0_0" and key_id((-1, 0, 2)) == "-1_0_2"
    assert parse_key_id("-1_0_2") == (-1, 0, 2)
    with pytest.raises(ValueError):
        parse_key_id("1_0")
    np.testing.assert_allclose(subspace_center((0, 0, 0), 5.0), [2.5, 2.5, 2.5])
    np.testing.assert_allclose(subspace_center((-1, 0, 2), 5.0), [-2.5, 2.5, 12.5])
    lo, hi = subspace_bounds((1, -1, 0), 5.0, margin=0.5)
    np.testing.assert_allclose(lo, [4.5, -5.5, -0.5])
    np.testing.assert_allclose(hi, [10.5, 0.5, 5.5])


def test_clip_partitions_space():
    pts = np.array([[0.0, 0.0, 0.0], [4.999, 1, 1], [5.0, 1, 1], [-0.01, 1, 1], [5.15, 1, 1]])
    np.testing.assert_array_equal(clip_to_subspace(pts, (0, 0, 0), 5.0), [True, True, False, False, False])
    np.testing.assert_array_equal(clip_to_subspace(pts, (1, 0, 0), 5.0), [False, False, True, False, True])
    np.testing.assert_array_equal(clip_to_subspace(pts, (0, 0, 0), 5.0, margin=0.1),
                                  [True, True, True, True, False])
    rng = np.random.default_rng(0)
    p = rng.uniform(-10, 10, (500, 3))
    inside = sum(clip_to_subspace(p, (i, j, k), 5.0).astype(int)
                 for i in range(-2, 2) for j in range(-2, 2) for k in range(-2, 2))
    assert np.all(inside == 1)


def test_subspace_keys_with_margin():
    assert subspace_keys(np.array([[1.0, 1.0, 1.0], [6.0, 1.0, 1.0]]), 5.0) == {(0, 0, 0), (1, 0, 0)}
    assert subspace_keys(np.array([[4.95, 1.0, 1.0]]), 5.0) == {(0, 0, 0)}
    assert subspace_keys(np.array([[4.95, 1.0, 1.0]]), 5.0, margin=0.1) == {(0, 0, 0), (1, 0, 0)}
    assert subspace_keys(np.array([[4.95, -0.05, 1.0]]), 5.0, margin=0.1) == {
        (0, 0, 0), (1, 0, 0), (0, -1, 0), (1, -1, 0)}
    assert subspace_keys(np.zeros((0, 3)), 5.0) == set()


def test_camera_along_x_with_7m_depth_touches_two_cubes():
    T = make_T(R_LOOK_X, [2.5, 2.5, 2.5])
    assert is_rigid(T)
    keys = frustum_subspaces(_depth(7.0), T, NARROW, size=5.0, near=0.1, far=4.0, stride=1)
    assert keys == {(0, 0, 0), (1, 0, 0)}
    # shorter depth stays in the home cube; 7.4 m (x = 9.9) stays short of (2, 0, 0), 8 m reaches it
    assert frustum_subspaces(_depth(2.0), T, NARROW, size=5.0, near=0.1, far=4.0, stride=1) == {(0, 0, 0)}
    assert frustum_subspaces(_depth(7.4), T, NARROW, size=5.0, near=0.1, far=4.0, stride=2) == {(0, 0, 0), (1, 0, 0)}
    assert (2, 0, 0) in frustum_subspaces(_depth(8.0), T, NARROW, size=5.0, near=0.1, far=4.0, stride=2)


def test_moving_the_pose_moves_the_assignment():
    T = make_T(R_LOOK_X, [2.5 - 10.0, 2.5, 2.5 + 5.0])
    assert frustum_subspaces(_depth(7.0), T, NARROW, size=5.0, near=0.1, far=4.0, stride=1) == {(-2, 0, 1), (-1, 0, 1)}
    # turn to look along -x: now the cube behind
    R_back = np.array([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    T2 = make_T(R_back, [2.5, 2.5, 2.5])
    assert is_rigid(T2)
    assert frustum_subspaces(_depth(7.0), T2, NARROW, size=5.0, near=0.1, far=4.0, stride=1) == {(0, 0, 0), (-1, 0, 0)}


def test_depthless_frustum_uses_near_far():
    T = make_T(R_LOOK_X, [2.5, 2.5, 2.5])
    assert frustum_subspaces(None, T, NARROW, size=5.0, near=0.1, far=2.0, stride=3) == {(0, 0, 0)}
    assert frustum_subspaces(None, T, NARROW, size=5.0, near=0.1, far=6.0, stride=3) == {(0, 0, 0), (1, 0, 0)}
    # all-invalid depth is the same as no depth
    assert frustum_subspaces(_depth(0.0), T, NARROW, size=5.0, near=0.1, far=6.0, stride=3) == {(0, 0, 0), (1, 0, 0)}
    # a wide camera's corner rays reach the side cubes
    wide = Intrinsics(fx=2.0, fy=2.0, cx=3.5, cy=2.5, width=8, height=6)
    keys = frustum_subspaces(None, T, wide, size=5.0, near=0.1, far=4.0, stride=100)
    assert {(1, 1, 1), (1, -1, 1), (1, 1, -1), (1, -1, -1)} <= keys  # the 4 corner rays end there


def test_ray_sampling():
    ends = ray_endpoints_cam(_depth(3.0), NARROW, far=4.0, stride=3)
    assert ends.shape == (3 * 4, 3) and ends.dtype == np.float32  # rows 0,3,5 x cols 0,3,6,7
    np.testing.assert_allclose(ends[:, 2], 3.0)
    d = _depth(3.0)
    d[0, 0] = np.nan
    d[3, 3] = 0.0
    assert len(ray_endpoints_cam(d, NARROW, far=4.0, stride=3)) == 10
    s = ray_samples_cam(np.array([[0.0, 0.0, 2.0]]), near=0.5, step=0.25)
    assert s[:, 2].min() == pytest.approx(0.5) and s[:, 2].max() == pytest.approx(2.0)
    assert np.diff(np.sort(s[:, 2])).max() <= 0.25 + 1e-9
    with pytest.raises(ValueError):
        ray_endpoints_cam(np.ones((3, 3), np.float32), NARROW, far=4.0, stride=1)
