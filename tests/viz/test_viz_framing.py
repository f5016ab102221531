"""The 3D view's eye and the world's up from the first frame: a floor seen by a pitched camera."""

from __future__ import annotations

import numpy as np
import pytest

from semslam.geometry import Intrinsics, make_T
from semslam.geometry.camera import backproject_depth
from semslam.viz.framing import VIEW_FOV_Y_DEG, estimate_up, initial_eye

INTR = Intrinsics(fx=160.0, fy=160.0, cx=159.5, cy=119.5, width=320, height=240)
Z_UP = np.array([0.0, 0.0, 1.0])


def _camera(pitch_deg: float, yaw_deg: float = 0.0, height: float = 1.4) -> np.ndarray:
    """T_world_cam of an OpenCV camera in a z-up world, ``height`` above the floor (z = 0), looking
    along +x turned by ``yaw_deg`` about z and pitched down by ``pitch_deg``."""
    p, y = np.radians(pitch_deg), np.radians(yaw_deg)
    fwd = np.array([np.cos(p) * np.cos(y), np.cos(p) * np.sin(y), -np.sin(p)])
    right = np.array([np.sin(y), -np.cos(y), 0.0])
    down = np.cross(fwd, right)
    return make_T(np.stack([right, down, fwd], axis=1), [0.0, 0.0, height])


def _render(T_world_cam: np.ndarray, planes, intr: Intrinsics = INTR) -> np.ndarray:
    """Depth of the nearest of ``planes`` (``(normal, d)``: ``normal . p = d``, world frame) along each pixel's ray."""
    rays = backproject_depth(np.ones((intr.height, intr.width)), intr).reshape(-1, 3)  # z = 1
    R, c = T_world_cam[:3, :3], T_world_cam[:3, 3]
    dirs = rays @ R.T
    depth = np.full(len(rays), np.inf)
    for n, d in planes:
        n = np.asarray(n, float)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (d - n @ c) / (dirs @ n)
        depth = np.where((t > 0.05) & (t < depth), t, depth)
    depth[~np.isfinite(depth) | (depth > 8.0)] = 0.0
    return depth.reshape(intr.height, intr.width).astype(np.float32)


FLOOR = (Z_UP, 0.0)
WALL = ([1.0, 0.0, 0.0], 3.5)  # a wall 3.5 m ahead
CEILING = (Z_UP, 2.6)


def _angle_deg(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))))


@pytest.mark.parametrize("pitch", [10.0, 25.0, 30.0])
def test_up_from_the_floor_of_a_pitched_camera_in_its_own_frame(pitch):
    """ORB-SLAM3's world is its first camera's frame: up is not the camera's -y but the floor's normal."""
    T_dataset = _camera(pitch, yaw_deg=20.0)
    depth = _render(T_dataset, [FLOOR, WALL, CEILING])
    rng = np.random.default_rng(0)
    noisy = np.where(depth > 0, depth * (1 + 0.003 * rng.standard_normal(depth.shape)), 0).astype(np.float32)
    est = estimate_up(noisy, INTR, np.eye(4))  # the world is the camera's frame
    true_up = T_dataset[:3, :3].T @ Z_UP  # z-up in camera coordinates
    assert est.found
    assert _angle_deg(est.up, true_up) < 1.0, (est.up, true_up)
    assert _angle_deg(est.up, [0.0, -1.0, 0.0]) == pytest.approx(pitch, abs=1.0)  # -y would be off by the pitch
    normal, d = est.floor
    assert d == pytest.approx(-1.4, abs=0.03)  # the floor 1.4 m below the camera
    assert est.inliers > 0.2


def test_up_in_a_level_world_is_its_axis():
    T = _camera(25.0, yaw_deg=-40.0)
    est = estimate_up(_render(T, [FLOOR, WALL]), INTR, T)
    assert est.found and list(est.up) == [0.0, 0.0, 1.0]  # snapped: the dataset's axis itself
    assert est.floor[1] == pytest.approx(0.0, abs=0.02)


def test_no_floor_in_view_falls_back_to_the_cameras_up():
    T = _camera(0.0, height=1.4)
    wall_only = _render(T, [WALL])  # level camera facing a wall: no plane near up
    est = estimate_up(wall_only, INTR, T)
    assert not est.found and est.floor is None
    np.testing.assert_allclose(est.up, -T[:3, 1])
    up_cam = _camera(-40.0)  # looking up at the ceiling: its camera-facing normal points down
    est = estimate_up(_render(up_cam, [CEILING]), INTR, up_cam)
    assert not est.found
    assert not estimate_up(None, INTR, T).found
    steep = _camera(60.0)  # the floor beyond 35 degrees of the camera's up
    assert not estimate_up(_render(steep, [FLOOR]), INTR, steep).found


def test_up_on_a_smaller_image_than_the_intrinsics():
    T = _camera(20.0)
    half = INTR.scaled(0.5)
    est = estimate_up(_render(T, [FLOOR, WALL], half), INTR, np.eye(4))  # full-size intrinsics, half-size depth
    assert est.found and _angle_deg(est.up, T[:3, :3].T @ Z_UP) < 1.0
    big = INTR.scaled(2.0)  # 640x480: strided before the search
    est = estimate_up(_render(T, [FLOOR, WALL], big), big, np.eye(4))
    assert est.found and _angle_deg(est.up, T[:3, :3].T @ Z_UP) < 1.0
    assert est.floor[1] == pytest.approx(-1.4, abs=0.03)


def _in_view(eye, points: np.ndarray, fov_deg: float) -> np.ndarray:
    axis = eye.look_target - eye.position
    rel = points - eye.position
    cos = rel @ axis / np.linalg.norm(rel, axis=1) / np.linalg.norm(axis)
    return cos >= np.cos(np.radians(fov_deg / 2))


def test_eye_frames_what_the_first_camera_sees_from_behind_and_above():
    T = _camera(25.0, yaw_deg=30.0)
    depth = _render(T, [FLOOR, WALL])
    eye = initial_eye(T, Z_UP, depth, INTR)
    pts = backproject_depth(depth, INTR)[depth > 0] @ T[:3, :3].T + T[:3, 3]
    # everything the camera sees, and the camera, is inside the eye's field of view
    assert _in_view(eye, np.vstack([pts, T[:3, 3]]), VIEW_FOV_Y_DEG).mean() > 0.97
    cam = T[:3, 3]
    level_fwd = T[:3, 2] - (T[:3, 2] @ Z_UP) * Z_UP
    assert (eye.position - cam) @ level_fwd < 0  # behind the camera
    assert (eye.position - eye.look_target) @ Z_UP > 0  # above what it looks at
    np.testing.assert_allclose(eye.eye_up, Z_UP)
    # close to the scene: a box twice its size around it does not fit (rerun's default eye frames
    # the subspace boxes, metres larger than a room)
    extent = np.linalg.norm(np.percentile(pts, 95, 0) - np.percentile(pts, 5, 0))
    assert np.linalg.norm(eye.position - eye.look_target) < 2.5 * extent
    box = eye.look_target + extent * np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    assert not _in_view(eye, box, VIEW_FOV_Y_DEG).all()


def test_eye_without_depth_looks_ahead_of_the_camera():
    T = _camera(10.0)
    eye = initial_eye(T, Z_UP)
    ahead = T[:3, 3] + 2.0 * T[:3, 2]
    assert _in_view(eye, np.array([T[:3, 3], ahead]), VIEW_FOV_Y_DEG).all()
    down = _camera(90.0)  # looking straight down: still an eye above, not a degenerate one
    eye = initial_eye(down, Z_UP, _render(down, [FLOOR]), INTR)
    assert np.all(np.isfinite(eye.position)) and (eye.position - eye.look_target) @ Z_UP > 0
