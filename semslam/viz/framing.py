"""Where the 3D view looks from, and which way is up, from the first frame with a pose and depth.

Two pure functions, no rerun:

- ``estimate_up``: the world's up from the first frame's depth. The normal of the largest plane
  whose normal is within ``max_angle_deg`` of the camera's up (-y of its OpenCV axes), found by
  RANSAC on the back-projected points whose local surface normal already leans that way: the floor
  (or, without one in view, a large table top, which is parallel to it). Without such a plane the
  camera's -y is the answer. A world whose axes are already level (a dataset's reference poses)
  keeps its exact axis when the plane is within ``snap_deg`` of it.
- ``initial_eye``: an orbit eye behind and above the first camera, looking at the middle of what
  that camera sees, far enough that all of it fits in the view: the scene, not the subspace boxes
  (several metres larger than a room), which rerun's default eye frames.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np

from semslam.geometry import Intrinsics
from semslam.geometry.camera import backproject_depth

#: rerun's 3D view: vertical field of view of its eye (re_view_spatial's default, 55 degrees)
VIEW_FOV_Y_DEG = 55.0


@dataclass(frozen=True)
class UpEstimate:
    """``up: (3,)`` unit vector in the world frame; ``floor``: the plane found as ``(normal, d)``
    with ``normal . p = d`` for its points (world frame), None when ``up`` is the camera's -y;
    ``inliers``: the plane's share of the frame's valid depth pixels."""

    up: np.ndarray
    floor: Optional[Tuple[np.ndarray, float]] = None
    inliers: float = 0.0

    @property
    def found(self) -> bool:
        return self.floor is not None


@dataclass(frozen=True)
class Eye:
    """An orbit eye in the world frame: ``position``, ``look_target``, ``eye_up`` (each ``(3,)``)."""

    position: np.ndarray
    look_target: np.ndarray
    eye_up: np.ndarray


def _unit(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, np.float64)
    n = np.linalg.norm(v)
    return v / n if n > 0 else v


def _intrinsics_of(shape: Tuple[int, ...], intrinsics: Intrinsics) -> Intrinsics:
    """``intrinsics`` scaled to an image of ``shape: (H, W, ...)`` (each axis on its own)."""
    h, w = shape[:2]
    if (w, h) == (intrinsics.width, intrinsics.height):
        return intrinsics
    sx, sy = w / intrinsics.width, h / intrinsics.height
    return Intrinsics(fx=intrinsics.fx * sx, fy=intrinsics.fy * sy, cx=(intrinsics.cx + 0.5) * sx - 0.5,
                      cy=(intrinsics.cy + 0.5) * sy - 0.5, width=w, height=h)


def _surface_normals(points: np.ndarray, valid: np.ndarray, step: int) -> Tuple[np.ndarray, np.ndarray]:
    """Per-pixel normals ``(H, W, 3)`` of camera-frame ``points: (H, W, 3)`` from central
    differences ``step`` pixels apart, facing the camera; and where they are defined (all four
    neighbours valid, no depth jump across them)."""
    h, w = valid.shape
    n = np.zeros_like(points)
    ok = np.zeros_like(valid)
    if h <= 2 * step or w <= 2 * step:
        return n, ok
    c = (slice(step, h - step), slice(step, w - step))
    dx = points[step:h - step, 2 * step:] - points[step:h - step, :w - 2 * step]
    dy = points[2 * step:, step:w - step] - points[:h - 2 * step, step:w - step]
    cross = -np.cross(dx, dy)  # u right x v down points away from the camera: flip to face it
    norm = np.linalg.norm(cross, axis=-1)
    z = points[c][..., 2]
    neighbours = (valid[step:h - step, 2 * step:] & valid[step:h - step, :w - 2 * step]
                  & valid[2 * step:, step:w - step] & valid[:h - 2 * step, step:w - step] & valid[c])
    # a jump of more than a tenth of the depth across the stencil is an occlusion edge, not a surface
    smooth = (np.abs(dx[..., 2]) < 0.1 * z * step) & (np.abs(dy[..., 2]) < 0.1 * z * step)
    good = neighbours & smooth & (norm > 0)
    n[c] = np.where(good[..., None], cross / np.maximum(norm, 1e-12)[..., None], 0.0)
    ok[c] = good
    return n, ok


def estimate_up(depth: Optional[np.ndarray], intrinsics: Intrinsics, T_world_cam: np.ndarray, *,
                max_angle_deg: float = 35.0, inlier_m: float = 0.03, min_share: float = 0.05,
                snap_deg: float = 3.0, iterations: int = 200, max_points: int = 6000, seed: int = 0) -> UpEstimate:
    """The world's up from one frame: ``depth: (H, W)`` metres (0 invalid; its size gives the
    intrinsics' scale), ``T_world_cam: (4, 4)``. The largest plane (RANSAC: inliers within
    ``inlier_m`` plus 1 % of their depth) whose camera-facing normal is within ``max_angle_deg`` of
    the camera's -y and which holds at least ``min_share`` of the valid pixels; its normal, refitted
    on its inliers, is up (snapped to a world axis within ``snap_deg``). Otherwise -y of the camera
    (``UpEstimate.found`` False)."""
    T = np.asarray(T_world_cam, np.float64)
    R = T[:3, :3]
    fallback = UpEstimate(up=_unit(-R[:, 1]))
    if depth is None:
        return fallback
    d = np.nan_to_num(np.asarray(depth, np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    intr = _intrinsics_of(d.shape, intrinsics)
    s = max(1, int(np.sqrt(d.size / 40000)))  # about 40k pixels are plenty for a plane (and take ~0.1 s)
    if s > 1:  # pixel u' of the strided image is pixel s * u' of the full one
        d = d[::s, ::s]
        intr = Intrinsics(fx=intr.fx / s, fy=intr.fy / s, cx=intr.cx / s, cy=intr.cy / s, width=d.shape[1],
                          height=d.shape[0])
    h, w = d.shape[:2]
    valid = d > 0
    n_valid = int(valid.sum())
    if n_valid < 30:
        return fallback
    points = backproject_depth(d, intr)
    normals, ok = _surface_normals(points, valid, step=max(1, min(h, w) // 120))
    cos_max = np.cos(np.radians(max_angle_deg))
    cam_up = np.array([0.0, -1.0, 0.0])
    cand = ok & (normals @ cam_up >= cos_max)
    P = points[cand]
    if len(P) < max(30, min_share * n_valid):
        return fallback
    rng = np.random.default_rng(seed)
    if len(P) > max_points:
        P = P[rng.choice(len(P), max_points, replace=False)]
    tol = inlier_m + 0.01 * P[:, 2]
    best_n, best_d, best_count = None, 0.0, 0
    for _ in range(iterations):
        a, b, c = P[rng.choice(len(P), 3, replace=False)]
        n = np.cross(b - a, c - a)
        norm = np.linalg.norm(n)
        if norm < 1e-9:
            continue
        n /= norm
        if n @ a > 0:  # face the camera (at the origin)
            n = -n
        if n @ cam_up < cos_max:
            continue
        count = int(np.count_nonzero(np.abs(P @ n - n @ a) < tol))
        if count > best_count:
            best_n, best_d, best_count = n, float(n @ a), count
    if best_n is None:
        return fallback
    # refit on the inliers among all valid points (least squares: the smallest singular vector)
    allp = points[valid]
    inl = allp[np.abs(allp @ best_n - best_d) < inlier_m + 0.01 * allp[:, 2]]
    share = len(inl) / n_valid
    if share < min_share or len(inl) < 3:
        return fallback
    centre = inl.mean(0)
    n = np.linalg.svd(inl - centre, full_matrices=False)[2][-1]
    if n @ centre > 0:
        n = -n
    if n @ cam_up < cos_max:
        return fallback
    up = _unit(R @ n)
    axis = int(np.argmax(np.abs(up)))
    if abs(up[axis]) >= np.cos(np.radians(snap_deg)):
        up = np.eye(3)[axis] * np.sign(up[axis])
    p0 = R @ centre + T[:3, 3]
    return UpEstimate(up=up, floor=(up, float(up @ p0)), inliers=float(share))


def initial_eye(T_world_cam: np.ndarray, up: np.ndarray, depth: Optional[np.ndarray] = None,
                intrinsics: Optional[Intrinsics] = None, *, elevation_deg: float = 35.0, margin: float = 2.0,
                fov_y_deg: float = VIEW_FOV_Y_DEG, default_range_m: float = 2.0) -> Eye:
    """An orbit eye that frames what the first camera sees: the look target is the middle of the
    box (5th to 95th percentile per axis) around the back-projected ``depth`` and the camera; the
    eye is behind the camera (its forward direction made level) and ``elevation_deg`` above the
    target, at the distance where a sphere around that box, grown by ``margin``, fills rerun's
    field of view (twice the first view: the camera goes on through the room, and a recording is
    mostly watched at its end). Without depth (or with none valid) the camera's view
    ``default_range_m`` ahead stands in for it. ``up: (3,)`` is the world's up (``estimate_up``), the eye's up."""
    T = np.asarray(T_world_cam, np.float64)
    R, c = T[:3, :3], T[:3, 3]
    up = _unit(up)
    forward = R[:, 2]
    pts = np.zeros((0, 3))
    if depth is not None and intrinsics is not None:
        d = np.nan_to_num(np.asarray(depth, np.float64), nan=0.0, posinf=0.0, neginf=0.0)
        h, w = d.shape[:2]
        s = max(1, int(np.sqrt(h * w / 20000)))  # about 20k pixels are plenty for a box
        cam = backproject_depth(d, _intrinsics_of(d.shape, intrinsics))[::s, ::s]
        cam = cam[d[::s, ::s] > 0]
        pts = cam @ R.T + c
    if len(pts) < 10:
        pts = c + np.outer(np.linspace(0.0, default_range_m, 5), forward)
    lo, hi = np.percentile(pts, 5, axis=0), np.percentile(pts, 95, axis=0)
    lo, hi = np.minimum(lo, c), np.maximum(hi, c)
    target = 0.5 * (lo + hi)
    radius = max(0.5 * float(np.linalg.norm(hi - lo)), 0.5) * margin
    distance = radius / np.sin(np.radians(fov_y_deg) / 2)
    level = forward - (forward @ up) * up
    if np.linalg.norm(level) < 1e-3:  # looking straight up or down: the image's up is "ahead"
        level = -R[:, 1] - (-R[:, 1] @ up) * up
    level = _unit(level)
    el = np.radians(elevation_deg)
    position = target + distance * (np.cos(el) * -level + np.sin(el) * up)
    return Eye(position=position, look_target=target, eye_up=up)
