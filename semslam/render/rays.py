"""Camera rays from pixels (OpenCV pinhole, pixel centres at integer coordinates).

Rays are parametrised by camera z-depth: ``p(t) = origin + t * direction`` with the camera-frame
direction ``((u - cx) / fx, (v - cy) / fy, 1)`` rotated into the world, so ``t`` at the surface is
exactly the depth-map value.
"""

from __future__ import annotations

from typing import Tuple

import torch

from semslam.geometry import Intrinsics
from semslam.geometry.shapes import check_shape


def camera_directions(intr: Intrinsics, u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Camera-frame directions ``(N, 3)`` with z = 1 for pixel coordinates ``u, v: (N,)``."""
    dims = check_shape("camera_directions", "u", u, ("N",))
    check_shape("camera_directions", "v", v, ("N",), dims)
    return torch.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, torch.ones_like(u)], dim=-1)


def image_directions(intr: Intrinsics, device: torch.device | str = "cpu") -> torch.Tensor:
    """Directions ``(H * W, 3)`` float32 of every pixel, row-major (index = v * W + u)."""
    v, u = torch.meshgrid(
        torch.arange(intr.height, dtype=torch.float32, device=device),
        torch.arange(intr.width, dtype=torch.float32, device=device),
        indexing="ij",
    )
    return camera_directions(intr, u.reshape(-1), v.reshape(-1))


def rays_from_pose(dirs_cam: torch.Tensor, T_frame_cam: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """World (or local-frame) ``origins, directions: (N, 3)`` for ``dirs_cam: (N, 3)`` and a pose.

    ``T_frame_cam: (4, 4)`` or ``(N, 4, 4)`` (one pose per ray), same dtype and device as dirs.
    """
    dims = check_shape("rays_from_pose", "dirs_cam", dirs_cam, ("N", 3))
    pose_shape = ("N", 4, 4) if getattr(T_frame_cam, "ndim", 0) == 3 else (4, 4)
    check_shape("rays_from_pose", "T_frame_cam", T_frame_cam, pose_shape, dims)
    if T_frame_cam.ndim == 2:
        R, t = T_frame_cam[:3, :3], T_frame_cam[:3, 3]
        return t.expand_as(dirs_cam), dirs_cam @ R.T
    R, t = T_frame_cam[:, :3, :3], T_frame_cam[:, :3, 3]
    return t, torch.einsum("nij,nj->ni", R, dirs_cam)
