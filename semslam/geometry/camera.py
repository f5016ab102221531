"""Pinhole intrinsics and the projections that use them (OpenCV axes: x right, y down, z forward)."""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import List, Optional, Sequence, Tuple, Union

import numpy as np

from semslam.geometry.se3 import transform_points
from semslam.geometry.shapes import check_shape


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole camera: focal lengths and principal point in pixels, image size in pixels.

    ``distortion`` holds OpenCV coefficients ``(k1, k2, p1, p2[, k3])`` where the dataset has them;
    images are used as given (undistortion is the loader's job where it matters).
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    distortion: Optional[Tuple[float, ...]] = None

    def __post_init__(self) -> None:
        from semslam.errors import DatasetError

        if not (self.fx > 0 and self.fy > 0):
            raise DatasetError(f"intrinsics: focal lengths must be positive, got fx={self.fx} fy={self.fy}")
        if not (int(self.width) > 0 and int(self.height) > 0):
            raise DatasetError(f"intrinsics: image size must be positive, got {self.width}x{self.height}")
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        if self.distortion is not None:
            object.__setattr__(self, "distortion", tuple(float(d) for d in self.distortion))

    @property
    def K(self) -> np.ndarray:
        """The 3x3 float64 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def scaled(self, factor: float) -> "Intrinsics":
        """Intrinsics of the image resized by ``factor`` (pixel-centre convention kept)."""
        return replace(
            self,
            fx=self.fx * factor,
            fy=self.fy * factor,
            cx=(self.cx + 0.5) * factor - 0.5,
            cy=(self.cy + 0.5) * factor - 0.5,
            width=int(round(self.width * factor)),
            height=int(round(self.height * factor)),
        )

    def to_dict(self) -> dict:
        """Plain dict for JSON/YAML/msgpack."""
        d = {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy, "width": self.width, "height": self.height}
        if self.distortion is not None:
            d["distortion"] = list(self.distortion)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "Intrinsics":
        dist = d.get("distortion")
        return cls(
            fx=float(d["fx"]), fy=float(d["fy"]), cx=float(d["cx"]), cy=float(d["cy"]),
            width=int(d["width"]), height=int(d["height"]),
            distortion=tuple(dist) if dist is not None else None,
        )


def pixel_grid(width: int, height: int) -> Tuple[np.ndarray, np.ndarray]:
    """Pixel-centre coordinates ``u, v: (H, W) float64`` (u along columns, v along rows)."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    return u, v


def backproject_depth(depth: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """Camera-frame points ``(H, W, 3) float64`` of ``depth: (H, W)`` metres (z = depth; 0 stays 0)."""
    u, v = pixel_grid(intr.width, intr.height)
    z = depth.astype(np.float64)
    x = (u - intr.cx) / intr.fx * z
    y = (v - intr.cy) / intr.fy * z
    return np.stack([x, y, z], axis=-1)


def frames_world_points(
    depths: Union[np.ndarray, Sequence[np.ndarray]],
    T_world_cams: np.ndarray,
    intr: Intrinsics,
    pixel_stride: int = 1,
    max_depth: float = np.inf,
) -> List[np.ndarray]:
    """World points ``(M_k, 3) float64`` of each frame's valid pixels (``0 < depth <= max_depth``, every
    ``pixel_stride``-th pixel in each direction).

    ``depths``: ``(K, H, W)`` metres (0 = invalid) or a sequence of K ``(H, W)`` maps, all of ``intr``'s
    size; ``T_world_cams: (K, 4, 4)`` camera-to-world. Raises ``ValueError`` naming what is off (callers
    re-raise it as their own error).
    """
    T = np.asarray(T_world_cams, dtype=np.float64)
    check_shape("frames_world_points", "T_world_cams", T, ("K", 4, 4))
    depth_list = list(depths)
    if len(depth_list) != len(T):
        raise ValueError(f"{len(depth_list)} depth maps but {len(T)} poses")
    out = []
    for k, (depth, T_wc) in enumerate(zip(depth_list, T)):
        depth = np.asarray(depth)
        if depth.shape != (intr.height, intr.width):
            size = f"{depth.shape[1]}x{depth.shape[0]}" if depth.ndim == 2 else f"of shape {depth.shape}"
            raise ValueError(f"depth map {k} is {size}, intrinsics say {intr.width}x{intr.height}")
        pts = backproject_depth(depth, intr)[::pixel_stride, ::pixel_stride].reshape(-1, 3)
        out.append(transform_points(T_wc, pts[(pts[:, 2] > 0) & (pts[:, 2] <= max_depth)]))
    return out


def project_points(points_cam: np.ndarray, intr: Intrinsics) -> Tuple[np.ndarray, np.ndarray]:
    """Project camera-frame ``points_cam: (N, 3)`` to pixels ``uv: (N, 2)``; also returns ``z: (N,)``."""
    z = points_cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = intr.fx * points_cam[:, 0] / z + intr.cx
        v = intr.fy * points_cam[:, 1] / z + intr.cy
    return np.stack([u, v], axis=-1), z
