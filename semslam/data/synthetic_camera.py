"""Camera paths of the synthetic scenes: smooth, closed loops (a later frame returns to the
first frame's pose, so a loop closer can fire). Poses are ``T_world_cam`` (OpenCV
camera axes) in the z-up world of the layouts."""

from __future__ import annotations

import numpy as np

from semslam.geometry import make_T

WORLD_UP = np.array([0.0, 0.0, 1.0])


def look_pose(position: np.ndarray, yaw: float, pitch: float) -> np.ndarray:
    """``T_world_cam`` of a camera at ``position`` looking along heading ``yaw`` (rad from +x
    about +z) tilted by ``pitch`` (rad, positive up), with no roll."""
    forward = np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)])
    right = np.cross(forward, WORLD_UP)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    return make_T(np.stack([right, down, forward], axis=1), position)


def orbit_path(n: int, axes=(1.0, 0.7), height: float = 1.4, overlap: float = 0.0) -> np.ndarray:
    """``(n, 4, 4)``: an ellipse about the room centre, looking outwards and 34 degrees to the
    left of the radial direction (the view sweeps 360 degrees, so every wall is seen), with
    gentle periodic height, pitch and yaw variation.

    ``overlap``: the fraction of a revolution flown again after the start is reached (the frame
    ``round((n - 1) / (1 + overlap))`` repeats the first frame's pose). A loop closer needs this
    second pass: it recognises the start only after a few keyframes inside the revisited region,
    and its correction only reaches frames tracked after that; a path that stops exactly at the
    start ends before either happens."""
    if overlap < 0:
        raise ValueError(f"overlap must be >= 0, got {overlap}")
    poses = []
    for k in range(n):
        # one revolution every (n - 1) / (1 + overlap) frames
        th = 2.0 * np.pi * (1.0 + overlap) * k / (n - 1)
        pos = np.array([axes[0] * np.cos(th), axes[1] * np.sin(th), height + 0.08 * np.sin(2 * th)])
        # looking obliquely at the walls and down at the floor: a view filled by one wall facing
        # the camera at one depth leaves rotation and sideways translation ambiguous for PnP
        yaw = th + 0.6 + 0.15 * np.sin(3 * th)
        pitch = -0.32 + 0.06 * np.sin(2 * th + 1.0)
        poses.append(look_pose(pos, yaw, pitch))
    return np.stack(poses)


def loop_return_index(n: int, overlap: float) -> int:
    """Index of the frame of ``orbit_path(n, overlap=overlap)`` whose pose repeats frame 0's."""
    return int(round((n - 1) / (1.0 + overlap)))


def corridor_loop_path(n: int, half_length: float, half_width: float, height: float = 1.4,
                       wobble: float = 0.45, wobble_period: float = 4.0) -> np.ndarray:
    """``(n, 4, 4)``: a stadium-shaped loop (along y = -half_width eastwards, a half circle, back
    along y = +half_width, a half circle), looking along the path with a periodic side-to-side
    yaw ``wobble`` (rad) so the side walls are seen too. Sampled uniformly in arc length."""
    r = half_width
    straight = 2.0 * half_length
    arc = np.pi * r
    total = 2.0 * (straight + arc)
    cycles = max(1, int(round(total / wobble_period)))
    poses = []
    for k in range(n):
        s = total * k / (n - 1)  # the last frame repeats the first view: the loop closes
        s = min(s, total - 1e-9)
        if s < straight:
            xy, heading = (-half_length + s, -r), 0.0
        elif s < straight + arc:
            a = (s - straight) / r - np.pi / 2
            xy, heading = (half_length + r * np.cos(a), r * np.sin(a)), a + np.pi / 2
        elif s < 2 * straight + arc:
            xy, heading = (half_length - (s - straight - arc), r), np.pi
        else:
            a = (s - 2 * straight - arc) / r + np.pi / 2
            xy, heading = (-half_length + r * np.cos(a), r * np.sin(a)), a + np.pi / 2
        ph = 2.0 * np.pi * s / total
        yaw = heading + wobble * np.sin(cycles * ph)
        pitch = -0.15 + 0.05 * np.sin(3 * ph)
        pos = np.array([xy[0], xy[1], height + 0.08 * np.sin(2 * ph)])
        poses.append(look_pose(pos, yaw, pitch))
    return np.stack(poses)


def path_length(poses: np.ndarray) -> float:
    """Length (m) of the polyline through the camera centres of ``poses: (N, 4, 4)``."""
    c = poses[:, :3, 3]
    return float(np.linalg.norm(np.diff(c, axis=0), axis=1).sum())
