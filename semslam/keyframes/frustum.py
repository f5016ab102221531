"""Which subspaces a keyframe's frustum touches.

A keyframe's frustum is the set of its (subsampled) camera rays, each from the ``near`` plane to
its measured depth: the observed surface and the free space in front of it, which is what a
subspace network trains on. A keyframe without any valid depth uses the near/far frustum instead:
rays through a pixel grid (image corners included) from ``near`` to ``far``.

Assignment samples points along every ray at most ``size / 8`` apart, so a ray that clips a cube
over less than that may miss it; such a cube sees almost nothing of the keyframe anyway.
"""

from __future__ import annotations

from typing import Optional, Set

import numpy as np

from semslam.geometry import Intrinsics, transform_points
from semslam.keyframes.subspace import SubspaceKey, subspace_keys


def _grid_indices(n: int, stride: int) -> np.ndarray:
    """Every ``stride``-th index of ``range(n)``, plus the last one (so image borders are kept)."""
    idx = np.arange(0, n, stride)
    return idx if idx[-1] == n - 1 else np.append(idx, n - 1)


def ray_endpoints_cam(depth: Optional[np.ndarray], intrinsics: Intrinsics, far: float, stride: int) -> np.ndarray:
    """Camera-frame ray ends ``(R, 3) float32``: the back-projected valid depth of every
    ``stride``-th pixel, or, when ``depth`` is None or has no valid pixel, the near/far
    frustum's rays (a ``stride`` pixel grid incl. the image corners) ending at depth ``far``.

    ``depth: (H, W)`` metres, 0 / non-finite = invalid, H x W must match ``intrinsics``.
    """
    W, H = intrinsics.width, intrinsics.height
    if depth is not None:
        depth = np.asarray(depth)
        if depth.shape != (H, W):
            raise ValueError(f"depth is {depth.shape}, intrinsics say {(H, W)}")
        rows, cols = _grid_indices(H, stride), _grid_indices(W, stride)
        z = depth[np.ix_(rows, cols)].astype(np.float64)
        v, u = np.meshgrid(rows.astype(np.float64), cols.astype(np.float64), indexing="ij")
        valid = np.isfinite(z) & (z > 0)
        if valid.any():
            z, u, v = z[valid], u[valid], v[valid]
            return _backproject(u, v, z, intrinsics)
    rows, cols = _grid_indices(H, stride), _grid_indices(W, stride)
    v, u = np.meshgrid(rows.astype(np.float64), cols.astype(np.float64), indexing="ij")
    return _backproject(u.ravel(), v.ravel(), np.full(u.size, far), intrinsics)


def _backproject(u: np.ndarray, v: np.ndarray, z: np.ndarray, intr: Intrinsics) -> np.ndarray:
    x = (u - intr.cx) / intr.fx * z
    y = (v - intr.cy) / intr.fy * z
    return np.stack([x, y, z], axis=-1).astype(np.float32)


def ray_samples_cam(ends_cam: np.ndarray, near: float, step: float) -> np.ndarray:
    """Points ``(R * S, 3) float64`` along each ray ``0 -> ends_cam[r]`` from the ``near`` plane to
    the end, at most ``step`` apart (ends closer than ``near`` give just the end point)."""
    ends = np.asarray(ends_cam, dtype=np.float64).reshape(-1, 3)
    if len(ends) == 0:
        return ends
    z = ends[:, 2]
    s0 = np.minimum(near / np.maximum(z, 1e-12), 1.0)  # fraction of the ray where the near plane is
    length = np.linalg.norm(ends, axis=1) * (1.0 - s0)
    n = int(np.ceil(length.max() / step)) + 1
    t = np.linspace(0.0, 1.0, max(n, 2))
    s = s0[:, None] + (1.0 - s0)[:, None] * t[None, :]  # (R, S)
    return (ends[:, None, :] * s[..., None]).reshape(-1, 3)


def keys_of_rays(ends_cam: np.ndarray, T_world_cam: np.ndarray, *, size: float, near: float,
                 margin: float = 0.0) -> Set[SubspaceKey]:
    """Subspaces touched by the rays ``0 -> ends_cam: (R, 3)`` of a camera at ``T_world_cam: (4, 4)``."""
    samples = ray_samples_cam(ends_cam, near, size / 8.0)
    return subspace_keys(transform_points(np.asarray(T_world_cam, dtype=np.float64), samples), size, margin)


def frustum_subspaces(depth: Optional[np.ndarray], T_world_cam: np.ndarray, intrinsics: Intrinsics, *,
                      size: float, near: float, far: float, stride: int, margin: float = 0.0) -> Set[SubspaceKey]:
    """Keys of the subspaces a keyframe's frustum touches (see the module docstring).

    ``depth: (H, W)`` float metres or None; ``T_world_cam: (4, 4)`` float64 camera-to-world.
    """
    ends = ray_endpoints_cam(depth, intrinsics, far, stride)
    return keys_of_rays(ends, T_world_cam, size=size, near=near, margin=margin)
